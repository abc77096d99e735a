"""The interface one generic training loop drives: every pretext task and the detector
fine-tuning are a ``Task``.

    task = TASKS["edge"]()                       # or DetectionTask(); parameters as keywords
    model = task.build(FeatureExtractor(config))  # model.extractor is the shared backbone
    for index in task.batches(labels_np, batch_size, rng):   # numpy index arrays, one epoch
        images = patches[index]                  # raw RGB [B, 3, S, S], uint8 or float 0..255
        labels = {"label": ..., "xyr": ...}       # [B] 1 ball / 0 no ball; [B, 3] NaN if no ball
        images, labels = task.augment(images, labels, generator)   # training only
        loss, metrics = task.loss(model(images), task.targets(images, labels))

Targets are computed from the (augmented) batch, so augmentation never desynchronises them.
Saving: ``extractor_state, heads_state = split_state(model)``, then
``pipeline.checkpoints.save_checkpoint(path, kind=task.name, extractor_state=..., heads_state=..., config=config, ...)``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pipeline.models.augment import augment
from pipeline.models.detector import BallDetector, FeatureExtractor

Labels = Mapping[str, torch.Tensor]


class Task:
    """Base task: shuffled batches and default augmentation; subclasses define the rest."""

    name: str = "task"
    augment_options: dict = {}  # keyword arguments for ``augment`` (its defaults where absent)

    def build(self, extractor: FeatureExtractor) -> nn.Module:
        """The trainable module: raw RGB patches in, the task's outputs out; has ``.extractor``."""
        raise NotImplementedError

    def targets(self, images: torch.Tensor, labels: Labels | None) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def loss(self, outputs, targets: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """(scalar loss to minimise, detached metrics for logging; always holds "loss")."""
        raise NotImplementedError

    def batches(self, labels: np.ndarray, batch_size: int, rng: np.random.Generator) -> Iterator[np.ndarray]:
        """One epoch of index batches over a dataset with these ball labels."""
        order = rng.permutation(len(labels))
        for start in range(0, len(order), batch_size):
            yield order[start:start + batch_size]

    def augment(self, images: torch.Tensor, labels: Labels | None,
                generator: torch.Generator) -> tuple[torch.Tensor, Labels | None]:
        xyr = None if labels is None else labels.get("xyr")
        images, xyr = augment(images, generator, xyr, **self.augment_options)
        if xyr is not None:
            labels = {**labels, "xyr": xyr}
        return images, labels


class DetectionTask(Task):
    """Fine-tuning the detector: BCE on the ball logit (ball patches weighted ``ball_weight``)
    plus ``reg_weight`` x L1 on (x, y, r) of the ball patches (no-ball patches have no position
    to regress)."""

    name = "detector"

    def __init__(self, reg_weight: float = 1.0, ball_weight: float = 1.0):
        self.reg_weight = reg_weight
        self.ball_weight = ball_weight

    def build(self, extractor: FeatureExtractor) -> BallDetector:
        return BallDetector(extractor.config, extractor=extractor)

    def targets(self, images: torch.Tensor, labels: Labels | None) -> dict[str, torch.Tensor]:
        label = labels["label"].to(images.device).float()
        xyr = labels["xyr"].to(images.device).float()
        return {"label": label, "xyr": torch.nan_to_num(xyr), "ball": label > 0.5}

    def loss(self, outputs, targets):
        logits, xyr = outputs
        weight = None if self.ball_weight == 1 else torch.full_like(logits[:1], self.ball_weight)
        bce = F.binary_cross_entropy_with_logits(logits, targets["label"], pos_weight=weight)
        ball = targets["ball"]
        # Sum over ball patches / their count: zero (with a graph) for a batch without balls.
        reg = F.l1_loss(xyr[ball], targets["xyr"][ball], reduction="sum") / (3 * ball.sum().clamp(min=1))
        loss = bce + self.reg_weight * reg
        accuracy = ((logits > 0) == ball).float().mean()
        return loss, {"loss": loss.item(), "bce": bce.item(), "l1": reg.item(), "accuracy": accuracy.item()}
