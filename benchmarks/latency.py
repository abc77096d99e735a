"""Latency of the deployed ball detector, one CPU thread, one process.

    python benchmarks/latency.py [--model models/ball_detector.onnx | --checkpoint CKPT] [--frames 24]
                                 [--spqr ../shared/models/spqr-2024 models/robot/spqr]
                                 [-S section.key=value ...] [--cost-only] [--proposer CKPT | ONNX | random]

Per-patch latency of the exported ONNX model in ONNX Runtime (intra_op = inter_op = 1 thread,
graph optimisation ORT_ENABLE_ALL, and ORT_ENABLE_BASIC for comparison) at batch 1 and 16 (the
number of candidates in a typical frame), beside the same model in eager PyTorch
(torch.set_num_threads(1)) in the same run; then full-frame ``detect`` frames/s on 640x480
simulated frames (``pipeline.simulate.render``, as benchmarks/prelabel.py) with each candidate
generator, and the share of each frame's time its candidates take (the rest: crops, the model,
re-centring, NMS). Targets: under 0.2 ms per patch at batch 16, and the whole detect path at
30 frames/s or more, on one thread. Last, the cost a frame of the default detect path
(``params.yaml``'s ``detect``): milliseconds and multiply-adds of each part (candidates, crops,
patch model, NMS, the rest), against a NAO's budget (2.5 ms and 20 M multiply-adds a frame), and
the patch model's share in CompiledNN for each model in SPQR's layout.

The learned generator runs the proposer of ``--proposer`` (default ``models/proposer.pt`` where
a ``dvc repro`` made it, else a randomly initialised one: the same network and cost; its random
peaks only change how many detections are re-centred).

Each model in SPQR's three-file layout (``--spqr``, by default their published files where
``../shared`` has them and ours, ``models/robot/spqr`` of stage export) is timed per patch as the
robots run it: in ONNX Runtime (the three
sessions chained, as ``BallPerceptorOnnx``) at batch 1 and 16, and in B-Human's CompiledNN (one
Keras file of the three, ``pipeline.keras_h5.from_onnx``, as export writes
``models/robot/compiled_nn``; CompiledNN runs a patch at a time),
built from ``../shared/vendor/CompiledNN`` as the tests build it.

Without --model / --checkpoint the model is exported on the fly from a randomly initialised
detector of ``params.yaml``'s model settings (``pretext.model``; same graph, same cost: latency
does not depend on the weights); ``--proposer random`` likewise a proposer of ``proposer``'s
settings. ``-S section.key=value`` overrides a setting as ``dvc exp run -S`` does (the model,
the proposer, ``detect``), so that a setting a team may pick is costed as
``benchmarks/real_frames.py -S`` scores it; ``--cost-only`` prints the multiply-adds and the
cost a frame alone. Each figure is the
best of ``--repeat`` timed runs (the VM is noisy). With a GPU, eager PyTorch on CUDA is added.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402
import yaml  # noqa: E402

from pipeline.detect import detect_frames  # noqa: E402
from pipeline.inference import OnnxScorer  # noqa: E402
from pipeline.export import load_detector, onnx_bytes, proposer_onnx_bytes  # noqa: E402
from pipeline.models import BallDetector, BallProposer, ProposerConfig, load_proposer  # noqa: E402
from pipeline.models.detector import fold_batchnorm  # noqa: E402
from pipeline.params import build, load_section, set_setting  # noqa: E402
from pipeline.proposals import DetectConfig, LearnedProposals, make_generator  # noqa: E402
from pipeline.simulate.render import ENVIRONMENTS, simulate_sequence  # noqa: E402
from pipeline.spqr import FILES as SPQR_FILES  # noqa: E402
from pipeline.spqr import SpqrModel  # noqa: E402
from pipeline.study import PretextParams  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "engines"))
import compiled_nn  # noqa: E402

TARGET_MS = 0.2
FRAME_TARGET_MS, FRAME_TARGET_MACS = 2.5, 20e6  # a NAO's vision budget for the whole ball pipeline
ROOT = Path(__file__).resolve().parents[1]
SPQR_PUBLISHED = ROOT.parent / "shared" / "models" / "spqr-2024"


def best_per_call(run, calls: int, repeat: int) -> float:
    """Seconds per call: the best of ``repeat`` timed loops of ``calls`` calls (after a warm-up)."""
    for _ in range(max(3, calls // 10)):
        run()
    best = math.inf
    for _ in range(repeat):
        start = time.perf_counter()
        for _ in range(calls):
            run()
        best = min(best, (time.perf_counter() - start) / calls)
    return best


def multiply_adds(model: str | Path | bytes, shape: tuple[int, ...]) -> int:
    """Multiply-adds of one pass of an ONNX graph on an input of ``shape`` (batch 1), counted from
    the graph's Conv, ConvTranspose, Gemm and MatMul nodes with their inferred shapes."""
    import onnx
    from onnx import shape_inference

    graph_model = onnx.load_from_string(model) if isinstance(model, bytes) else onnx.load(str(model))
    graph_model.graph.input[0].type.tensor_type.shape.Clear()
    for d in shape:
        graph_model.graph.input[0].type.tensor_type.shape.dim.add().dim_value = d
    inferred = shape_inference.infer_shapes(graph_model, data_prop=True).graph  # GroupNorm reshapes by Shape ops
    dims = {v.name: [d.dim_value for d in v.type.tensor_type.shape.dim]
            for v in [*inferred.value_info, *inferred.input, *inferred.output]}
    dims.update({i.name: list(i.dims) for i in inferred.initializer})
    total = 0
    for node in inferred.node:
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type == "Conv":
            w = dims[node.input[1]]
            total += int(np.prod(dims[node.output[0]])) * int(np.prod(w[1:]))
        elif node.op_type == "ConvTranspose":
            w = dims[node.input[1]]
            total += int(np.prod(dims[node.input[0]])) * int(np.prod(w[1:]))
        elif node.op_type in ("Gemm", "MatMul"):
            a, out = dims[node.input[0]], dims[node.output[0]]
            k = a[0] if attrs.get("transA", 0) else a[-1]
            total += int(np.prod(out)) * k
    return total


