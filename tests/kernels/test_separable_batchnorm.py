"""The fused separable-layer kernel with BatchNorm computes PyTorch's SeparableConv(norm="batch"):
output, gradients and running statistics in training (the batch's statistics) and in eval (the
running ones), deterministically."""

from __future__ import annotations

import pytest
import torch
from fused_checks import assert_close_scaled, assert_matches_reference, assert_same_across_runs_and_threads

from pipeline.kernels import fused
from pipeline.models.detector import ModelConfig, SeparableConv

CL = torch.channels_last
NAMES = ["grad x", "grad depthwise", "grad pointwise", "grad gamma", "grad beta"]


def _layer(cin: int, cout: int, residual: bool, act: bool, seed: int = 0) -> SeparableConv:
    torch.manual_seed(seed)
    layer = SeparableConv(ModelConfig(norm="batch"), cin, cout, residual=residual, act=act).to(memory_format=CL)
    with torch.no_grad():  # non-trivial affine parameters and running statistics
        # Pointwise weights away from 0: the batch norm divides their scale out, so a near-zero
        # weight's gradient is a cancellation of rounding errors in both implementations.
        w = layer.pointwise.weight
        w.copy_(torch.sign(w) * (0.2 + w.abs()))
        layer.norm.weight.normal_(1.0, 0.5)
        layer.norm.bias.normal_(0.0, 0.5)
        layer.norm.running_mean.normal_(0.0, 0.3)
        layer.norm.running_var.uniform_(0.5, 2.0)
    return layer


def _copy(layer: SeparableConv) -> SeparableConv:
    twin = SeparableConv(ModelConfig(norm="batch"), layer.depthwise.in_channels, layer.pointwise.out_channels,
                         residual=layer.residual, act=layer.act).to(memory_format=CL)
    twin.load_state_dict(layer.state_dict())
    return twin.train(layer.training)


def _params(layer: SeparableConv) -> list[torch.Tensor]:
    return [layer.depthwise.weight, layer.pointwise.weight, layer.norm.weight, layer.norm.bias]


def _run(layer: SeparableConv, x: torch.Tensor, dy: torch.Tensor, fused_path: bool, x_grad: bool = True):
    """Output, gradients (x first) and the layer's norm afterwards, on a copy of ``layer``."""
    layer = _copy(layer)
    xx = x.detach().clone().requires_grad_(x_grad)
    if fused_path:
        y = fused.separable_batchnorm_forward(xx, layer.depthwise.weight, layer.pointwise.weight, layer.norm,
                                              layer.residual, layer.act)
    else:
        y = layer(xx)
    y.backward(dy)
    return y.detach(), [xx.grad] + [p.grad for p in _params(layer)], layer.norm


# (cin, cout, side, residual, act): the detector's layers, with and without the ReLU.
LAYERS = [
    (1, 8, 32, False, True), (3, 8, 32, False, False), (8, 16, 32, False, True), (16, 32, 16, False, False),
    (32, 32, 16, True, True), (32, 32, 8, True, False), (32, 32, 4, True, True), (5, 12, 6, False, True),
]


@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("batch", [1, 17])
@pytest.mark.parametrize("cin,cout,side,residual,act", LAYERS)
def test_matches_pytorch(fused_ext, cin, cout, side, residual, act, batch, training):
    layer = _layer(cin, cout, residual, act, seed=batch).train(training)
    x = (torch.randn(batch, cin, side, side) * 3 + 1).contiguous(memory_format=CL)  # off-centre: the mean matters
    dy = torch.randn(batch, cout, side, side).contiguous(memory_format=CL)
    x_grad = cin > 3
    y_ref, g_ref, norm_ref = _run(layer, x, dy, False, x_grad)
    y, g, norm = _run(layer, x, dy, True, x_grad)
    if cin == 1 and training:
        # One input channel: each output channel is its pointwise weight times one map, whose scale
        # the batch's statistics divide out; that weight's gradient is ~0, in both a cancellation.
        for grads in (g, g_ref):
            assert grads[2].abs().max() <= 1e-3 * grads[3].abs().max()
        g[2] = g_ref[2] = None
    assert_matches_reference(y, g, y_ref, g_ref, NAMES)
    for name in ("running_mean", "running_var", "num_batches_tracked"):
        torch.testing.assert_close(getattr(norm, name), getattr(norm_ref, name), rtol=1e-5, atol=1e-6,
                                   msg=lambda m, name=name: f"{name}: {m}")


def test_cumulative_average_without_momentum(fused_ext):
    layer = _layer(16, 32, False, True)
    layer.norm.momentum = None
    x = torch.randn(6, 16, 8, 8).contiguous(memory_format=CL)
    dy = torch.randn(6, 32, 8, 8).contiguous(memory_format=CL)
    _, _, norm_ref = _run(layer, x, dy, False)
    _, _, norm = _run(layer, x, dy, True)
    torch.testing.assert_close(norm.running_var, norm_ref.running_var)


def test_bit_identical_across_runs_and_threads(fused_ext):
    layer = _layer(32, 32, True, True).train()
    x = torch.randn(37, 32, 8, 8).contiguous(memory_format=CL)  # several chunks and a partial one
    dy = torch.randn(37, 32, 8, 8).contiguous(memory_format=CL)

    def run():
        y, grads, norm = _run(layer, x, dy, True)
        return [y, *grads, norm.running_mean, norm.running_var]

    assert_same_across_runs_and_threads(run)


def test_one_value_per_channel_in_training_is_refused(fused_ext):
    layer = _layer(8, 16, False, True).train()
    x = torch.randn(1, 8, 1, 1).contiguous(memory_format=CL)
    with pytest.raises(ValueError, match="more than one value"):
        fused.separable_batchnorm_forward(x, layer.depthwise.weight, layer.pointwise.weight, layer.norm, False, True)


def test_inference_leaves_the_running_statistics_alone(fused_ext):
    layer = _layer(32, 32, True, True).eval()
    before = layer.norm.running_mean.clone(), layer.norm.running_var.clone()
    x = torch.randn(4, 32, 8, 8).contiguous(memory_format=CL)
    with torch.no_grad():
        y = fused.separable_batchnorm_forward(x, layer.depthwise.weight, layer.pointwise.weight, layer.norm, True,
                                              True)
        assert_close_scaled(y, layer(x.clone()), "eval output")
    assert torch.equal(layer.norm.running_mean, before[0]) and torch.equal(layer.norm.running_var, before[1])
