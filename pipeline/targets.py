"""The detector in the files SPL code bases load on their robots, and SPQR's files back into a
detector.

* SPQR's layout (``BallPerceptorOnnx``, ONNX Runtime): three ONNX files under SPQR's names: the
  feature extractor ``input`` float32 [N, 1, 32, 32] grey 0..255 -> ``/Reshape_output_0`` [N, F],
  the classifier -> ``output_classification`` [N, 1] (a probability), the detector ->
  ``output_detection`` [N, 3] (x, y, r in patch pixels). A team replaces the files in
  ``Config/NeuralNets/BallPerceptor/`` and nothing else (``pipeline.spqr`` holds the contract).
* CompiledNN (B-Human, HULKs): one Keras HDF5 file, channels_last input (None, 32, 32, 1) grey
  0..255, outputs the same probability and x, y, r in patch pixels, made from the three ONNX files
  with CompiledNN's layers only (``pipeline.keras_h5``).

Both need a model the robots' engines can run: grey input, and BatchNorm (folded here) or no
normalisation; GroupNorm exists in neither engine.
"""

from __future__ import annotations

import copy
import io
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pipeline import spqr, store
from pipeline.errors import InputError
from pipeline.models import BallDetector, ModelConfig
from pipeline.models.detector import fold_batchnorm

INPUT, FEATURES = "input", "/Reshape_output_0"  # SPQR's tensor names, as BallPerceptorOnnx finds them
CLASSIFICATION, DETECTION = "output_classification", "output_detection"
KERAS_FILE = "ball_detector.h5"
# A model read from SPQR's files: their layout, raw grey input, linear x, y, r (here as fractions).
SPQR_CONFIG = {"input": "grey", "pool_after": (1, 2, 3), "norm": "none", "residual_after_relu": True,
               "mean": (0.0,), "std": (1.0,), "xyr_output": "linear"}


def robot_problems(config: ModelConfig) -> list[str]:
    """Why a model cannot go to the robots' engines (empty: it can)."""
    problems = []
    if config.input != "grey":
        problems.append(f"input {config.input} (the robots feed grey patches: pretext.model.input: grey)")
    if config.norm == "group":
        problems.append("GroupNorm (CompiledNN and SPQR's files have none: pretext.model.norm: batch or none)")
    if config.patch_size != spqr.PATCH:
        problems.append(f"patch side {config.patch_size} (the robots cut {spqr.PATCH} x {spqr.PATCH})")
    return problems


class _Features(nn.Module):
    def __init__(self, detector: BallDetector):
        super().__init__()
        self.extractor = detector.extractor

    def forward(self, patch: torch.Tensor) -> torch.Tensor:
        return self.extractor(patch).flatten(1)


class _Classification(nn.Module):
    def __init__(self, detector: BallDetector):
        super().__init__()
        self.net = detector.classifier.net

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(features))


class _Detection(nn.Module):
    """x, y, r in patch pixels: a linear head's last layer scaled by the side (a plain Gemm, as in
    SPQR's files); a bounded head's sigmoid output multiplied by it."""

    def __init__(self, detector: BallDetector):
        super().__init__()
        self.net, self.side = copy.deepcopy(detector.regressor.net), float(detector.config.patch_size)
        self.bounded = detector.regressor.bounded
        if not self.bounded:
            with torch.no_grad():
                self.net[-1].weight.mul_(self.side)
                self.net[-1].bias.mul_(self.side)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        xyr = self.net(features)
        return torch.sigmoid(xyr) * self.side if self.bounded else xyr


def _onnx(module: nn.Module, example: torch.Tensor, input_name: str, output_name: str, opset: int,
          doc: str) -> bytes:
    import onnx

    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(module.eval(), (example,), buf, input_names=[input_name], output_names=[output_name],
                          dynamic_axes={input_name: {0: "batch_size"}, output_name: {0: "batch_size"}},
                          opset_version=opset, do_constant_folding=True, dynamo=False)
    model = onnx.load_from_string(buf.getvalue())
    model.producer_name, model.doc_string = "ssl-ball-pipeline", doc
    onnx.checker.check_model(model)
    return model.SerializeToString()


def spqr_files(detector: BallDetector, opset: int = 17) -> dict[str, bytes]:
    """{file name: ONNX bytes} of ``detector`` in SPQR's three-file layout (BatchNorm folded)."""
    problems = robot_problems(detector.config)
    if problems:
        raise ValueError("not a model the robots can run: " + "; ".join(problems))
    model = fold_batchnorm(detector).eval()
    side = model.config.patch_size
    features = _Features(model)
    with torch.no_grad():
        example = features(torch.zeros(2, 1, side, side))
    return {
        spqr.FILES["features"]: _onnx(features, torch.rand(2, 1, side, side) * 255, INPUT, FEATURES, opset,
                                      f"Ball detector features: grey float32 [N,1,{side},{side}] 0..255 -> [N,F]"),
        spqr.FILES["classifier"]: _onnx(_Classification(model), example, FEATURES, CLASSIFICATION, opset,
                                        "Ball probability [N,1] from the features"),
        spqr.FILES["detector"]: _onnx(_Detection(model), example, FEATURES, DETECTION, opset,
                                      f"Ball x, y, r [N,3] in patch pixels (0..{side}) from the features"),
    }


