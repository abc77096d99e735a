"""Stage ``export``: the chosen detector -> ``models/ball_detector.onnx``, the robots' files in
``models/robot/`` (``pipeline.targets``: SPQR's three ONNX files, CompiledNN's Keras HDF5) and
``models/model_card.md``.

The model is the one the evaluate stage chose on the validation loss (``results["best"]
["checkpoint"]`` of ``metrics/results.json``), never one chosen by test; BatchNorm is folded into
the convolutions before anything is written. The ONNX contract, pinned by tests/test_export.py:

    input  patch      float32 [N, C, S, S]  RGB (C 3) or grey (C 1, the camera's Y), 0..255
                                            (the model normalises itself)
    output ball_prob  float32 [N]           P(ball), after the sigmoid
    output xyr        float32 [N, 3]        ball centre x, y and radius as fractions of the patch side

N is a dynamic axis. With the proposer (``models/proposer.pt``, the learned candidates) the
stage also writes ``models/ball_proposer.onnx``:

    input  frame      float32 [N, 3, H, W]      RGB 0..255, the frame resized to the proposer's input size
    output map        float32 [N, 4, H/8, W/8]  per cell: ball-centre logit, centre offset x, y (cells), log r (px)

Exported with the TorchScript-based exporter (``dynamo=False``): the model
is static (no control flow), that exporter needs no extra package (torch 2.13's default,
``torch.export``-based one needs ``onnxscript``) and gives a clean graph of Conv / GroupNorm
(as InstanceNormalization) / Gemm ops; channels_last and addcmul in the PyTorch model leave no
trace in it (no Transpose; addcmul is one Mul + Add), constants are folded. Before the file
is published, ONNX Runtime must match PyTorch to ``tolerance`` on random patches.
"""

from __future__ import annotations

import io
import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pipeline import spqr, store, targets
from pipeline.errors import InputError
from pipeline.fullframe import FULL_FRAME_HEADER, full_frame_rows, read_detect_metrics
from pipeline.inference import ort_session
from pipeline.limits import setting
from pipeline.models import BallDetector, BallProposer, load_checkpoint, load_into_detector, load_proposer
from pipeline.models.detector import fold_batchnorm

INPUT = "patch"
OUTPUTS = ("ball_prob", "xyr")
BATCH = "N"
PROPOSER_INPUT = "frame"
PROPOSER_OUTPUT = "map"


@dataclass
class ExportConfig:
    """``export`` section of params.yaml."""

    opset: int = setting(17, ge=17, le=23)  # ONNX opset (>= 17)
    torchscript: bool = False  # also write models/ball_detector.pt (torch.jit.trace)
    tolerance: float = setting(1e-5, gt=0, lt=1)  # ONNX Runtime vs PyTorch, max abs difference on random patches


