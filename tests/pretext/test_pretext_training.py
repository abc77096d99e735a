"""Every registered task trains through the common interface: a few AdamW steps cut its loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic import train_steps

from pipeline.models import FeatureExtractor
from pipeline.pretext import TASKS


def _batch():
    g = torch.Generator().manual_seed(0)
    # Smooth random patches (upsampled noise) in one tint, so edges and colours are learnable in a few steps.
    low = torch.randint(0, 256, (16, 1, 8, 8), generator=g).float()
    tint = torch.tensor([1.0, 0.8, 0.4]).view(1, 3, 1, 1)
    images = torch.nn.functional.interpolate(low, size=32, mode="bilinear", align_corners=False) * tint
    label = torch.arange(16) % 2
    xyr = torch.full((16, 3), float("nan"))
    return images.round().to(torch.uint8), {"label": label, "xyr": xyr}


@pytest.mark.parametrize("name", sorted(TASKS))
def test_a_few_steps_reduce_the_loss(name):
    task = TASKS[name]()
    losses, metrics = train_steps(task, *_batch())
    assert losses[-1] < 0.8 * losses[0], losses


@pytest.mark.parametrize("name", sorted(TASKS))
def test_augmented_batch_goes_through(name):
    task = TASKS[name]()
    model = task.build(FeatureExtractor())
    images, labels = _batch()
    index = next(iter(task.batches(labels["label"].numpy(), 8, np.random.default_rng(0))))
    images, labels = task.augment(images[index], {k: v[index] for k, v in labels.items()},
                                  torch.Generator().manual_seed(0))
    loss, metrics = task.loss(model(images), task.targets(images, labels))
    loss.backward()
    assert torch.isfinite(loss) and "loss" in metrics
    assert model.extractor is not None
