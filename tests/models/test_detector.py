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


def test_spqr_pool_layout_has_a_sixth_of_the_multiply_adds():
    def macs(config):
        sizes, side = [], config.patch_size
        layer = 0
        for stage in FeatureExtractor(config).stages:
            for module in stage:
                if isinstance(module, torch.nn.MaxPool2d):
                    side //= 2
                elif hasattr(module, "pointwise"):
                    layer += 1
                    cin, cout = module.pointwise.in_channels, module.pointwise.out_channels
                    sizes.append(side * side * (9 * cin + cin * cout))
        return sum(sizes), layer

    default, layers = macs(ModelConfig())
    early, same_layers = macs(ModelConfig(pool_after=(1, 2, 3)))
    assert layers == same_layers == 12
    # By hand, per layer side^2 x (9 cin + cin cout): 32^2 x 51 + 32^2 x 200 + 16^2 x 656 + 3 x 16^2 x 1312
    # + 6 x 8^2 x 1312; and 32^2 x 51 + 16^2 x 200 + 8^2 x 656 + 9 x 4^2 x 1312.
    assert default == 1_936_384 and early == 334_336
    assert FeatureExtractor(ModelConfig(pool_after=(1, 2, 3)))(torch.rand(2, 3, 32, 32)).shape == (2, 32, 4, 4)


def test_grey_models_take_the_y_channel_exactly_as_opencv_computes_it():
    import cv2
    import numpy as np

    from pipeline.models.detector import luma

    rgb = np.random.default_rng(0).integers(0, 256, (4, 32, 32, 3), dtype=np.uint8)
    want = np.stack([cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in rgb]).astype(np.float32)
    got = luma(torch.from_numpy(rgb).permute(0, 3, 1, 2))[:, 0].numpy()
    np.testing.assert_array_equal(got, want)
    detector = BallDetector(ModelConfig(input="grey")).eval()
    assert detector.extractor.stages[0][0].depthwise.in_channels == 1
    with torch.no_grad():  # an RGB batch and its Y give the same outputs
        a = detector(torch.from_numpy(rgb).permute(0, 3, 1, 2).float())
        b = detector(torch.from_numpy(want)[:, None])
    torch.testing.assert_close(a, b)


def test_folded_batchnorm_computes_what_eval_mode_batchnorm_computes():
    from pipeline.models.detector import fold_batchnorm

    torch.manual_seed(0)
    detector = BallDetector(ModelConfig(norm="batch", input="grey", pool_after=(1, 2, 3)))
    with torch.no_grad():
        for m in detector.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-1, 1)
                m.running_var.uniform_(0.5, 2)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.5, 0.5)
    detector.eval()
    folded = fold_batchnorm(detector)
    assert folded.config.norm == "none" and not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    assert folded.extractor.stages[0][0].pointwise.bias is not None
    x = torch.rand(8, 1, 32, 32) * 255
    with torch.no_grad():
        for got, want in zip(folded(x), detector(x)):
            torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    group = BallDetector()
    assert fold_batchnorm(group) is group


def test_residual_after_relu_is_spqrs_order():
    config = ModelConfig(norm="none", residual_after_relu=True, backbone_layers=1)
    layer = FeatureExtractor(config).stages[-1][0]  # the residual layer: the last stage, before its pool
    assert layer.residual
    x = torch.randn(2, 32, 4, 4)
    with torch.no_grad():
        want = torch.relu(layer.pointwise(layer.depthwise(x))) + x
        torch.testing.assert_close(layer(x.clone()), want)