def reference_outputs(detector: BallDetector, grey_patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What every target must give: PyTorch's (probability [N], x y r in patch pixels [N, 3]) on
    grey float patches [N, 1, S, S]."""
    detector = detector.eval()
    with torch.inference_mode():
        logits, xyr = detector(torch.from_numpy(np.ascontiguousarray(grey_patches, np.float32)))
    return torch.sigmoid(logits).numpy(), xyr.numpy() * detector.config.patch_size


def write_spqr_folder(detector: BallDetector, folder: str | Path, opset: int = 17, tolerance: float = 1e-4,
                      seed: int = 0) -> float:
    """The three files into ``folder`` (each atomically) after ONNX Runtime, run as SPQR's robot
    runs them (:class:`pipeline.spqr.SpqrModel`), matched PyTorch on random patches to
    ``tolerance`` (probability, and x y r as a fraction of the side); returns the difference."""
    folder = Path(folder)
    files = spqr_files(detector, opset)
    side = detector.config.patch_size
    patches = np.random.default_rng(seed).uniform(0, 255, (64, 1, side, side)).astype(np.float32)
    want_prob, want_xyr = reference_outputs(detector, patches)
    with tempfile.TemporaryDirectory() as staging:  # checked before anything is published
        for name, data in files.items():
            (Path(staging) / name).write_bytes(data)
        prob, xyr = spqr.SpqrModel(Path(staging))(patches)
    diff = float(max(np.abs(prob - want_prob).max(), np.abs(xyr - want_xyr).max() / side))
    if not diff <= tolerance:
        raise RuntimeError(f"ONNX Runtime differs from PyTorch by {diff:.3g} on the SPQR-layout files; not exported")
    folder.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        with store.atomic_file(folder / name) as f:
            f.write(data)
    return diff


def write_compiled_nn(spqr_folder: str | Path, path: str | Path) -> None:
    """The Keras HDF5 file CompiledNN loads, from a model in SPQR's three-file layout."""
    from pipeline.keras_h5 import from_onnx

    folder = Path(spqr_folder)
    graph, outputs = from_onnx(folder / spqr.FILES["features"],
                               [folder / spqr.FILES["classifier"], folder / spqr.FILES["detector"]],
                               name="ball_detector")
    graph.write(path, outputs)


def read_spqr_folder(folder: str | Path, tolerance: float = 1e-3) -> BallDetector:
    """A model in SPQR's three-file layout (their published one: 13,025 + 69,825 + 332,547
    weights) as a :class:`BallDetector` to fine-tune from: the same function, x y r as fractions
    of the side. Layer sizes come from the files; the result must reproduce the files' outputs in
    ONNX Runtime to ``tolerance`` on random patches, else the folder is not in that layout."""
    import onnx
    from onnx import numpy_helper

    folder = Path(folder)
    scorer = spqr.SpqrModel(folder)  # names the missing files, if any

    def parts(name: str) -> tuple[list, dict]:
        model = onnx.load(str(folder / name))
        weights = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
        return [n for n in model.graph.node if n.op_type in ("Conv", "Gemm")], weights

    convs, weights = parts(spqr.FILES["features"])
    if len(convs) < 6 or len(convs) % 2:
        raise InputError(folder / spqr.FILES["features"], f"{len(convs)} convolutions; SPQR's layout has "
                                                           "depthwise + pointwise pairs, at least three")
    pointwise = [weights[n.input[1]] for n in convs[1::2]]
    heads = {}
    for part in ("classifier", "detector"):
        gemms, head_weights = parts(spqr.FILES[part])
        heads[part] = [(head_weights[n.input[1]], head_weights[n.input[2]]) for n in gemms]
    channels = tuple(int(w.shape[0]) for w in pointwise[:3])
    config = ModelConfig(channels=channels, backbone_layers=len(pointwise) - 3,
                         classifier_hidden=tuple(int(w.shape[0]) for w, _ in heads["classifier"][:-1]),
                         regressor_hidden=tuple(int(w.shape[0]) for w, _ in heads["detector"][:-1]), **SPQR_CONFIG)
    detector = BallDetector(config)
    state = {}
    layers = [m for m in detector.extractor.modules() if hasattr(m, "pointwise")]
    names = {m: n for n, m in detector.extractor.named_modules()}
    for layer, dw, pw in zip(layers, convs[0::2], convs[1::2]):
        prefix = f"extractor.{names[layer]}"
        state[f"{prefix}.depthwise.weight"] = weights[dw.input[1]]
        state[f"{prefix}.pointwise.weight"] = weights[pw.input[1]]
        state[f"{prefix}.pointwise.bias"] = weights[pw.input[2]]
    side = float(config.patch_size)
    for part, head in (("classifier", heads["classifier"]), ("regressor", heads["detector"])):
        for i, (w, b) in enumerate(head):
            last = i == len(head) - 1
            scale = 1 / side if part == "regressor" and last else 1.0  # patch pixels -> fractions of the side
            state[f"{part}.net.{2 * i}.weight"] = w * scale
            state[f"{part}.net.{2 * i}.bias"] = b * scale
    try:
        detector.load_state_dict({k: torch.from_numpy(np.array(v, np.float32)) for k, v in state.items()})
    except RuntimeError as e:
        raise InputError(folder, f"weights that do not fit SPQR's layout: {e}") from None
    patches = np.random.default_rng(0).uniform(0, 255, (32, 1, config.patch_size, config.patch_size)).astype(np.float32)
    prob, xyr = scorer(patches)
    want_prob, want_xyr = reference_outputs(detector, patches)
    diff = max(np.abs(prob - want_prob).max(), np.abs(xyr - want_xyr).max() / side)
    if not diff <= tolerance:
        raise InputError(folder, f"read as SPQR's layout, the model differs from the files by {diff:.3g} "
                                 "(another layer order or pool placement?)")
    return detector.eval()

