"""Ball candidates for full-frame detection: square windows (x0, y0, side) in frame pixels.

Three generators behind one interface (``generator(rgb) -> (K, 3) float64 windows``, with a
``name``), built by :func:`make_generator` from the ``detect`` params:

* ``learned`` (default): the proposer stage's network (``pipeline.models.proposer``; its
  checkpoint in PyTorch or the exported ``.onnx`` in ONNX Runtime) on the frame resized to its
  input size, one pass per frame; its strongest local maxima, best first,
  each a circle (centre, radius) that gives windows of side ``2 r / ball_share x m`` for every
  m in ``learned_scales``; at most ``max_candidates`` windows. It learns the balls of your
  labelled frames (far ones, ones on lines, at robots' feet, cut by the frame's edge) where
  the classical evidence has fixed rules (stage ``proposer`` and ``benchmarks/real_frames.py``
  measure both).
* ``classical``: where a ball can be, by the classical labeller's own evidence
  (``pipeline.labelers.classical``): the frame's field segmentation, its ball candidates
  (inscribed circles of non-field blobs with dark patches inside), each refined and scored at
  full resolution (``ClassicalLabeller.ball_evidence``); ranked (1) scored circles, best first,
  (2) scale-normalised LoG blobs (``windows.hard_candidates``, dark or white spots) on the
  field, (3) the circles the labeller's hard rules reject. Each blob of radius r gives windows
  of side ``2 r / ball_share x m`` for every m in ``classical_scales`` (multi-scale: the radius
  is an estimate), placed exactly as the patches stage places a positive around a ball.
  Without a field (no green found) the LoG blobs of the whole frame are used. At most
  ``max_candidates`` windows per frame (other rankings tried: docs/experiments.md).
* ``sliding``: a dense multi-scale grid, window sides ``sliding_scales`` x frame height, step
  ``sliding_stride`` x side, the last row / column aligned to the frame edge. No cap (a cap
  would drop the bottom of the image); this is the recall baseline, slow by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.labelers.classical import ClassicalConfig, ClassicalLabeller, ball_candidates, segment
from pipeline.limits import setting
from pipeline.windows import BALL_SHARE, ball_window, hard_candidates

GENERATORS = ("learned", "classical", "sliding")
MIN_SIDE = 8.0  # px: smaller windows hold too little of a ball to classify
LEARNED_SCALES = (0.7, 1.0, 1.4, 2.0)  # the detect params' defaults, also those of the generators
CLASSICAL_SCALES = (0.8, 1.25, 2.0)
MAX_CANDIDATES = 64


@dataclass
class DetectConfig:
    """``detect`` section of params.yaml (full-frame detection with the patch model)."""

    proposals: str = setting("learned", choices=GENERATORS)  # candidate generator: learned, classical or sliding
    proposer: str = "models/proposer.pt"  # learned: the proposer stage's checkpoint
    # window side x the proposed ball's
    learned_scales: list[float] = setting(factory=lambda: list(LEARNED_SCALES), gt=0, nonempty=True)
    # window side x blob size
    classical_scales: list[float] = setting(factory=lambda: list(CLASSICAL_SCALES), gt=0, nonempty=True)
    max_candidates: int = setting(MAX_CANDIDATES, ge=1)  # learned / classical windows per frame at most (best first)
    # window side / frame height
    sliding_scales: list[float] = setting(factory=lambda: [0.05, 0.1, 0.2, 0.4], gt=0, le=1, nonempty=True)
    sliding_stride: float = setting(0.5, gt=0, le=1)  # sliding window step / side
    score_threshold: float = setting(0.1, ge=0, le=1)  # detections kept in the table (low: AP integrates over scores)
    draw_threshold: float = setting(0.5, ge=0, le=1)  # detections drawn on overlays
    nms_iou: float = setting(0.3, gt=0, le=1)  # circle IoU above which the weaker of two detections is dropped
    # detections re-cut around their circle at the trained scale; mean of the views
    refine_passes: int = setting(2, ge=0, le=5)
    batch_size: int = setting(64, ge=1)  # patches per model call
    # logs / videos: every Nth upper image (and the lower after it), as extract does
    every_nth: int = setting(1, ge=1)
    # The labelled real frames stage detect-real scores the chosen model on (skipped when absent).
    real_name: str = "RoboEireann"
    real_images: str = "../shared/data/spl-roboeireann/images"
    real_labels: str = "../shared/data/spl-roboeireann/labels"


def blob_windows(blobs: np.ndarray, width: int, height: int, scales, ball_share: float,
                 limit: int | None = None) -> np.ndarray:
    """Windows (K, 3) for blobs (N, 3: cx, cy, r), ``len(scales)`` per blob, blob order kept."""
    out = []
    max_side = float(max(width, height))
    for cx, cy, r in np.asarray(blobs, np.float64).reshape(-1, 3).tolist():
        for m in scales:
            side = min(max(2.0 * max(r, 1.0) / ball_share * m, MIN_SIDE), max_side)
            out.append((*ball_window(cx, cy, side, width, height), side))
            if limit is not None and len(out) >= limit:
                return np.array(out, np.float64)
    return np.array(out, np.float64).reshape(-1, 3)


class ClassicalProposals:
    """Blob and circle evidence on the field (see the module docstring)."""

    name = "classical"

    def __init__(self, scales=CLASSICAL_SCALES, max_candidates: int = MAX_CANDIDATES, ball_share: float = BALL_SHARE,
                 classical: ClassicalConfig | None = None):
        self.scales = [float(s) for s in scales]
        self.max_candidates = max_candidates
        self.ball_share = ball_share
        self.cfg = classical or ClassicalConfig()
        self.labeller = ClassicalLabeller(self.cfg)

    def blobs(self, rgb: np.ndarray) -> np.ndarray:
        """Candidate balls (N, 3: cx, cy, r in frame pixels), strongest evidence first."""
        n_blobs = max(1, math.ceil(self.max_candidates / len(self.scales)))
        log_blobs = hard_candidates(rgb, limit=4 * n_blobs)
        seg = segment(rgb, self.cfg)
        if seg is None:
            return log_blobs[:n_blobs]
        rgb = np.ascontiguousarray(rgb, np.uint8)
        scored, unscored = [], []  # (score, circle) refined and scored; circles the hard rules reject
        for cx, cy, rr in ball_candidates(seg, self.cfg, n_blobs):
            d = self.labeller.ball_evidence(rgb, cx, cy, max(rr, self.cfg.min_ball_radius), seg.field)
            if d is not None and d.score > 0:
                scored.append((d.score, (d.cx, d.cy, d.r)))
            else:
                unscored.append((cx, cy, rr) if d is None else (d.cx, d.cy, d.r))
        scored.sort(key=lambda c: -c[0])  # stable: equal scores keep the larger-circle-first order
        lx = np.clip((log_blobs[:, 0] / seg.sx).astype(int), 0, seg.region.shape[1] - 1)
        ly = np.clip((log_blobs[:, 1] / seg.sy).astype(int), 0, seg.region.shape[0] - 1)
        on_field = log_blobs[seg.region[ly, lx] > 0]
        ranked = [c for _, c in scored] + on_field.tolist() + unscored
        kept: list[tuple[float, float, float]] = []
        for cx, cy, rr in ranked:
            if any((cx - a) ** 2 + (cy - b) ** 2 < (0.7 * max(rr, c)) ** 2 for a, b, c in kept):
                continue
            kept.append((cx, cy, rr))
            if len(kept) >= n_blobs:
                break
        return np.array(kept, np.float64).reshape(-1, 3)

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        height, width = rgb.shape[:2]
        return blob_windows(self.blobs(rgb), width, height, self.scales, self.ball_share, self.max_candidates)


class LearnedProposals:
    """The proposer network's peaks (see the module docstring)."""

    name = "learned"

    def __init__(self, proposer, scales=LEARNED_SCALES, max_candidates: int = MAX_CANDIDATES,
                 ball_share: float = BALL_SHARE):
        """``proposer``: a BallProposer, the proposer stage's checkpoint or its exported ``.onnx``."""
        self.scales = [float(s) for s in scales]
        self.max_candidates = max_candidates
        self.ball_share = ball_share
        self.peaks = max(1, math.ceil(max_candidates / len(self.scales)))
        if isinstance(proposer, (str, Path)) and Path(proposer).suffix == ".onnx":
            self._onnx_session(Path(proposer))
        else:
            from pipeline.models.checkpoint import load_proposer

            self.proposer = load_proposer(proposer)[0] if isinstance(proposer, (str, Path)) else proposer.eval()
            self.input_size = tuple(self.proposer.config.input_size)
            self._map = self._torch_map

    def _onnx_session(self, path: Path) -> None:
        from pipeline.inference import ort_session

        self.session = ort_session(path, threads=1)
        shape = self.session.get_inputs()[0].shape
        if self.session.get_inputs()[0].name != "frame" or not all(isinstance(d, int) for d in shape[2:]):
            raise InputError(path, "not an exported proposer (input 'frame' [N, 3, H, W]; export writes "
                                   "models/ball_proposer.onnx)")
        self.input_size = (int(shape[3]), int(shape[2]))
        self._map = self._onnx_map

    def _torch_map(self, frame: np.ndarray):
        import torch

        with torch.inference_mode():
            return self.proposer(torch.from_numpy(frame).permute(2, 0, 1)[None])

    def _onnx_map(self, frame: np.ndarray):
        import torch

        x = np.ascontiguousarray(frame.transpose(2, 0, 1)[None], np.float32)
        return torch.from_numpy(self.session.run(["map"], {"frame": x})[0])

    def circles(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Proposed balls (K, 3: cx, cy, r in frame pixels) and their probabilities, best first."""
        import cv2

        from pipeline.models.proposer import peaks

        height, width = rgb.shape[:2]
        small = cv2.resize(np.ascontiguousarray(rgb, np.uint8), self.input_size, interpolation=cv2.INTER_AREA)
        circles, prob = peaks(self._map(small), self.peaks)
        sx, sy = width / self.input_size[0], height / self.input_size[1]
        out = circles[0].double().numpy() * np.array([sx, sy, (sx + sy) / 2])
        return out, prob[0].double().numpy()

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        height, width = rgb.shape[:2]
        return blob_windows(self.circles(rgb)[0], width, height, self.scales, self.ball_share, self.max_candidates)


class SlidingProposals:
    """Dense multi-scale sliding window (see the module docstring)."""

    name = "sliding"

    def __init__(self, scales=(0.05, 0.1, 0.2, 0.4), stride: float = 0.5):
        self.scales = [float(s) for s in scales]
        self.stride = float(stride)
        self._cache: dict[tuple[int, int], np.ndarray] = {}

    @staticmethod
    def _starts(length: int, side: float, step: float) -> np.ndarray:
        last = max(length - side, 0.0)
        starts = np.arange(0.0, last + 1e-9, step)
        if last - starts[-1] > 1e-9:
            starts = np.append(starts, last)
        return starts

    def __call__(self, rgb: np.ndarray) -> np.ndarray:
        height, width = rgb.shape[:2]
        key = (width, height)
        if key not in self._cache:  # the grid depends on the frame size only
            out = []
            for s in self.scales:
                side = max(round(s * height), MIN_SIDE)
                step = max(1.0, round(side * self.stride))
                xs, ys = self._starts(width, side, step), self._starts(height, side, step)
                gx, gy = np.meshgrid(xs, ys)
                out.append(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, float(side))], 1))
            self._cache[key] = np.concatenate(out).astype(np.float64)
        return self._cache[key].copy()


def make_generator(config: DetectConfig, ball_share: float = BALL_SHARE):
    """The configured candidate generator; ``ball_share``: ``patches.ball_share`` (the ball's
    diameter over the window side that the model was trained on)."""
    if config.proposals == "learned":
        path = Path(config.proposer)
        if not path.is_file():
            raise InputError(path, "no proposer checkpoint for detect.proposals learned: run `dvc repro proposer` "
                                   "(or `python -m pipeline proposer`), or set detect.proposals to classical")
        return LearnedProposals(path, config.learned_scales, config.max_candidates, ball_share)
    if config.proposals == "classical":
        return ClassicalProposals(config.classical_scales, config.max_candidates, ball_share)
    if config.proposals == "sliding":
        return SlidingProposals(config.sliding_scales, config.sliding_stride)
    raise ValueError(f"unknown proposal generator {config.proposals!r}; expected one of {GENERATORS}")
