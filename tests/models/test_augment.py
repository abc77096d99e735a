"""Batch augmentation: seeded, value range kept, flips move the ball's (x, y) with the pixels."""

from __future__ import annotations

import pytest
import torch

from pipeline.models import augment, flip_xyr


def _ball_patch(cx: float, cy: float) -> torch.Tensor:
    """A 32x32 patch with a bright 4x4 square whose centre is (cx, cy) in patch fractions."""
    img = torch.zeros(3, 32, 32)
    x0, y0 = int(cx * 32) - 2, int(cy * 32) - 2
    img[:, y0:y0 + 4, x0:x0 + 4] = 255
    return img


def _centre(img: torch.Tensor) -> tuple[float, float]:
    ys, xs = torch.nonzero(img[0] > 128, as_tuple=True)
    return (xs.float().mean().item() + 0.5) / 32, (ys.float().mean().item() + 0.5) / 32


def test_flips_move_the_targets_with_the_pixels():
    images = torch.stack([_ball_patch(0.25, 0.375)] * 16)
    xyr = torch.tensor([[0.25, 0.375, 0.1]]).repeat(16, 1)
    out, xyr_out = augment(images, torch.Generator().manual_seed(0), xyr, hflip=0.5, vflip=0.5,
                           brightness=0, contrast=0, color=0, blur=0)
    flipped = 0
    for img, (x, y, r) in zip(out, xyr_out.tolist()):
        assert _centre(img) == (x, y) and r == pytest.approx(0.1)
        flipped += x != 0.25
    assert 0 < flipped < 16


def test_flip_xyr_keeps_nan():
    xyr = torch.tensor([[0.2, 0.3, 0.1], [float("nan")] * 3])
    out = flip_xyr(xyr, torch.tensor([True, True]), torch.tensor([False, True]))
    torch.testing.assert_close(out[0], torch.tensor([0.8, 0.3, 0.1]))
    assert out[1].isnan().all()


def test_seeded_and_in_range():
    images = torch.randint(0, 256, (32, 3, 32, 32), dtype=torch.uint8)
    a, _ = augment(images, torch.Generator().manual_seed(5), blur=0.5)
    b, _ = augment(images, torch.Generator().manual_seed(5), blur=0.5)
    torch.testing.assert_close(a, b)
    assert a.dtype == torch.float32 and a.min() >= 0 and a.max() <= 255
    assert not torch.equal(a, images.float())