class _Timed:
    """A callable wrapped so that its calls' seconds (and, for a scorer, patches) add up."""

    def __init__(self, fn):
        self.fn, self.seconds, self.items = fn, 0.0, 0
        self.patch_size = getattr(fn, "patch_size", None)

    def __call__(self, *args, **kwargs):
        start = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - start
            self.items += len(args[0]) if self.patch_size else 0


def detect_cost(scorer, generator, images: list[np.ndarray], config: DetectConfig) -> dict[str, float]:
    """Seconds a frame of each part of ``detect_frames`` (the default path: candidates, crops,
    patch model, NMS, the rest: thresholds, re-centred windows, tables) and the patches a frame it
    scores, from one timed pass. The library's own crop and NMS functions are wrapped for the pass,
    so the path timed is the one ``detect`` runs."""
    from pipeline import inference

    timed_scorer, timed_generator = _Timed(scorer), _Timed(generator)
    crops, nms = _Timed(inference.crop_windows), _Timed(inference.circle_nms)
    metas = [{"frame_id": f"f{i}"} for i in range(len(images))]
    inference.crop_windows, inference.circle_nms = crops, nms
    try:
        start = time.perf_counter()
        detect_frames(timed_scorer, zip(metas, images), config, generator=timed_generator)
        total = time.perf_counter() - start
    finally:
        inference.crop_windows, inference.circle_nms = crops.fn, nms.fn
    n = len(images)
    parts = {"candidates": timed_generator.seconds, "crops": crops.seconds, "patch model": timed_scorer.seconds,
             "NMS": nms.seconds}
    return {**{k: v / n for k, v in parts.items()}, "rest": (total - sum(parts.values())) / n, "total": total / n,
            "patches": timed_scorer.items / n}


def session(path: str, level) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.graph_optimization_level = level
    return ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])


def frames_640(n: int) -> list[np.ndarray]:
    out = []
    per_env = max(1, math.ceil(n / len(ENVIRONMENTS)))
    for env in ENVIRONMENTS:
        for i, (upper, _) in enumerate(simulate_sequence(11, env, per_env * 10)):
            if i % 10 == 0:
                out.append(upper.rgb)
    return out[:n]


