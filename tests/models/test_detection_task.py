"""The detector fine-tuning behind the same Task interface as the pretext tasks."""

from __future__ import annotations

import numpy as np
import torch
from synthetic import train_steps

from pipeline.models import DetectionTask, FeatureExtractor


def _batch(n: int = 16):
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (n, 3, 32, 32), dtype=torch.uint8, generator=g)
    label = torch.arange(n) % 2
    xyr = torch.rand(n, 3, generator=g) * 0.5 + 0.25
    xyr[label == 0] = float("nan")
    return images, {"label": label, "xyr": xyr}


def test_a_few_steps_reduce_the_loss():
    task = DetectionTask()
    losses, metrics = train_steps(task, *_batch())
    assert losses[-1] < 0.7 * losses[0]
    assert set(metrics) == {"loss", "bce", "l1", "accuracy"}


def test_no_ball_batch_has_finite_loss_and_gradients():
    task = DetectionTask()
    model = task.build(FeatureExtractor())
    images, labels = _batch(4)
    labels = {"label": torch.zeros(4, dtype=torch.long), "xyr": torch.full((4, 3), float("nan"))}
    images, labels = task.augment(images, labels, torch.Generator().manual_seed(0))
    loss, _ = task.loss(model(images), task.targets(images, labels))
    loss.backward()
    assert torch.isfinite(loss) and all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_default_batches_cover_the_dataset_once():
    index = np.concatenate(list(DetectionTask().batches(np.zeros(10), 4, np.random.default_rng(0))))
    assert sorted(index) == list(range(10))
