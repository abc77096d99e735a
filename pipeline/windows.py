"""Square windows (x0, y0, side) on a frame, in frame pixels: where a ball's window lies
(:func:`ball_window`), a window cut to the model's S x S input (:func:`crop`), and where ball-like
blobs are (:func:`hard_candidates`). Training patches, detection candidates and the windows
detection re-cuts around its circles all go through these, so the model sees at inference what
it was trained on.
"""

from __future__ import annotations

import math

import cv2
import numpy as np


def crop(rgb: np.ndarray, x0: float, y0: float, side: float, size: int) -> np.ndarray:
    """The square window (x0, y0, side) of the frame resampled to size x size (borders replicated)."""
    scale = size / side
    if scale < 1:  # INTER_AREA is not supported by warpAffine: resize the bounding crop instead
        height, width = rgb.shape[:2]
        ix0, iy0 = int(math.floor(x0)), int(math.floor(y0))
        ix1, iy1 = int(math.ceil(x0 + side)), int(math.ceil(y0 + side))
        piece = rgb[max(iy0, 0): min(iy1, height), max(ix0, 0): min(ix1, width)]
        if ix0 < 0 or iy0 < 0 or ix1 > width or iy1 > height:  # replicate the frame's edge into the rest
            piece = cv2.copyMakeBorder(piece, max(0, -iy0), max(0, iy1 - height), max(0, -ix0),
                                       max(0, ix1 - width), cv2.BORDER_REPLICATE)
        return cv2.resize(piece, (size, size), interpolation=cv2.INTER_AREA)
    m = np.array([[scale, 0, -x0 * scale], [0, scale, -y0 * scale]], np.float64)
    return cv2.warpAffine(rgb, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


BALL_SHARE = 0.625  # ball diameter / window side a model is trained at (patches.ball_share's default)
CENTRE_MARGIN = 0.05  # a positive's ball centre lies at least this far (share of the side) inside its patch


def window_inside(cx: float, cy: float, side: float, width: int, height: int) -> tuple[float, float]:
    """Top-left of a window of ``side`` centred at (cx, cy), moved to lie inside the frame if it fits."""
    x0 = min(max(cx - side / 2, 0.0), max(width - side, 0.0))
    y0 = min(max(cy - side / 2, 0.0), max(height - side, 0.0))
    return x0, y0


def ball_window(cx: float, cy: float, side: float, width: int, height: int,
                offset: tuple[float, float] = (0.0, 0.0)) -> tuple[float, float]:
    """Top-left of a positive's window of ``side``: centred at the ball plus ``offset``, moved
    inside the frame where it fits, but never so far that the ball's centre leaves the window's
    inner margin. A ball cut by the border may have its centre outside the frame: the window
    then reaches past the border (edge pixels replicated) so the centre stays inside the patch."""
    x0, y0 = window_inside(cx + offset[0], cy + offset[1], side, width, height)
    margin = CENTRE_MARGIN * side
    return min(max(x0, cx + margin - side), cx - margin), min(max(y0, cy + margin - side), cy - margin)


# The LoG scales: (pyramid level, sigma in that level's pixels, non-maximum window). Sigma 1 and 2
# at the first level and sigma 2 at the next (= sigma 4 at the first, at a quarter of the cost).
_SCALES = ((0, 1.0, np.ones((5, 5), np.uint8)), (0, 2.0, np.ones((5, 5), np.uint8)),
           (1, 2.0, np.ones((3, 3), np.uint8)))


def _halve(img: np.ndarray) -> np.ndarray:
    """Means of 2x2 blocks (cv2 INTER_AREA at exactly half size: OpenCV's fast path)."""
    return cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2), interpolation=cv2.INTER_AREA)


def hard_candidates(rgb: np.ndarray, limit: int = 40) -> np.ndarray:
    """Centres and radii (N, 3) of ball-like blobs: scale-normalised Laplacian-of-Gaussian extrema
    of the grey image at three scales (line crossings, spots, feet, posts all respond), strongest
    first. The blobs of interest are 5-60 px and this runs once per frame, so it works on an
    area-averaged grey image of 1/4 size (1/2 for frames under 240 px), by 2x2 halvings: sigma 1
    and 2 there, and sigma 4 as sigma 2 of a further halving (radius = sigma * sqrt(2) at the
    first level). At each scale a blob is a local maximum (5x5 at the first level, 3x3 at the
    second: 20-24 px of a 640x480 frame) of |LoG| above that scale's 99th percentile."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    factor = 4 if min(grey.shape) >= 240 else 2
    base = _halve(grey)
    if factor == 4:
        base = _halve(base)
    levels = [base.astype(np.float32)]
    levels.append(_halve(levels[0]))
    found, values, widths, scales = [], [], [], []
    for depth, sigma, kernel in _SCALES:
        level = levels[depth]
        if min(level.shape) < 3:
            continue
        log = np.abs(cv2.Laplacian(cv2.GaussianBlur(level, (0, 0), sigma), cv2.CV_32F))
        log *= sigma * sigma
        flat = log.ravel()
        k = int(0.99 * (flat.size - 1))
        peaks = np.flatnonzero((log == cv2.dilate(log, kernel)) & (log > np.partition(flat, k)[k]))
        found.append(peaks)
        values.append(flat[peaks])
        widths.append(level.shape[1])
        scales.append((factor << depth, sigma))
    # Strongest first (ties: the scale listed first, then raster order); positions only for those kept.
    order = np.argsort(-np.concatenate(values), kind="stable")[:limit]
    which = np.searchsorted(np.cumsum([len(f) for f in found]), order, side="right")
    row, col = np.divmod(np.concatenate(found)[order], np.array(widths)[which])
    step = np.array([f for f, _ in scales], np.float64)[which]
    radius = np.array([f * sigma * math.sqrt(2) for f, sigma in scales])[which]
    return np.stack([step * (col + 0.5), step * (row + 0.5), radius], axis=1)