def spqr_latency(folder: Path, repeat: int, tmp: str) -> float | None:
    """Per-patch time of a model in SPQR's layout: ONNX Runtime at batch 1 and 16, CompiledNN
    (its seconds a patch are returned; None where CompiledNN does not build)."""
    from pipeline.keras_h5 import from_onnx

    model = SpqrModel(folder, threads=1)
    rng = np.random.default_rng(0)
    rows = []
    for batch in (1, 16):
        x = rng.uniform(0, 255, (batch, 1, 32, 32)).astype(np.float32)
        rows.append(("onnxruntime, 3 files chained", batch,
                     best_per_call(lambda x=x: model(x), 2000 if batch == 1 else 300, repeat)))
    try:
        exe = compiled_nn.build()
        graph, outputs = from_onnx(folder / SPQR_FILES["features"],
                                   [folder / SPQR_FILES[p] for p in ("classifier", "detector")])
        graph.write(Path(tmp) / "spqr.h5", outputs)
        x = rng.uniform(0, 255, (2000, 32, 32, 1)).astype(np.float32)
        us = compiled_nn.microseconds_per_sample(exe, Path(tmp) / "spqr.h5", x, Path(tmp), repeat)
        rows.append(("compiled_nn (1 patch a call)", 1, us * 1e-6))
    except compiled_nn.Unavailable as exc:
        print(f"(CompiledNN not measured: {exc})")
    print(f"\n{folder}: SPQR's three-file layout, 1 thread; best of {repeat}")
    print(f"{'backend':<34} {'batch':>5} {'ms/batch':>9} {'ms/patch':>9}")
    for name, batch, t in rows:
        print(f"{name:<34} {batch:>5} {t * 1e3:>9.3f} {t * 1e3 / batch:>9.4f}")
    return next((t for name, _, t in rows if name.startswith("compiled_nn")), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", help="exported ONNX model (default: export one now)")
    parser.add_argument("--checkpoint", help="detector checkpoint for the PyTorch side (and the export)")
    parser.add_argument("--frames", type=int, default=24, help="640x480 frames for the detect figures")
    parser.add_argument("--repeat", type=int, default=5, help="timed loops per figure; the fastest counts")
    parser.add_argument("--spqr", type=Path, nargs="+", default=[SPQR_PUBLISHED, Path("models/robot/spqr")],
                        help="models in SPQR's three-file layout to time in ONNX Runtime and CompiledNN")
    parser.add_argument("--proposer", default="models/proposer.pt",
                        help="proposer checkpoint of the learned candidates (default: %(default)s where it exists), "
                             "an exported one (.onnx: run in ONNX Runtime), or 'random': one of the proposer "
                             "section's settings")
    parser.add_argument("--params", type=Path, default=ROOT / "params.yaml")
    parser.add_argument("-S", "--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a setting of params.yaml (repeatable)")
    parser.add_argument("--cost-only", action="store_true", help="only the multiply-adds and the cost a frame")
    args = parser.parse_args()
    tmp = tempfile.TemporaryDirectory()
    settings = yaml.safe_load(args.params.read_text())
    for override in args.set:
        set_setting(settings, override)
    params = Path(tmp.name) / "params.yaml"
    params.write_text(yaml.safe_dump(settings))
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    if args.checkpoint:
        detector = load_detector(args.checkpoint)
    else:
        torch.manual_seed(0)
        pretext = build(PretextParams, load_section(params, "pretext"), "pretext")
        detector = fold_batchnorm(BallDetector(pretext.model_config()).eval())
    model = args.model
    if model is None:
        model = os.path.join(tmp.name, "ball_detector.onnx")
        Path(model).write_bytes(onnx_bytes(detector))
    if not args.cost_only:
        per_patch(model, detector, args.repeat)
    compiled = {}  # folder -> CompiledNN seconds a patch
    for folder in [] if args.cost_only else args.spqr:
        if (folder / SPQR_FILES["features"]).is_file():
            compiled[folder] = spqr_latency(folder, args.repeat, tmp.name)
        else:
            print(f"\n(no model in SPQR's layout at {folder}: its latency is not measured)")
    frame_costs(args, params, model, detector, compiled)
    tmp.cleanup()


def per_patch(model: str, detector, repeat: int) -> None:
    """Milliseconds a patch at batch 1 and 16: ONNX Runtime at two optimisation levels, eager PyTorch."""
    size = detector.config.patch_size
    sessions = {"ORT_ENABLE_ALL": session(model, ort.GraphOptimizationLevel.ORT_ENABLE_ALL),
                "ORT_ENABLE_BASIC": session(model, ort.GraphOptimizationLevel.ORT_ENABLE_BASIC)}
    rng = np.random.default_rng(0)
    rows = []
    for batch in (1, 16):
        x = rng.uniform(0, 255, (batch, detector.config.in_channels, size, size)).astype(np.float32)
        calls = 2000 if batch == 1 else 300
        for name, s in sessions.items():
            t = best_per_call(lambda s=s, x=x: s.run(None, {"patch": x}), calls, repeat)
            rows.append((f"onnxruntime {name}", batch, t))
        xt = torch.from_numpy(x)
        with torch.inference_mode():
            t = best_per_call(lambda xt=xt: detector(xt), calls // 4, repeat)
        rows.append(("pytorch eager", batch, t))
        if torch.cuda.is_available():
            gpu = detector.to("cuda")
            xg = xt.to("cuda")

            def run_gpu(gpu=gpu, xg=xg):
                gpu(xg)
                torch.cuda.synchronize()

            with torch.inference_mode():
                rows.append((f"pytorch eager {torch.cuda.get_device_name()}", batch,
                             best_per_call(run_gpu, calls // 4, repeat)))
            detector.to("cpu")
    print(f"ball detector latency: {os.cpu_count()} CPU cores on this machine, 1 thread used "
          f"(onnxruntime {ort.__version__}, torch {torch.__version__}); best of {repeat}")
    print(f"{'backend':<34} {'batch':>5} {'ms/batch':>9} {'ms/patch':>9}")
    for name, batch, t in rows:
        mark = ""
        if batch == 16 and name == "onnxruntime ORT_ENABLE_ALL":
            mark = "  (target < 0.2: " + ("met)" if t * 1e3 / batch < TARGET_MS else "MISSED)")
        print(f"{name:<34} {batch:>5} {t * 1e3:>9.3f} {t * 1e3 / batch:>9.4f}{mark}")


def frame_costs(args, params: Path, model: str, detector, compiled: dict) -> None:
    """Multiply-adds, frames/s of each candidate generator (not with --cost-only), and the cost a
    frame of the configured detect path, part by part."""
    size = detector.config.patch_size
    if args.proposer.endswith(".onnx"):  # the exported proposer (export's models/ball_proposer.onnx), ONNX Runtime
        proposer, origin = args.proposer, f"{args.proposer} in ONNX Runtime, 1 thread"
    elif args.proposer != "random" and Path(args.proposer).is_file():
        proposer, origin = load_proposer(args.proposer)[0], args.proposer
    else:
        torch.manual_seed(0)
        input_size = tuple(load_section(params, "proposer").get("input_size", ProposerConfig().input_size))
        proposer = BallProposer(ProposerConfig(input_size=input_size)).eval()
        origin = "a randomly initialised proposer"
    patch_macs = multiply_adds(Path(model).read_bytes(), (1, detector.config.in_channels, size, size))
    graph = Path(proposer).read_bytes() if isinstance(proposer, str) else proposer_onnx_bytes(proposer)
    configured = build(DetectConfig, load_section(params, "detect"), "detect")
    learned = LearnedProposals(proposer, configured.learned_scales, configured.max_candidates)
    width, height = learned.input_size
    proposer_macs = multiply_adds(graph, (1, 3, height, width))
    windows = configured.max_candidates
    print(f"\nmultiply-adds (from the ONNX graphs): the patch model {patch_macs / 1e6:.2f} M a patch; the proposer "
          f"{proposer_macs / 1e6:.1f} M a frame ({width}x{height}); the learned detect path with {windows} windows "
          f"{(windows * patch_macs + proposer_macs) / 1e6:.0f} M a frame (before re-centred views)")

    images = frames_640(args.frames)
    metas = [{"frame_id": f"f{i}", "source": "bench", "camera": "upper"} for i in range(len(images))]
    scorer = OnnxScorer(model, threads=1)
    print(f"(learned candidates: {origin})")
    if not args.cost_only:
        print(f"\nfull-frame detect on {len(images)} simulated 640x480 frames, ONNX Runtime, 1 thread "
              "(candidates + crops + model + NMS; frames already decoded)")
        print(f"{'proposals':<10} {'candidates/frame':>16} {'frames/s':>9} {'ms/frame':>9} {'candidates ms':>13} "
              f"{'share':>6}")
    for name in () if args.cost_only else ("learned", "classical", "sliding"):
        config = DetectConfig(proposals=name, batch_size=256 if name == "sliding" else 64)
        generator = (LearnedProposals(proposer, config.learned_scales, config.max_candidates)
                     if name == "learned" else make_generator(config))
        subset = images if name != "sliding" else images[: max(2, len(images) // 6)]
        detect_frames(scorer, list(zip(metas, subset))[:1], config, generator=generator)  # warm-up
        best, best_candidates, result = math.inf, math.inf, None
        for _ in range(min(args.repeat, 3)):
            start = time.perf_counter()
            result = detect_frames(scorer, zip(metas, subset), config, generator=generator)
            best = min(best, time.perf_counter() - start)
            start = time.perf_counter()
            for rgb in subset:
                generator(rgb)
            best_candidates = min(best_candidates, time.perf_counter() - start)
        n = len(subset)
        mark = "  (target >= 30: " + ("met)" if n / best >= 30 else "MISSED)") if name != "sliding" else ""
        print(f"{name:<10} {result.frames['candidates'].mean():>16.1f} {n / best:>9.1f} {best / n * 1e3:>9.1f} "
              f"{best_candidates / n * 1e3:>13.1f} {best_candidates / best:>6.0%}{mark}")

    config = configured
    generator = learned if config.proposals == "learned" else make_generator(config)
    cost = min((detect_cost(scorer, generator, images, config) for _ in range(min(args.repeat, 3))),
               key=lambda c: c["total"])
    macs = {"candidates": proposer_macs if config.proposals == "learned" else 0,
            "patch model": cost["patches"] * patch_macs}
    print(f"\ncost a frame of the default detect path (params.yaml detect: {config.proposals} candidates, at most "
          f"{config.max_candidates} windows, {config.refine_passes} re-centring passes; {cost['patches']:.1f} patches "
          "scored a frame), ONNX Runtime, 1 thread, best of 3")
    print(f"{'part':<12} {'ms/frame':>9} {'share':>6} {'multiply-adds':>14}")
    for part in ("candidates", "crops", "patch model", "NMS", "rest"):
        cell = f"{macs[part] / 1e6:>12.1f} M" if part in macs else ""
        print(f"{part:<12} {cost[part] * 1e3:>9.2f} {cost[part] / cost['total']:>6.0%} {cell:>14}")
    total_macs = sum(macs.values())
    print(f"{'total':<12} {cost['total'] * 1e3:>9.2f} {'':>6} {total_macs / 1e6:>12.1f} M   (targets: "
          f"<= {FRAME_TARGET_MS} ms: {'met' if cost['total'] * 1e3 <= FRAME_TARGET_MS else 'MISSED'}, "
          f"<= {FRAME_TARGET_MACS / 1e6:.0f} M: {'met' if total_macs <= FRAME_TARGET_MACS else 'MISSED'})")
    for folder, per_patch in compiled.items():
        if per_patch is not None:
            print(f"the patch model as {folder} in CompiledNN: {cost['patches']:.1f} patches x "
                  f"{per_patch * 1e6:.1f} us = {cost['patches'] * per_patch * 1e3:.2f} ms a frame")


if __name__ == "__main__":
    main()
