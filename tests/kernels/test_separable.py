"""The fused separable-layer kernel computes the PyTorch SeparableConv's function and gradients,
deterministically (bit-identical weight gradients across runs and thread counts)."""

from __future__ import annotations

import logging

import pytest
import torch
from fused_checks import assert_close_scaled, assert_matches_reference, assert_same_across_runs_and_threads

from pipeline.kernels import fused
from pipeline.models.detector import ModelConfig, SeparableConv

CL = torch.channels_last


def _layer(cin: int, cout: int, residual: bool, act: bool, seed: int = 0) -> SeparableConv:
    torch.manual_seed(seed)
    layer = SeparableConv(ModelConfig(), cin, cout, residual=residual, act=act).to(memory_format=CL)
    with torch.no_grad():  # non-trivial affine parameters (defaults are 1 and 0)
        layer.norm.weight.normal_(1.0, 0.5)
        layer.norm.bias.normal_(0.0, 0.5)
    return layer


def _params(layer: SeparableConv) -> list[torch.Tensor]:
    return [layer.depthwise.weight, layer.pointwise.weight, layer.norm.weight, layer.norm.bias]


def _run_fused(layer: SeparableConv, x: torch.Tensor, dy: torch.Tensor, x_grad: bool = True):
    """Output and gradients (x first, None when x needs none) of the fused kernel on copies of the layer's weights."""
    params = [p.detach().clone().requires_grad_() for p in _params(layer)]
    xx = x.detach().clone().requires_grad_(x_grad)
    y = fused.separable_forward(xx, *params, layer.norm.num_groups, layer.norm.eps, layer.residual, layer.act)
    y.backward(dy)
    return y.detach(), [xx.grad] + [p.grad for p in params]


def _run_torch(layer: SeparableConv, x: torch.Tensor, dy: torch.Tensor, x_grad: bool = True):
    layer.zero_grad(set_to_none=True)
    xx = x.detach().clone().requires_grad_(x_grad)
    y = layer(xx)
    y.backward(dy)
    return y.detach(), [xx.grad] + [p.grad.clone() for p in _params(layer)]


# (cin, cout, side, residual, act): every layer of the detector, with and without the ReLU.
LAYERS = [
    (3, 8, 32, False, True), (3, 8, 32, False, False),
    (8, 16, 32, False, True),
    (16, 32, 16, False, True), (16, 32, 16, False, False),
    (32, 32, 16, True, True), (32, 32, 16, True, False),
    (32, 32, 8, True, True), (32, 32, 8, True, False),
    (32, 32, 8, False, True),  # not in the model: a non-residual 32->32
]


@pytest.mark.parametrize("batch", [1, 3, 17])
@pytest.mark.parametrize("cin,cout,side,residual,act", LAYERS)
def test_matches_pytorch(fused_ext, cin, cout, side, residual, act, batch):
    layer = _layer(cin, cout, residual, act, seed=batch)
    x = torch.randn(batch, cin, side, side).contiguous(memory_format=CL)
    dy = torch.randn(batch, cout, side, side).contiguous(memory_format=CL)
    x_grad = cin != 3  # the first layer's input (images) needs no gradient; check that path too
    y_ref, g_ref = _run_torch(layer, x, dy, x_grad)
    y, g = _run_fused(layer, x, dy, x_grad)
    assert_matches_reference(y, g, y_ref, g_ref, ["grad x", "grad depthwise", "grad pointwise", "grad gamma",
                                                  "grad beta"])


def test_first_layer_input_gradient(fused_ext):
    """The 3-channel layer with an input that does need a gradient (generic scalar path)."""
    layer = _layer(3, 8, False, True)
    x = torch.randn(5, 3, 32, 32).contiguous(memory_format=CL)
    dy = torch.randn(5, 8, 32, 32).contiguous(memory_format=CL)
    _, g_ref = _run_torch(layer, x, dy)
    _, g = _run_fused(layer, x, dy)
    for a, b in zip(g, g_ref):
        assert_close_scaled(a, b, "grad")


@pytest.mark.parametrize("cin,cout,height,width,residual", [
    (32, 32, 5, 7, True), (16, 32, 2, 3, False), (8, 16, 1, 1, False), (32, 32, 9, 6, True),
    (5, 12, 6, 4, False),  # channel counts no layer uses: the generic (runtime-size) path
])
def test_other_shapes(fused_ext, cin, cout, height, width, residual):
    layer = _layer(cin, cout, residual, True)
    x = torch.randn(6, cin, height, width).contiguous(memory_format=CL)
    dy = torch.randn(6, cout, height, width).contiguous(memory_format=CL)
    y_ref, g_ref = _run_torch(layer, x, dy)
    y, g = _run_fused(layer, x, dy)
    assert_close_scaled(y, y_ref, "output")
    for a, b in zip(g, g_ref):
        assert_close_scaled(a, b, "grad")


