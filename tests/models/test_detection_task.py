"""The detector fine-tuning behind the same Task interface as the pretext tasks."""

from __future__ import annotations

import numpy as np
import pytest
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


def test_loss_weights_balls_and_the_circle_as_asked():
    """BCE with ball patches weighted ``ball_weight`` and ``reg_weight`` x mean L1 of the ball
    patches' (x, y, r), against a hand-written reference."""
    logits = torch.tensor([2.0, -1.0, 0.5, -3.0])
    label = torch.tensor([1.0, 0.0, 1.0, 0.0])
    xyr = torch.tensor([[0.5, 0.5, 0.3], [0.1, 0.1, 0.1], [0.4, 0.6, 0.2], [0.9, 0.9, 0.9]])
    true = torch.tensor([[0.6, 0.5, 0.25], [0.0, 0.0, 0.0], [0.4, 0.5, 0.3], [0.0, 0.0, 0.0]])
    task = DetectionTask(reg_weight=10.0, ball_weight=3.0)
    loss, metrics = task.loss((logits, xyr), {"label": label, "xyr": true, "ball": label > 0.5})
    p = torch.sigmoid(logits)
    bce = -(3.0 * label * torch.log(p) + (1 - label) * torch.log(1 - p)).mean()
    l1 = (0.1 + 0.0 + 0.05 + 0.0 + 0.1 + 0.1) / 6
    assert metrics["bce"] == pytest.approx(float(bce), rel=1e-6) and metrics["l1"] == pytest.approx(l1, rel=1e-6)
    assert float(loss) == pytest.approx(float(bce) + 10.0 * l1, rel=1e-6)
