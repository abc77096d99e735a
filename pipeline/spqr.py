"""SPQR's robot-side contract for a ball detector, as their ``BallPerceptorOnnx`` runs it, and
their published three-file model in ONNX Runtime.

On the robot each ball spot gets a square window of side ``(int(3.5 r) + 4) & ~3`` pixels around
it (``r`` the ball's expected radius there), cut from the grey image (the camera's Y) into 32 x 32
without interpolation by B-Human's ``PatchUtilities::extractPatch(..., fast)``, fed as float
0..255 ``[N, 1, 32, 32]`` to the feature extractor, whose 512 features feed a classifier (a
sigmoid probability ``[N, 1]``) and a detector (``[N, 3]``: x, y, r in patch pixels). The ball
in the image: ``x = (out_x - 16) * side / 32 + spot_x``, likewise y, ``r = out_r * side / 32``.
Reproduced here so that a model in that layout is scored as the robot would score it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError

PATCH = 32
FILES = {"features": "feature_extractor_spqr.onnx", "classifier": "classification_spqr.onnx",
         "detector": "detection_spqr.onnx"}
# ballPerceptorOnnx.cfg: the probability a robot reads as a guess, a ball, a sure ball.
THRESHOLDS = {"guessed": 0.87, "accept": 0.92, "ensure": 0.96}
FILL = 128  # what B-Human's extraction writes where the window leaves the image


def window_side(radius: float) -> int:
    """The side of the window around a spot whose expected ball radius is ``radius`` pixels."""
    return (int(radius * 3.5) + 4) & ~3


def grey(rgb: np.ndarray) -> np.ndarray:
    """The camera's Y channel (full-range BT.601, as B-Human's YUV) of an RGB frame [H, W, 3] or a
    stack of them [..., H, W, 3]; anything without a trailing 3-channel axis is taken as grey already."""
    if rgb.ndim < 3 or rgb.shape[-1] != 3:
        return rgb
    flat = np.ascontiguousarray(rgb).reshape(-1, rgb.shape[-2], 3)  # one OpenCV call for a whole stack
    return cv2.cvtColor(flat, cv2.COLOR_RGB2GRAY).reshape(rgb.shape[:-1])


def _steps(start: int, side: int, size: int, limit: int) -> tuple[np.ndarray, int]:
    """Source indices of the output rows (or columns) inside the image, and the first such
    output index: positions advance by side / size in float32 from ``start`` and are truncated;
    positions before 0 or past ``limit`` are left to the fill value."""
    step = np.float32(side) / np.float32(size)
    first, pos = 0, np.float32(start)
    count = size
    if pos < 0:
        skipped = np.float32(np.ceil(-pos / step))
        pos = np.float32(pos + skipped * step)
        first = int(skipped)
        count -= min(count, first)
    overshoot = np.float32(pos + np.float32(side) - np.float32(limit))
    if overshoot > 0:
        count -= min(count, int(np.ceil(overshoot / step)))
    positions = np.empty(count, np.float32)
    for i in range(count):  # accumulated, not multiplied: the robot's float32 rounding
        positions[i] = pos
        pos = np.float32(pos + step)
    return positions.astype(np.int64), first


def extract_patch(grey_image: np.ndarray, center: tuple[int, int], side: int, size: int = PATCH) -> np.ndarray:
    """The ``size`` x ``size`` float32 patch of the window of ``side`` pixels centred on the integer
    pixel ``center`` (x, y), by nearest sampling; outside the image ``FILL``."""
    height, width = grey_image.shape
    left, top = int(center[0]) - side // 2, int(center[1]) - side // 2
    rows, row0 = _steps(top, side, size, height)
    cols, col0 = _steps(left, side, size, width)
    out = np.full((size, size), FILL, np.float32)
    out[row0:row0 + len(rows), col0:col0 + len(cols)] = grey_image[np.ix_(rows, cols)]
    return out


def to_image(xyr: np.ndarray, spots: np.ndarray, sides: np.ndarray) -> np.ndarray:
    """Circles [N, 3] in patch pixels (0..32) of windows at ``spots`` [N, 2] with ``sides`` [N]
    -> circles in image pixels."""
    xyr, spots = np.asarray(xyr, np.float64), np.asarray(spots, np.float64)
    scale = np.asarray(sides, np.float64) / PATCH
    return np.stack([(xyr[:, 0] - PATCH / 2) * scale + spots[:, 0], (xyr[:, 1] - PATCH / 2) * scale + spots[:, 1],
                     xyr[:, 2] * scale], axis=1)


@dataclass
class SpqrModel:
    """A model in SPQR's three-file layout (their published one, or ours exported so), run in ONNX
    Runtime as their robot code runs it: features, then both heads on the features."""

    folder: Path
    threads: int = 1

    def __post_init__(self):
        from pipeline.inference import ort_session

        self.folder = Path(self.folder)
        missing = [name for name in FILES.values() if not (self.folder / name).is_file()]
        if missing:
            raise InputError(self.folder, f"not a model in SPQR's layout: {', '.join(missing)} missing "
                                          f"(it needs {', '.join(FILES.values())})")
        self.sessions = {part: ort_session(self.folder / name, self.threads) for part, name in FILES.items()}

    def __call__(self, patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grey float 0..255 patches [N, 1, 32, 32] -> (ball probability [N], x y r in patch pixels [N, 3])."""
        patches = np.ascontiguousarray(patches, np.float32)
        if patches.ndim != 4 or patches.shape[1:] != (1, PATCH, PATCH):
            raise ValueError(f"SPQR's layout takes [N, 1, {PATCH}, {PATCH}] grey patches, got {patches.shape}")
        features = self._run("features", patches)
        return self._run("classifier", features)[:, 0], self._run("detector", features)

    def _run(self, part: str, data: np.ndarray) -> np.ndarray:
        session = self.sessions[part]
        return session.run(None, {session.get_inputs()[0].name: data})[0]


class SpqrScorer:
    """A :class:`SpqrModel` behind the pipeline's scorer call (``pipeline.inference``: uint8 RGB
    patches [N, S, S, 3] -> ball probability [N], x y r as fractions of the side [N, 3]), so that
    ``detect``, the benchmarks and the pre-labeller run it as they run our model: grey from RGB,
    float 0..255, circles from patch pixels to fractions."""

    patch_size = PATCH

    def __init__(self, model: SpqrModel):
        self.model = model

    def __call__(self, patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        patches = np.asarray(patches)
        if patches.ndim != 4 or patches.shape[1:3] != (PATCH, PATCH):
            raise ValueError(f"SPQR's layout takes {PATCH} x {PATCH} patches, got {patches.shape}")
        grey_patches = grey(patches) if patches.shape[-1] == 3 else patches[..., 0]
        prob, xyr = self.model(grey_patches[:, None].astype(np.float32))
        return prob.astype(np.float32), (xyr / PATCH).astype(np.float32)