def test_inference_and_reduced_gradient(fused_ext):
    """No grad needed: same output (no pre-norm values kept); y.sum() gives a stride-0 grad_output."""
    layer = _layer(32, 32, True, True)
    x = torch.randn(4, 32, 8, 8).contiguous(memory_format=CL)
    args = (*_params(layer), layer.norm.num_groups, layer.norm.eps, True, True)
    with torch.no_grad():
        assert_close_scaled(fused.separable_forward(x, *args), layer(x.clone()), "no-grad output")
    xx = x.clone().requires_grad_()
    fused.separable_forward(xx, *[p.detach() for p in args[:4]], *args[4:]).sum().backward()
    xr = x.clone().requires_grad_()
    layer(xr).sum().backward()
    assert_close_scaled(xx.grad, xr.grad, "grad x from sum()")


def _grads(layer: SeparableConv, x: torch.Tensor, dy: torch.Tensor) -> list[torch.Tensor]:
    """The output and every gradient (x and the four parameters)."""
    y, grads = _run_fused(layer, x, dy)
    return [y, *grads]


def test_bit_identical_across_runs_and_threads(fused_ext):
    layer = _layer(32, 32, True, True)
    x = torch.randn(37, 32, 8, 8).contiguous(memory_format=CL)  # several chunks and a partial one
    dy = torch.randn(37, 32, 8, 8).contiguous(memory_format=CL)
    assert_same_across_runs_and_threads(lambda: _grads(layer, x, dy))


def test_double_backward_raises(fused_ext):
    layer = _layer(16, 32, False, True)
    x = torch.randn(2, 16, 16, 16).contiguous(memory_format=CL).requires_grad_()
    params = [p.detach().clone().requires_grad_() for p in _params(layer)]
    y = fused.separable_forward(x, *params, 4, 1e-5, False, True)
    (gx,) = torch.autograd.grad(y, x, torch.randn_like(y), create_graph=True)
    with pytest.raises(RuntimeError):
        gx.sum().backward()


@pytest.mark.parametrize("bad", ["float64", "nchw", "shape", "groups"])
def test_bad_inputs_raise(fused_ext, bad):
    layer = _layer(32, 32, True, True)
    x = torch.randn(2, 32, 8, 8).contiguous(memory_format=CL)
    params = [p.detach() for p in _params(layer)]
    groups = 4
    if bad == "float64":
        x = x.double()
    elif bad == "nchw":
        x = x.contiguous()
    elif bad == "shape":
        params[0] = params[0][:16]
    else:
        groups = 3
    with pytest.raises(ValueError):
        fused.separable_forward(x, *params, groups, 1e-5, True, True)


def test_disabled_by_env(monkeypatch):
    monkeypatch.setenv("SSL_BALL_NO_FUSED", "1")
    assert fused.load() is None


def test_build_failure_falls_back(monkeypatch, caplog):
    import torch.utils.cpp_extension as cpp

    def fail(*args, **kwargs):
        raise RuntimeError("no compiler")

    monkeypatch.setattr(cpp, "load", fail)
    with caplog.at_level(logging.WARNING, logger=fused.__name__):
        assert fused._build() is None
    assert "no compiler" in caplog.text


def test_a_build_lock_left_by_a_killed_build_does_not_hang_the_next_run(fused_ext):
    """torch's build lock is a plain file: after a SIGKILL mid-build every later load would wait for
    it forever. ``load`` removes it under its own flock."""
    import subprocess
    import sys

    build_dir = fused._build_dir()
    (build_dir / "lock").touch()
    code = "from pipeline.kernels import fused; assert fused.load() is not None; print('loaded')"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and "loaded" in done.stdout, done.stderr[-2000:]
    assert not (build_dir / "lock").exists()


@pytest.mark.parametrize("cin,cout,residual", [(32, 32, True), (3, 8, False), (5, 12, False)])
def test_nan_propagates_as_in_pytorch(fused_ext, cin, cout, residual):
    """The training loop's NaN guard relies on a NaN reaching the loss: a ReLU written as
    max(x, 0) in the wrong operand order would turn it into 0."""
    layer = _layer(cin, cout, residual, True)
    x = torch.randn(3, cin, 8, 8)
    x[1, 0, 4, 4] = float("nan")
    x = x.contiguous(memory_format=CL)
    y, _ = _run_fused(layer, x, torch.ones(3, cout, 8, 8).contiguous(memory_format=CL))
    with torch.no_grad():
        expected = layer(x)
    assert torch.isnan(expected[1]).any() and not torch.isnan(expected[0]).any()
    assert torch.equal(torch.isnan(y), torch.isnan(expected))
