"""Batch augmentation on the tensor (one set of vectorised ops per batch, no per-sample loop).

Every random draw comes from the caller's ``torch.Generator`` (on the CPU; the draws are tiny
and then moved to the images' device), so a seeded loop is reproducible on any device.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

# 3x3 binomial (Gaussian-like, sigma ~0.85 px) blur kernel.
_BLUR = torch.tensor([1.0, 2.0, 1.0])
_BLUR = (_BLUR[:, None] * _BLUR[None, :] / 16).view(1, 1, 3, 3)


def _uniform(generator: torch.Generator, shape: tuple[int, ...], spread: float, device) -> torch.Tensor:
    """Factors in 1 +- spread."""
    u = torch.rand(shape, generator=generator)
    return (1 + spread * (2 * u - 1)).to(device)


def flip_xyr(xyr: torch.Tensor, horizontal: torch.Tensor, vertical: torch.Tensor) -> torch.Tensor:
    """(x, y, r) after mirroring: x -> 1 - x where ``horizontal``, y -> 1 - y where ``vertical``.

    Coordinates are fractions of the patch side with 0 at the left / top edge (not at the first
    pixel's centre), so a mirror is exactly 1 - x. NaN (no ball) stays NaN.
    """
    x, y, r = xyr.unbind(1)
    return torch.stack([torch.where(horizontal, 1 - x, x), torch.where(vertical, 1 - y, y), r], 1)


def augment(images: torch.Tensor, generator: torch.Generator, xyr: torch.Tensor | None = None, *,
            hflip: float = 0.5, vflip: float = 0.0, brightness: float = 0.2, contrast: float = 0.2,
            color: float = 0.05, blur: float = 0.2) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Randomly flipped, jittered and blurred copies of raw RGB patches [N, 3, S, S] (0..255).

    Per sample: mirror left-right with probability ``hflip`` (up-down with ``vflip``; off by
    default since the camera never sees the world upside down), scale contrast about the
    patch's mean and brightness by 1 +- the given spreads, scale each channel by 1 +- ``color``
    (a white-balance shift, the "hue" change a NAO camera actually makes), and 3x3-blur with
    probability ``blur``. Returns float images in 0..255 and ``xyr`` flipped to match.
    """
    n = images.shape[0]
    device = images.device
    x = images.float()
    h = (torch.rand(n, generator=generator) < hflip).to(device)
    v = (torch.rand(n, generator=generator) < vflip).to(device)
    x = torch.where(h.view(n, 1, 1, 1), x.flip(3), x)
    x = torch.where(v.view(n, 1, 1, 1), x.flip(2), x)
    if xyr is not None:
        xyr = flip_xyr(xyr, h, v)

    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    c = _uniform(generator, (n, 1, 1, 1), contrast, device)
    gain = _uniform(generator, (n, 1, 1, 1), brightness, device) * _uniform(generator, (n, 3, 1, 1), color, device)
    x = ((x - mean) * c + mean) * gain

    b = (torch.rand(n, generator=generator) < blur).to(device)
    if b.any():
        blurred = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), _BLUR.to(device).expand(3, 1, 3, 3), groups=3)
        x = torch.where(b.view(n, 1, 1, 1), blurred, x)
    return x.clamp_(0, 255), xyr
