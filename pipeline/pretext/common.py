"""Pieces shared by the colorization and edge tasks: grayscale input and the upsampling decoder."""

from __future__ import annotations

import torch
from torch import nn

from pipeline.models.detector import FeatureExtractor

# ITU-R BT.601 luma, the weights of cv2.COLOR_RGB2GRAY.
GRAY_WEIGHTS = (0.299, 0.587, 0.114)


def grayscale(images: torch.Tensor) -> torch.Tensor:
    """Raw RGB [N, 3, S, S] -> luma [N, 1, S, S], same value range (unrounded, unlike OpenCV's uint8)."""
    # Elementwise, in a fixed order: a sum over the channel axis is a reduction whose rounding
    # follows the memory layout and alignment, and the targets would differ from run to run.
    x = images.float()
    r, g, b = GRAY_WEIGHTS
    return (x[:, 0:1] * r + x[:, 1:2] * g) + x[:, 2:3] * b


class Decoder(nn.Module):
    """Feature map [N, C, S/8, S/8] -> [N, out, S, S]: three stride-2 transposed convs (kernel
    4, pad 1: exact doubling without the checkerboard of kernel 2) with ReLU, then a 3x3 conv to
    the output channels. The output is linear although the targets lie in 0..1: behind a
    sigmoid, mostly-dark edge targets drove the logits into saturation and the decoder froze
    at black; MSE on a linear output has no such trap."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        c = in_channels
        self.net = nn.Sequential(
            nn.ConvTranspose2d(c, c, 4, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(c, c // 2, 4, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(c // 2, c // 4, 4, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(c // 4, out_channels, 3, padding=1),
        )
        self.to(memory_format=torch.channels_last)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return self.net(features)


class GrayEncoderDecoder(nn.Module):
    """Raw RGB patches -> their luma (replicated to 3 channels for an RGB extractor, so it keeps the
    detector's input and its weights transfer unchanged) -> extractor -> decoder."""

    def __init__(self, extractor: FeatureExtractor, out_channels: int):
        super().__init__()
        self.extractor = extractor
        self.decoder = Decoder(extractor.config.channels[-1], out_channels)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        luma = grayscale(images)
        return self.decoder(self.extractor(luma.expand(-1, self.extractor.config.in_channels, -1, -1)))
