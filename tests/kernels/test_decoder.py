"""The fused decoder kernel computes the PyTorch Decoder's function and gradients, deterministically
(bit-identical weight gradients across runs and thread counts)."""

from __future__ import annotations

import pytest
import torch
from fused_checks import assert_close_scaled, assert_matches_reference, assert_same_across_runs_and_threads

from pipeline.kernels import fused
from pipeline.pretext.common import Decoder

CL = torch.channels_last


def _decoder(c: int, out: int, seed: int = 0) -> Decoder:
    torch.manual_seed(seed)
    dec = Decoder(c, out)
    with torch.no_grad():  # non-trivial biases (some units dead, some alive)
        for m in dec.net:
            if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
                m.bias.normal_(0.0, 0.1)
    return dec


def _weights(dec: Decoder) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    convs = [m for m in dec.net if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))]
    return [m.weight for m in convs], [m.bias for m in convs]


def _run_fused(dec: Decoder, x: torch.Tensor, dy: torch.Tensor, x_grad: bool = True):
    """Output and gradients (x first, then weight/bias of each layer) on copies of the decoder's parameters."""
    ws, bs = _weights(dec)
    ws = [w.detach().clone().requires_grad_() for w in ws]
    bs = [b.detach().clone().requires_grad_() for b in bs]
    xx = x.detach().clone().requires_grad_(x_grad)
    y = fused.decoder_forward(xx, ws, bs)
    y.backward(dy)
    grads = [xx.grad]
    for w, b in zip(ws, bs):
        grads += [w.grad, b.grad]
    return y.detach(), grads


def _run_torch(dec: Decoder, x: torch.Tensor, dy: torch.Tensor, x_grad: bool = True):
    dec.zero_grad(set_to_none=True)
    xx = x.detach().clone().requires_grad_(x_grad)
    y = dec(xx)
    y.backward(dy)
    ws, bs = _weights(dec)
    grads = [xx.grad]
    for w, b in zip(ws, bs):
        grads += [w.grad.clone(), b.grad.clone()]
    return y.detach(), grads


NAMES = ["grad x"] + [f"grad {k} {i}" for i in range(1, 5) for k in ("weight", "bias")]


def _compare(dec: Decoder, x: torch.Tensor, dy: torch.Tensor, x_grad: bool = True) -> None:
    y_ref, g_ref = _run_torch(dec, x, dy, x_grad)
    y, g = _run_fused(dec, x, dy, x_grad)
    assert_matches_reference(y, g, y_ref, g_ref, NAMES)


@pytest.mark.parametrize("batch", [1, 3, 17])
@pytest.mark.parametrize("out", [3, 1])
def test_matches_pytorch(fused_ext, out, batch):
    dec = _decoder(32, out, seed=batch)
    x = torch.randn(batch, 32, 4, 4).contiguous(memory_format=CL)
    dy = torch.randn(batch, out, 32, 32).contiguous(memory_format=CL)
    _compare(dec, x, dy)


@pytest.mark.parametrize("c,out,height,width", [
    (32, 3, 3, 5), (32, 1, 2, 2), (32, 3, 1, 1),  # other map sizes
    (16, 3, 4, 4), (16, 1, 3, 2),                 # c = 16 (c/4 = 4: the scalar paths)
    (20, 2, 2, 3), (8, 5, 2, 2), (64, 4, 2, 2),   # channel counts the model does not use
])
def test_other_shapes(fused_ext, c, out, height, width):
    dec = _decoder(c, out)
    x = torch.randn(5, c, height, width).contiguous(memory_format=CL)
    dy = torch.randn(5, out, 8 * height, 8 * width).contiguous(memory_format=CL)
    _compare(dec, x, dy)


def test_no_input_gradient_and_inference(fused_ext):
    dec = _decoder(32, 3)
    x = torch.randn(4, 32, 4, 4).contiguous(memory_format=CL)
    dy = torch.randn(4, 3, 32, 32).contiguous(memory_format=CL)
    _compare(dec, x, dy, x_grad=False)
    ws, bs = _weights(dec)
    with torch.no_grad():
        assert_close_scaled(fused.decoder_forward(x, ws, bs), dec(x), "no-grad output")


def test_reduced_gradient(fused_ext):
    """y.sum() gives a stride-0 grad_output (made contiguous by the wrapper)."""
    dec = _decoder(32, 1)
    x = torch.randn(3, 32, 4, 4).contiguous(memory_format=CL)
    xx = x.clone().requires_grad_()
    ws, bs = _weights(dec)
    fused.decoder_forward(xx, [w.detach() for w in ws], [b.detach() for b in bs]).sum().backward()
    xr = x.clone().requires_grad_()
    dec(xr).sum().backward()
    assert_close_scaled(xx.grad, xr.grad, "grad x from sum()")


def test_bit_identical_across_runs_and_threads(fused_ext):
    dec = _decoder(32, 3)
    x = torch.randn(37, 32, 4, 4).contiguous(memory_format=CL)  # several chunks and a partial one
    dy = torch.randn(37, 3, 32, 32).contiguous(memory_format=CL)

    def run():
        y, grads = _run_fused(dec, x, dy)
        return [y, *grads]

    assert_same_across_runs_and_threads(run)


def test_double_backward_raises(fused_ext):
    dec = _decoder(32, 3)
    x = torch.randn(2, 32, 4, 4).contiguous(memory_format=CL).requires_grad_()
    ws, bs = _weights(dec)
    y = fused.decoder_forward(x, [w.detach().clone().requires_grad_() for w in ws], [b.detach() for b in bs])
    (gx,) = torch.autograd.grad(y, x, torch.randn_like(y), create_graph=True)
    with pytest.raises(RuntimeError):
        gx.sum().backward()


@pytest.mark.parametrize("bad", ["float64", "nchw", "3d", "empty", "channels", "weight_shape", "bias_shape",
                                 "count", "weight_dtype"])
def test_bad_inputs_raise(fused_ext, bad):
    dec = _decoder(32, 3)
    x = torch.randn(2, 32, 4, 4).contiguous(memory_format=CL)
    ws, bs = (list(t.detach() for t in ts) for ts in _weights(dec))
    if bad == "float64":
        x = x.double()
    elif bad == "nchw":
        x = torch.randn(2, 32, 4, 5)
    elif bad == "3d":
        x = x[0]
    elif bad == "empty":
        x = x[:0]
    elif bad == "channels":
        x = torch.randn(2, 16, 4, 4).contiguous(memory_format=CL)
    elif bad == "weight_shape":
        ws[1] = ws[1][:, :8]
    elif bad == "bias_shape":
        bs[3] = bs[3][:2]
    elif bad == "count":
        ws = ws[:3]
    else:
        ws[0] = ws[0].double()
    with pytest.raises(ValueError):
        fused.decoder_forward(x, ws, bs)


def test_nan_propagates_as_in_pytorch(fused_ext):
    """The training loop's NaN guard relies on a NaN reaching the loss (a ReLU as max(x, 0) in the
    wrong operand order turns it into 0)."""
    dec = _decoder(32, 3)
    with torch.no_grad():
        dec.net[0].weight[0, 0, 1, 1] = float("nan")
    x = torch.randn(2, 32, 4, 4).contiguous(memory_format=CL)
    y, _ = _run_fused(dec, x, torch.ones(2, 3, 32, 32).contiguous(memory_format=CL))
    with torch.no_grad():
        expected = dec(x)
    assert torch.isnan(expected).any()
    assert torch.equal(torch.isnan(y), torch.isnan(expected))
