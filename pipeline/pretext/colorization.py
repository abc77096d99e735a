"""Colorization pretext task: predict the RGB patch from its grayscale version (MSE)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from pipeline.models.detector import FeatureExtractor
from pipeline.models.task import Labels, Task
from pipeline.pretext.common import GrayEncoderDecoder


class ColorizationTask(Task):
    name = "colorization"
    # No white-balance jitter: the colours are what the model must predict.
    augment_options = {"color": 0.0}

    def build(self, extractor: FeatureExtractor) -> GrayEncoderDecoder:
        return GrayEncoderDecoder(extractor, out_channels=3)

    def targets(self, images: torch.Tensor, labels: Labels | None = None) -> dict[str, torch.Tensor]:
        """The RGB patch scaled to 0..1."""
        return {"rgb": images.float() / 255}

    def loss(self, outputs: torch.Tensor, targets: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        loss = F.mse_loss(outputs, targets["rgb"])
        return loss, {"loss": loss.item()}