class Deployed(nn.Module):
    """The detector as deployed: raw patches -> (P(ball) [N], xyr [N, 3])."""

    def __init__(self, detector: BallDetector):
        super().__init__()
        self.detector = detector.eval()

    def forward(self, patch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits, xyr = self.detector(patch)
        return torch.sigmoid(logits), xyr


def best_checkpoint(results_json: str | Path) -> tuple[Path, dict]:
    """(checkpoint path, results) of the model the evaluate stage chose on validation."""
    results_json = Path(results_json)
    if not results_json.is_file():
        raise InputError(results_json, "no such results file; run the evaluate stage (dvc repro evaluate)")
    try:
        results = json.loads(results_json.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(results_json, f"not valid JSON ({exc})") from None
    best = results.get("best") if isinstance(results, dict) else None
    if not isinstance(best, dict) or not best.get("checkpoint"):
        raise InputError(results_json, "has no best.checkpoint (the model chosen on validation); "
                                       "is this the evaluate stage's results.json?")
    path = Path(best["checkpoint"])
    if not path.is_absolute() and not path.is_file() and (results_json.parent.parent / path).is_file():
        path = results_json.parent.parent / path  # relative to the project root the file lives in
    if not path.is_file():
        raise InputError(path, f"the best checkpoint named in {results_json} does not exist")
    return path, results


def load_detector(checkpoint: str | Path) -> BallDetector:
    """The checkpoint's detector in eval mode, BatchNorm folded (the function it has in eval mode)."""
    ckpt = load_checkpoint(checkpoint)
    detector = BallDetector(ckpt.config)
    report = load_into_detector(detector, ckpt)
    if report.missing or report.mismatched:
        raise InputError(checkpoint, f"not a complete detector checkpoint ({report.summary()})")
    return fold_batchnorm(detector.eval())


def onnx_bytes(detector: BallDetector, opset: int = 17, metadata: dict | None = None) -> bytes:
    """The serialised ONNX model of ``detector`` under the contract above."""
    import onnx

    size, channels = detector.config.patch_size, detector.config.in_channels
    example = torch.rand(2, channels, size, size) * 255
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(Deployed(detector), (example,), buf, input_names=[INPUT], output_names=list(OUTPUTS),
                          dynamic_axes={INPUT: {0: BATCH}, OUTPUTS[0]: {0: BATCH}, OUTPUTS[1]: {0: BATCH}},
                          opset_version=opset, do_constant_folding=True, dynamo=False)
    model = onnx.load_from_string(buf.getvalue())
    model.producer_name = "ssl-ball-pipeline"
    model.doc_string = (f"Ball detector: patch float32 [N,{channels},S,S] {detector.config.input} 0..255 -> "
                        "ball_prob float32 [N], xyr float32 [N,3] (centre x, y, radius as fractions of the patch side)")
    for key, value in {"patch_size": str(size), "input": detector.config.input, **(metadata or {})}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, str(value)
    onnx.checker.check_model(model)
    return model.SerializeToString()


def proposer_onnx_bytes(proposer: BallProposer, opset: int = 17) -> bytes:
    """The serialised ONNX model of the proposer under the contract above (fixed H, W; N dynamic)."""
    import onnx

    width, height = proposer.config.input_size
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(proposer.eval(), (torch.rand(2, 3, height, width) * 255,), buf,
                          input_names=[PROPOSER_INPUT], output_names=[PROPOSER_OUTPUT],
                          dynamic_axes={PROPOSER_INPUT: {0: BATCH}, PROPOSER_OUTPUT: {0: BATCH}},
                          opset_version=opset, do_constant_folding=True, dynamo=False)
    model = onnx.load_from_string(buf.getvalue())
    model.producer_name = "ssl-ball-pipeline"
    model.doc_string = (f"Ball proposer: frame float32 [N,3,{height},{width}] RGB 0..255 -> map float32 "
                        f"[N,4,{height // 8},{width // 8}] (ball-centre logit, offset x, y in cells, log radius in px)")
    onnx.checker.check_model(model)
    return model.SerializeToString()


def parity(detector: BallDetector, session, patches: np.ndarray) -> float:
    """Max abs difference of both outputs, ONNX Runtime vs PyTorch, on float patches [N, C, S, S]."""
    patches = np.ascontiguousarray(patches, np.float32)
    with torch.inference_mode():
        prob, xyr = Deployed(detector)(torch.from_numpy(patches))
    o_prob, o_xyr = session.run(list(OUTPUTS), {INPUT: patches})
    return float(max(np.abs(o_prob - prob.numpy()).max(initial=0), np.abs(o_xyr - xyr.numpy()).max(initial=0)))


@dataclass
class ExportResult:
    checkpoint: Path
    onnx: Path
    card: Path
    torchscript: Path | None
    max_diff: float
    onnx_bytes: int
    proposer_onnx: Path | None = None
    proposer_diff: float = math.nan
    robot: Path | None = None
    robot_problems: list[str] | None = None  # why the robots' files are not there; empty when they are
    robot_diff: float = math.nan

    def summary(self) -> str:
        ts = f", TorchScript {self.torchscript}" if self.torchscript else ""
        proposer = (f"; proposer -> {self.proposer_onnx} (max |diff| {self.proposer_diff:.2e})"
                    if self.proposer_onnx else "")
        robot = ""
        if self.robot is not None:
            robot = (f"; robots: no files in {self.robot} ({'; '.join(self.robot_problems)})" if self.robot_problems
                     else f"; robots -> {self.robot}/{ROBOT_SPQR} (ONNX Runtime max |diff| {self.robot_diff:.2e}), "
                          f"{self.robot}/{ROBOT_COMPILED_NN}/{targets.KERAS_FILE}")
        return (f"export: {self.checkpoint} -> {self.onnx} ({self.onnx_bytes / 1024:.0f} KiB; ONNX Runtime vs PyTorch "
                f"max |diff| {self.max_diff:.2e}), card {self.card}{ts}{proposer}{robot}")


def export_proposer(checkpoint: str | Path, onnx_path: str | Path, config: ExportConfig, seed: int = 0) -> float:
    """The proposer checkpoint as ONNX, written atomically after the parity check on random frames;
    returns the max abs difference of the maps."""
    proposer = load_proposer(checkpoint)[0]
    data = proposer_onnx_bytes(proposer, config.opset)
    width, height = proposer.config.input_size
    frames = np.random.default_rng(seed).uniform(0, 255, (2, 3, height, width)).astype(np.float32)
    with torch.inference_mode():
        want = proposer(torch.from_numpy(frames)).numpy()
    got = ort_session(data, threads=1).run([PROPOSER_OUTPUT], {PROPOSER_INPUT: frames})[0]
    diff = float(np.abs(got - want).max())
    # The map's logits reach tens: relative to their scale, as the detector's probabilities are.
    if not diff <= config.tolerance * max(1.0, float(np.abs(want).max())):
        raise RuntimeError(f"ONNX Runtime differs from PyTorch on the proposer by {diff:.3g}; not exported")
    with store.atomic_file(onnx_path) as f:
        f.write(data)
    return diff


ROBOT_SPQR, ROBOT_COMPILED_NN = "spqr", "compiled_nn"


def write_robot_folder(detector: BallDetector, folder: str | Path, config: ExportConfig) -> tuple[list[str], float]:
    """``folder`` (replaced atomically): ``spqr/`` (SPQR's three files, checked in ONNX Runtime),
    ``compiled_nn/ball_detector.h5`` and a README with their contract; or, for a model the robots
    cannot run, only the README saying why. Returns (those reasons, the SPQR files' parity)."""
    problems = targets.robot_problems(detector.config)
    diff = math.nan
    with store.atomic_dir(folder) as tmp:
        if not problems:
            diff = targets.write_spqr_folder(detector, tmp / ROBOT_SPQR, config.opset)
            (tmp / ROBOT_COMPILED_NN).mkdir()
            targets.write_compiled_nn(tmp / ROBOT_SPQR, tmp / ROBOT_COMPILED_NN / targets.KERAS_FILE)
        (tmp / "README.md").write_text("\n".join(robot_contract(detector, problems)) + "\n")
    return problems, diff


def robot_contract(detector: BallDetector, problems: list[str]) -> list[str]:
    """The robots' files and how a robot feeds them (Markdown lines, for the folder's README and the card)."""
    lines = ["## On the robot", ""]
    if problems:
        return lines + ["No robot files: this model is not one the robots' engines run (" + "; ".join(problems)
                        + "). Train it with `pretext.model: {input: grey, norm: batch, xyr_output: linear}` (params.yaml; "
                        "a linear x, y, r is exact in CompiledNN, whose sigmoid is approximate).", ""]
    s = detector.config.patch_size
    t = spqr.THRESHOLDS
    return lines + [
        f"Both take grey patches (the camera's Y channel), float32 0..255 without scaling, {s} x {s}: a square "
        "window around a ball spot of side `(int(3.5 r) + 4) & ~3` (r: the ball's expected radius there, "
        "from the camera matrix), resampled without interpolation (B-Human's `PatchUtilities::extractPatch`, "
        "fast). Outputs: the ball probability and x, y, r in patch pixels (0..32); the ball in the image: "
        f"`x = (out_x - {s // 2}) * side / {s} + spot_x`, likewise y, `r = out_r * side / {s}`.", "",
        f"- `{ROBOT_SPQR}/`: SPQR's layout for `BallPerceptorOnnx` (ONNX Runtime): replace the three files of "
        "`Config/NeuralNets/BallPerceptor/`, nothing else.", "",
        "  | file | input | output |", "  |---|---|---|",
        f"  | `{spqr.FILES['features']}` | `{targets.INPUT}` float32 [N, 1, {s}, {s}] | `{targets.FEATURES}` "
        f"[N, {detector.config.feature_dim}] |",
        f"  | `{spqr.FILES['classifier']}` | the features | `{targets.CLASSIFICATION}` [N, 1], a probability |",
        f"  | `{spqr.FILES['detector']}` | the features | `{targets.DETECTION}` [N, 3]: x, y, r in patch pixels |", "",
        f"  Their thresholds (`ballPerceptorOnnx.cfg`): guessed {t['guessed']}, accept {t['accept']}, "
        f"ensure {t['ensure']}.", "",
        f"- `{ROBOT_COMPILED_NN}/{targets.KERAS_FILE}`: a Keras 2 HDF5 file for B-Human's CompiledNN (B-Human, "
        f"HULKs), only CompiledNN's layers: input (None, {s}, {s}, 1) channels_last, outputs the probability "
        "[N, 1] and x, y, r [N, 3] in patch pixels, in that order. CompiledNN approximates the sigmoid "
        "(probabilities within 1e-2).", ""]


def export(results_json: str | Path, onnx_path: str | Path, card_path: str | Path, config: ExportConfig,
           torchscript_path: str | Path | None = None, seed: int = 0,
           detect_metrics: list[str | Path] = (), model: str | Path | None = None,
           proposer: str | Path | None = None, proposer_onnx: str | Path | None = None,
           robot: str | Path | None = None) -> ExportResult:
    """Export the validation-chosen detector, or ``model`` (the final model of that choice); every
    output is written atomically, the ONNX file only after it passed the parity check.
    ``detect_metrics``: full-frame AP files of the detect stages, for the model card.
    ``proposer``: also the proposer checkpoint, as ``proposer_onnx``. ``robot``: the robots' files
    into that folder (:func:`write_robot_folder`)."""
    checkpoint, results = best_checkpoint(results_json)
    if model is not None:
        checkpoint = Path(model)
    detector = load_detector(checkpoint)
    if robot is not None:  # before the ONNX file: a failure leaves every earlier output as it was
        robot_problems, robot_diff = write_robot_folder(detector, robot, config)
    best = results["best"]
    data = onnx_bytes(detector, config.opset, {"checkpoint": str(checkpoint), "run": best.get("run", ""),
                                                "init": best.get("init", ""), "chosen_by": best.get("chosen_by", "")})
    size = detector.config.patch_size
    rng = np.random.default_rng(seed)
    patches = rng.uniform(0, 255, (32, detector.config.in_channels, size, size)).astype(np.float32)
    diff = parity(detector, ort_session(data, threads=1), patches)
    if not diff <= config.tolerance:
        raise RuntimeError(f"ONNX Runtime differs from PyTorch by {diff:.3g} > {config.tolerance:g}; not exported")
    with store.atomic_file(onnx_path) as f:
        f.write(data)
    ts = None
    if config.torchscript:
        ts = Path(torchscript_path or Path(onnx_path).with_suffix(".pt"))
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # TorchScript's deprecation notices
            traced = torch.jit.trace(Deployed(detector), torch.from_numpy(patches[:2]))
            with store.atomic_file(ts) as f:
                torch.jit.save(traced, f)
    proposer_diff = math.nan
    if proposer is not None:
        proposer_onnx = Path(proposer_onnx or Path(onnx_path).with_name("ball_proposer.onnx"))
        proposer_diff = export_proposer(proposer, proposer_onnx, config, seed)
    card = model_card(checkpoint, results, detector, Path(onnx_path), diff, config, ts,
                      read_detect_metrics(detect_metrics), proposer_onnx if proposer is not None else None,
                      Path(robot) if robot is not None else None)
    with store.atomic_file(card_path, "w") as f:
        f.write(card)
    return ExportResult(checkpoint, Path(onnx_path), Path(card_path), ts, diff, len(data),
                        proposer_onnx if proposer is not None else None, proposer_diff,
                        Path(robot) if robot is not None else None,
                        robot_problems if robot is not None else None, robot_diff if robot is not None else math.nan)


def _num(v, digits: int = 3) -> str:
    if isinstance(v, dict):
        v = v.get("mean")
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{digits}f}"


def model_card(checkpoint: Path, results: dict, detector: BallDetector, onnx_path: Path, diff: float,
               config: ExportConfig, torchscript: Path | None = None, full_frame: list[dict] | None = None,
               proposer_onnx: Path | None = None, robot: Path | None = None) -> str:
    """The model card (Markdown): what the model is, what it was trained on, how well it does,
    its input / output contract and how to run it."""
    from pipeline.models import count_parameters

    cfg = detector.config
    best = results.get("best", {})
    run = next((r for r in results.get("runs", []) if r.get("run") == best.get("run")), {})
    protocol = results.get("protocol", {})
    test = run.get("test", {})
    s = cfg.patch_size
    extra = load_checkpoint(checkpoint).extra or {}
    final = extra.get("splits", ["train"]) != ["train"]
    lines = [
        "# Ball detector (SPL, NAO camera patches)", "",
        f"Exported from `{checkpoint}` (run `{best.get('run', '?')}`, initialisation `{best.get('init', '?')}`), "
        f"chosen by {best.get('chosen_by', 'validation loss')} (validation loss {_num(best.get('val_loss'), 4)}); "
        "never by test.", "",
        *([f"This is the final model of that choice: the same initialisation, seed and recipe trained on the "
           f"{' + '.join(extra['splits'])} splits ({extra.get('train_patches', '?')} patches), so no split is held "
           "out from it. The metrics below are those of the study's run, trained on the train split only: the "
           "estimate of how this model does on frames it has not seen.", ""] if final else []),
        f"{count_parameters(detector):,} parameters: a depthwise-separable feature extractor "
        f"(channels {list(cfg.channels)}, {cfg.backbone_layers} residual layers, pools after layers "
        f"{list(cfg.pool_after)}, {cfg.norm} norm{', folded into the convolutions' if cfg.norm == 'none' else ''}, "
        f"{cfg.input} input) and two heads (ball / no ball; ball centre and radius).", "",
        "## Training data", "",
        f"- fine-tuned on {run.get('train_patches', '?')} training patches ({s}x{s}) of the split stage's "
        "train split (`data/splits`; on `dvc repro`'s default data, the demo's simulated NAO logs in four "
        "conditions), cut around the refined labels, with random and hard (robots' feet, ball-like blobs) negatives; "
        "train / val / test keep whole groups (logs, image sequences) apart",
        f"- best epoch {run.get('best_epoch', '?')}; label fraction {run.get('fraction', '?')}",
        f"- test set: {protocol.get('test_patches', '?')} patches, {protocol.get('balls', '?')} ball patches, "
        f"{protocol.get('random_negatives', '?')} random + {protocol.get('hard_negatives', '?')} hard negatives "
        f"({_num(protocol.get('negatives_per_ball'), 2)} negatives per ball patch)", "",
        "## Metrics", "",
    ]
    rows = full_frame_rows(full_frame or [])
    if rows:
        lines += ["Full-frame ball detection (`python -m pipeline detect`: the candidates of the proposals column, "
                  "this model, NMS; "
                  "one image per frame, circle IoU). The number to judge the model by: unlike the patch metrics "
                  "it does not depend on how negatives were sampled.", "",
                  "| set | " + " | ".join(FULL_FRAME_HEADER) + " |", "|---" * (len(FULL_FRAME_HEADER) + 1) + "|",
                  *["| " + " | ".join(r) + " |" for r in rows], ""]
    else:
        lines += ["Full-frame AP: run `python -m pipeline detect ... --labels` (below); the patch metrics below "
                  "depend on how the test negatives were sampled.", ""]
    lines += ["Patch level, this model on the test split (from `metrics/results.json`):", "",
              "| F1 | precision | recall | accuracy | circle IoU | AP@0.5 | mAP@0.70:0.95 | F1 (hard negatives only) |",
              "|---|---|---|---|---|---|---|---|",
              f"| {_num(test.get('f1'))} | {_num(test.get('precision'))} | {_num(test.get('recall'))} | "
              f"{_num(test.get('accuracy'))} | {_num(test.get('iou'))} | {_num(test.get('ap50'))} | "
              f"{_num(test.get('map_70_95'))} | {_num(test.get('hard_negatives', {}).get('f1'))} |", ""]
    summary = results.get("summary", {})
    if summary:
        lines += ["Study (mean over seeds, test split):", "", "| label fraction | init | F1 | mAP@0.70:0.95 | n |",
                  "|---|---|---|---|---|"]
        for fraction, inits in summary.items():
            for init, m in inits.items():
                lines.append(f"| {fraction} | {init} | {_num(m.get('f1'))} | {_num(m.get('map_70_95'))} | "
                             f"{m.get('f1', {}).get('n', '?')} |")
        lines.append("")
    lines += [
        "## Input format and ONNX contract", "",
        f"File `{onnx_path.name}` (opset {config.opset}, batch axis `N` dynamic):", "",
        "| name | dtype | shape | meaning |", "|---|---|---|---|",
        (f"| input `patch` | float32 | [N, 3, {s}, {s}] | RGB (not BGR), values 0..255, not normalised: the model "
         "subtracts its own mean / std |" if cfg.input == "rgb" else
         f"| input `patch` | float32 | [N, 1, {s}, {s}] | grey (the camera's Y; from RGB: OpenCV's COLOR_RGB2GRAY), "
         "values 0..255, not normalised: the model subtracts its own mean / std |"),
        "| output `ball_prob` | float32 | [N] | probability of a ball (sigmoid applied) |",
        "| output `xyr` | float32 | [N, 3] | ball centre x, y and radius r as fractions of the patch side "
        "(0 = left / top edge) |", "",
        f"A patch is a square window (x0, y0, side) of the camera frame resized to {s}x{s} (INTER_AREA when "
        "shrinking, bilinear when enlarging, edge pixels replicated outside the frame), with the ball's diameter "
        "about half the side. The ball in frame pixels: cx = x0 + x * side, cy = y0 + y * side, r = r * side.", "",
        f"ONNX Runtime matched PyTorch to {diff:.1e} (max abs difference) at export; tests pin the contract and "
        "parity to 1e-5.", "",
        "## How to run it", "",
        "ONNX Runtime (one thread, as on the robot):", "",
        "```python",
        "import numpy as np, onnxruntime as ort",
        "opts = ort.SessionOptions(); opts.intra_op_num_threads = 1; opts.inter_op_num_threads = 1",
        f"session = ort.InferenceSession('{onnx_path}', opts, providers=['CPUExecutionProvider'])",
        f"patches = np.zeros((16, {cfg.in_channels}, {s}, {s}), np.float32)  # {cfg.input} 0..255",
        "ball_prob, xyr = session.run(['ball_prob', 'xyr'], {'patch': patches})",
        "```", "",
        *([f"The candidates on whole frames: `{proposer_onnx}` (the proposer; same session options). Input "
           "`frame` float32 [N, 3, H, W] (RGB 0..255, the frame resized to the proposer's input size, "
           "INTER_AREA); output `map` float32 [N, 4, H/8, W/8]: per cell of the 1/8 grid a ball-centre logit, "
           "the centre's offset x, y inside the cell (in cells) and log r (input pixels). The 3x3 local maxima of "
           "the sigmoid, best first, are the balls; each gives windows of side 2 r / ball_share x the scales "
           "of `detect.learned_scales`, mapped back by the frame's size over H, W.", ""]
          if proposer_onnx is not None else []),
        "Whole frames, with the pipeline's candidate generators (learned, classical or sliding window), "
        "batching and NMS:",
        "", "```sh",
        f"python -m pipeline detect --model {onnx_path} --input data/frames --out /tmp/detect --draw"
        + (f" --proposer {proposer_onnx}" if proposer_onnx is not None else ""),
        "```", "",
        "The `--model` of `detect` is this ONNX file or the PyTorch checkpoint; `--labels` (a labels Parquet "
        "table) adds full-frame AP@0.5 and mAP@0.70:0.95 with circle IoU.",
    ]
    if torchscript is not None:
        lines += ["", f"TorchScript: `torch.jit.load('{torchscript}')(patch)` -> (ball_prob, xyr), same contract."]
    if robot is not None:
        problems = targets.robot_problems(cfg)
        lines += ["", *robot_contract(detector, problems)]
        if not problems:
            lines += [f"The files are in `{robot}/`; ONNX Runtime runs them as `BallPerceptorOnnx` does and matched "
                      "PyTorch at export (`tests/test_targets.py` checks both files in ONNX Runtime and in "
                      "CompiledNN on real patches)."]
    return "\n".join(lines) + "\n"
