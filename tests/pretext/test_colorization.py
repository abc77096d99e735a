"""The grey input of the colorization and edge tasks reaches the extractor in its own input format."""

from __future__ import annotations

import torch

from pipeline.models import FeatureExtractor, ModelConfig
from pipeline.pretext import GrayEncoderDecoder


def test_a_grey_extractor_sees_the_luma_once_an_rgb_one_three_times():
    images = torch.rand(2, 3, 32, 32) * 255
    seen = {}
    for name in ("grey", "rgb"):
        extractor = FeatureExtractor(ModelConfig(input=name))
        extractor.register_forward_pre_hook(lambda m, args, name=name: seen.__setitem__(name, args[0]))
        GrayEncoderDecoder(extractor, 3)(images)
    assert seen["grey"].shape[1] == 1 and seen["rgb"].shape[1] == 3
    torch.testing.assert_close(seen["rgb"][:, 2:3], seen["grey"])
