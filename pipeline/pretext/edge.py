"""Edge pretext task: predict the Sobel gradient magnitude of the grayscale patch (MSE).

The target is ``cv2.Sobel`` (ksize 3, OpenCV's default reflect-101 border) of the luma in 0..1,
magnitude sqrt(gx^2 + gy^2), divided per patch by its strongest edge (but by no less than
``EDGE_FLOOR``, so sensor noise on a flat patch stays faint): every target lies in 0..1 and
the edges of a dusk patch count as much as those of a sunlit one. Divided by the largest
possible magnitude instead (sqrt(20)), the field's typical edges give targets near 0.03 and
the decoder learns to output black.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.models.detector import FeatureExtractor
from pipeline.models.task import Labels, Task
from pipeline.pretext.common import GrayEncoderDecoder, grayscale

SOBEL_MAX = math.sqrt(20.0)  # max |(gx, gy)| of the 3x3 Sobel on values in 0..1
EDGE_FLOOR = 0.5  # the magnitude of a step of 1/8 of the range: weaker patches are not stretched


def sobel_magnitude(gray: np.ndarray) -> np.ndarray:
    """Normalised Sobel magnitude of a stack of grayscale patches [N, H, W] in 0..1 -> float32 0..1.

    The 3x3 Sobel of ``cv2.Sobel`` (ksize 3, reflect-101 border), written as array arithmetic
    on the padded stack: cv2 itself picks SIMD paths by buffer alignment, so the same patches
    came out different in the last bit from call to call and training was not reproducible.
    Agrees with per-patch ``cv2.Sobel`` to float precision (tested).
    """
    p = np.pad(gray.astype(np.float32), ((0, 0), (1, 1), (1, 1)), mode="reflect")
    left, right = p[:, :, :-2], p[:, :, 2:]
    dx = right - left  # [N, H + 2, W]
    gx = dx[:, :-2] + 2 * dx[:, 1:-1] + dx[:, 2:]
    top, bottom = p[:, :-2, :], p[:, 2:, :]
    dy = bottom - top  # [N, H, W + 2]
    gy = dy[:, :, :-2] + 2 * dy[:, :, 1:-1] + dy[:, :, 2:]
    return np.sqrt(gx * gx + gy * gy) / np.float32(SOBEL_MAX)


def edge_targets(images: torch.Tensor) -> torch.Tensor:
    """Raw RGB patches [N, 3, S, S] (0..255) -> edge targets [N, 1, S, S] in 0..1 on the same
    device: the Sobel magnitude over the patch's strongest edge (at least ``EDGE_FLOOR``)."""
    gray = grayscale(images)[:, 0].cpu().numpy() / np.float32(255)
    magnitude = sobel_magnitude(gray) * np.float32(SOBEL_MAX)
    peak = np.maximum(magnitude.max(axis=(1, 2), keepdims=True), np.float32(EDGE_FLOOR))
    return torch.from_numpy(magnitude / peak).unsqueeze(1).to(images.device)


class EdgeTask(Task):
    name = "edge"

    def build(self, extractor: FeatureExtractor) -> GrayEncoderDecoder:
        return GrayEncoderDecoder(extractor, out_channels=1)

    def targets(self, images: torch.Tensor, labels: Labels | None = None) -> dict[str, torch.Tensor]:
        return {"edges": edge_targets(images)}

    def loss(self, outputs: torch.Tensor, targets: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        loss = F.mse_loss(outputs, targets["edges"])
        return loss, {"loss": loss.item()}
