"""Ball detection on one frame with the patch model: the scorers (a checkpoint in PyTorch, the
exported model in ONNX Runtime), window crops, batched prediction, circle NMS and re-centring.
What stage ``detect``, the detector pre-labeller and the benchmarks share; it reads nothing but
the model and writes nothing.

Per frame: candidate windows (``pipeline.proposals``) -> each cut to S x S exactly as the patches
stage cuts training patches (``windows.crop``) -> the model in batches -> per window a ball
probability and a circle, mapped back to frame pixels (cx = window_x + x * side, ...) -> score
threshold -> greedy NMS on circle IoU -> re-centred views (:func:`detect_frame`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline import metrics
from pipeline.errors import InputError
from pipeline.proposals import MIN_SIDE, DetectConfig
from pipeline.windows import BALL_SHARE, ball_window, crop


# ------------------------------------------------------------------------------ the model
class TorchScorer:
    """A BallDetector in eager PyTorch, on whatever device it lives on (a model mid-training may be
    on the GPU): uint8 patches (N, S, S, 3) -> (prob (N,), xyr (N, 3)) as numpy."""

    def __init__(self, detector):
        import torch

        self.torch = torch
        self.detector = detector.eval()
        self.patch_size = detector.config.patch_size
        weight = next(detector.parameters(), None)
        self.device = weight.device if weight is not None else torch.device("cpu")

    def __call__(self, patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        torch = self.torch
        with torch.inference_mode():
            x = torch.from_numpy(np.ascontiguousarray(patches)).to(self.device).permute(0, 3, 1, 2).float()
            logits, xyr = self.detector(x)
            return torch.sigmoid(logits).cpu().numpy().astype(np.float32), xyr.float().cpu().numpy()


class OnnxScorer:
    """The exported model (``pipeline.export``) in ONNX Runtime, same call as :class:`TorchScorer`;
    a grey model (input [N, 1, S, S]) gets the patches' Y channel, as the PyTorch model computes it."""

    def __init__(self, path: str | Path, threads: int = 0):
        self.session = ort_session(path, threads)
        shape = self.session.get_inputs()[0].shape
        self.patch_size = int(shape[2])
        self.grey = shape[1] == 1

    def __call__(self, patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.grey and patches.shape[-1] == 3:
            from pipeline.spqr import grey

            patches = grey(patches)[..., None]
        x = np.ascontiguousarray(patches.transpose(0, 3, 1, 2), np.float32)
        prob, xyr = self.session.run(["ball_prob", "xyr"], {"patch": x})
        return prob, xyr


def ort_session(model: str | Path | bytes, threads: int = 0):
    """An ONNX Runtime CPU session of an exported model (a file, or its bytes before they are
    written), every graph optimisation on. ``threads``: intra-op threads with one inter-op
    thread (1 as on the robot); 0 leaves ONNX Runtime's defaults. One place, so the scorer, the
    learned proposals and export's parity check run a model alike."""
    where = "the ONNX model in memory" if isinstance(model, bytes) else model
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise InputError(where, f"onnxruntime is not installed ({e}); pip install onnxruntime") from None
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    if threads:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(model if isinstance(model, bytes) else str(model), options,
                                    providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - ORT raises its own zoo of types
        raise InputError(where, f"not a loadable ONNX model ({type(e).__name__}: {e})") from None


def load_scorer(model: str | Path):
    """A ``.onnx`` file -> :class:`OnnxScorer`; a folder -> a model in SPQR's three-file layout
    (``pipeline.spqr``: their published one, say); any other file is read as a pipeline checkpoint."""
    model = Path(model)
    if model.is_dir():
        from pipeline.spqr import SpqrModel, SpqrScorer

        return SpqrScorer(SpqrModel(model))
    if not model.is_file():
        raise InputError(model, "no such model (a checkpoint .pt, an exported .onnx, or a folder of a model in "
                                "SPQR's three-file layout)")
    if model.suffix == ".onnx":
        return OnnxScorer(model)
    from pipeline.models import BallDetector, ModelConfig, load_checkpoint, load_into_detector

    ckpt = load_checkpoint(model)
    if not isinstance(ckpt.config, ModelConfig):
        raise InputError(model, f"a {ckpt.kind!r} checkpoint, not a detector's (give the patch model: "
                                "models/final/final.pt or models/ball_detector.onnx)")
    detector = BallDetector(ckpt.config)
    report = load_into_detector(detector, ckpt)
    if report.missing or report.mismatched:
        raise InputError(model, f"not a complete detector checkpoint ({report.summary()})")
    return TorchScorer(detector)


# ------------------------------------------------------------------------------ detection
def crop_windows(rgb: np.ndarray, windows: np.ndarray, size: int) -> np.ndarray:
    """uint8 patches (K, size, size, 3) of the windows (K, 3: x0, y0, side), cut as patches does."""
    out = np.empty((len(windows), size, size, 3), np.uint8)
    for i, (x0, y0, side) in enumerate(np.asarray(windows, np.float64).tolist()):
        out[i] = crop(rgb, x0, y0, side, size)
    return out


def circle_nms(circles: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Greedy NMS: indices kept, highest score first (ties: lower index first). A circle is
    dropped when its circle IoU with a kept one exceeds ``iou``, or when either one's centre lies
    inside the other (two balls never overlap that much, but a window seeing part of a ball
    predicts a small circle inside the ball's, whose IoU with it is only (r_small / r_big)^2)."""
    order = np.lexsort((np.arange(len(scores)), -np.asarray(scores, np.float64)))
    if len(order) == 0:
        return order
    c = np.asarray(circles, np.float64).reshape(-1, 3)[order]
    ious = metrics.circle_iou(c, c)
    inside = np.hypot(c[None, :, 0] - c[:, None, 0], c[None, :, 1] - c[:, None, 1]) < np.maximum(c[:, None, 2],
                                                                                              c[None, :, 2])
    ious = np.where(inside, np.inf, ious)
    suppressed = np.zeros(len(order), bool)
    keep = []
    for k in range(len(order)):
        if suppressed[k]:
            continue
        keep.append(order[k])
        suppressed |= ious[k] > iou
    return np.array(keep, np.int64)


def predict_windows(scorer, rgb: np.ndarray, windows: np.ndarray, batch_size: int = 64
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(ball probability [K], circle [K, 3] in frame pixels) of each window, through the model
    in batches: cx = window_x + x * side, cy = window_y + y * side, r = r * side."""
    size = scorer.patch_size
    windows = np.asarray(windows, np.float64).reshape(-1, 3)
    probs, xyrs = [], []
    for start in range(0, len(windows), batch_size):
        prob, xyr = scorer(crop_windows(rgb, windows[start:start + batch_size], size))
        probs.append(np.asarray(prob, np.float64).reshape(-1))
        xyrs.append(np.asarray(xyr, np.float64).reshape(-1, 3))
    prob = np.concatenate(probs) if probs else np.zeros(0)
    xyr = np.concatenate(xyrs) if xyrs else np.zeros((0, 3))
    side = windows[:, 2]
    return prob, np.stack([windows[:, 0] + xyr[:, 0] * side, windows[:, 1] + xyr[:, 1] * side, xyr[:, 2] * side], 1)


def select(prob: np.ndarray, circles: np.ndarray, windows: np.ndarray, config: DetectConfig) -> dict[str, np.ndarray]:
    """Score threshold, then NMS: columns (cx, cy, r, score, window_x/y/size), best first."""
    keep = np.flatnonzero(prob >= config.score_threshold)
    keep = keep[circle_nms(circles[keep], prob[keep], config.nms_iou)]
    return {"cx": circles[keep, 0], "cy": circles[keep, 1], "r": circles[keep, 2], "score": prob[keep],
            "window_x": windows[keep, 0], "window_y": windows[keep, 1], "window_size": windows[keep, 2]}


def score_windows(scorer, rgb: np.ndarray, windows: np.ndarray, config: DetectConfig) -> dict[str, np.ndarray]:
    """One pass: the windows through the model, then :func:`select`."""
    windows = np.asarray(windows, np.float64).reshape(-1, 3)
    prob, circles = predict_windows(scorer, rgb, windows, config.batch_size)
    return select(prob, circles, windows, config)


def recentred_windows(found: dict[str, np.ndarray], width: int, height: int, ball_share: float) -> np.ndarray:
    """Windows (K, 3) around detected circles as training placed positives around balls: centred,
    side = 2 r / ``ball_share``."""
    sides = np.clip(2.0 * np.maximum(found["r"], 1.0) / ball_share, MIN_SIDE, max(width, height))
    return np.array([(*ball_window(cx, cy, s, width, height), s)
                     for cx, cy, s in zip(found["cx"].tolist(), found["cy"].tolist(), sides.tolist())],
                    np.float64).reshape(-1, 3)


def detect_frame(scorer, rgb: np.ndarray, windows: np.ndarray, config: DetectConfig,
                 ball_share: float = BALL_SHARE) -> dict[str, np.ndarray]:
    """The detections of one frame (see :func:`score_windows`). Then ``config.refine_passes``
    times: each detection's window re-cut around its circle at the trained scale (a proposal
    rarely frames the ball as training did) and scored again; a detection's circle and score
    are the mean over its views, then threshold and NMS again (why the mean: docs/experiments.md)."""
    found = score_windows(scorer, rgb, windows, config)
    height, width = rgb.shape[:2]
    for views in range(1, config.refine_passes + 1):
        if len(found["score"]) == 0:
            break
        windows = recentred_windows(found, width, height, ball_share)
        prob, circles = predict_windows(scorer, rgb, windows, config.batch_size)
        before = np.stack([found["cx"], found["cy"], found["r"]], 1)
        found = select((found["score"] * views + prob) / (views + 1), (before * views + circles) / (views + 1),
                       windows, config)
    return found
