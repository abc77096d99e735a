"""Parameter counts, shapes and input normalisation of the detector (pinned to the paper's sizes)."""

from __future__ import annotations

import pytest
import torch

from pipeline.models import BallDetector, FeatureExtractor, ModelConfig, count_parameters


def test_parameter_counts_match_the_paper():
    detector = BallDetector()
    # 12 bias-free depthwise-separable layers (12,715) + their norm affine parameters (688).
    assert count_parameters(detector.extractor) == 13_403
    assert count_parameters(detector.classifier) == 69_825
    assert count_parameters(detector.regressor) == 328_707
    assert count_parameters(BallDetector(ModelConfig(norm="batch")).extractor) == 13_403


@pytest.mark.parametrize("norm", ["group", "batch"])
def test_shapes(norm):
    detector = BallDetector(ModelConfig(norm=norm))
    images = torch.randint(0, 256, (5, 3, 32, 32), dtype=torch.uint8)
    assert detector.extractor(images).shape == (5, 32, 4, 4)
    logits, xyr = detector(images)
    assert logits.shape == (5,) and xyr.shape == (5, 3)
    assert ((xyr > 0) & (xyr < 1)).all()


def test_other_patch_size():
    config = ModelConfig(patch_size=48)
    assert config.feature_dim == 32 * 6 * 6
    logits, xyr = BallDetector(config)(torch.rand(2, 3, 48, 48) * 255)
    assert logits.shape == (2,) and xyr.shape == (2, 3)


def test_invalid_config_lists_problems():
    with pytest.raises(ValueError, match="patch_size.*norm"):
        ModelConfig(patch_size=30, norm="layer")


def test_input_normalisation_is_inside_the_model():
    torch.manual_seed(0)
    extractor = FeatureExtractor().eval()
    images = torch.randint(0, 256, (3, 3, 32, 32), dtype=torch.uint8)
    mean = torch.tensor(extractor.config.mean).view(1, 3, 1, 1)
    std = torch.tensor(extractor.config.std).view(1, 3, 1, 1)
    manual = (images.float() - mean) / std
    x = manual
    for stage in extractor.stages:
        x = stage(x)
    torch.testing.assert_close(extractor(images), x, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(extractor(images.float()), extractor(images))


def test_group_norm_output_does_not_depend_on_the_batch():
    detector = BallDetector()
    images = torch.rand(8, 3, 32, 32) * 255
    torch.testing.assert_close(detector(images)[0][:2], detector(images[:2])[0], rtol=1e-4, atol=1e-5)


def test_functional_call_for_maml():
    """MAML runs the detector on substituted parameters and differentiates through an inner step."""
    detector = BallDetector()
    images = torch.rand(4, 3, 32, 32) * 255
    params = dict(detector.named_parameters())
    logits, xyr = torch.func.functional_call(detector, params, (images,))
    torch.testing.assert_close(logits, detector(images)[0])
    inner = logits.square().mean() + xyr.square().mean()
    grads = torch.autograd.grad(inner, list(params.values()), create_graph=True)
    adapted = {k: v - 0.1 * g for (k, v), g in zip(params.items(), grads)}
    outer = torch.func.functional_call(detector, adapted, (images,))[0].square().mean()
    outer.backward()
    assert detector.extractor.stages[0][0].depthwise.weight.grad is not None


def _plain_extractor(extractor: FeatureExtractor, images: torch.Tensor) -> torch.Tensor:
    """The extractor's maths written plainly (NCHW, conv 1x1, x + y then ReLU, ReLU before the pool)."""
    config = extractor.config
    mean = torch.tensor(config.mean).view(1, 3, 1, 1)
    std = torch.tensor(config.std).view(1, 3, 1, 1)
    x = (images.float() - mean) / std
    for stage in extractor.stages:
        for layer in stage:
            if isinstance(layer, torch.nn.MaxPool2d):
                x = torch.nn.functional.max_pool2d(x, 2)
            elif not isinstance(layer, torch.nn.ReLU):
                y = layer.norm(layer.pointwise(layer.depthwise(x)))
                x = torch.relu(x + y if layer.residual else y)
    return x


def test_training_path_has_the_plain_maths():
    """The layers as built (in-place residual add, ReLU after the pool): outputs and every
    gradient equal the plain layers'."""
    torch.manual_seed(0)
    detector = BallDetector()
    images = torch.randint(0, 256, (6, 3, 32, 32), dtype=torch.uint8)
    features = detector.extractor(images)
    plain = _plain_extractor(detector.extractor, images)
    torch.testing.assert_close(features, plain, rtol=1e-4, atol=1e-5)
    weights = torch.randn_like(plain)
    params = list(detector.extractor.parameters())
    ours = torch.autograd.grad((features * weights).sum(), params)
    ref = torch.autograd.grad((plain * weights).sum(), params)
    for (name, _), a, b in zip(detector.extractor.named_parameters(), ours, ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * b.abs().max().item(), msg=name)  # float rounding
    with torch.no_grad():
        torch.testing.assert_close(detector.extractor(images), features.detach())


def test_relu_sits_after_each_pool():
    extractor = FeatureExtractor()
    for stage in extractor.stages:
        assert isinstance(stage[-2], torch.nn.MaxPool2d) and isinstance(stage[-1], torch.nn.ReLU)
        assert not stage[-3].act and all(layer.act for layer in stage[:-3])
    empty = FeatureExtractor(ModelConfig(backbone_layers=0))
    assert len(empty.stages[2]) == 1  # a stage without layers is only its pool
    assert empty(torch.rand(2, 3, 32, 32) * 255).shape == (2, 32, 4, 4)
