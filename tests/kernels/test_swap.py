"""``fused_layers`` swaps a model's layers for fused twins on the same parameters, and back."""

from __future__ import annotations

import pytest
import torch

from pipeline.kernels import FusedDecoder, FusedSeparableConv, fused, fused_layers
from pipeline.models.detector import BallDetector, ModelConfig, SeparableConv
from pipeline.pretext.common import Decoder, GrayEncoderDecoder

CL = torch.channels_last


def _model(norm: str = "group") -> GrayEncoderDecoder:
    torch.manual_seed(0)
    return GrayEncoderDecoder(BallDetector(ModelConfig(norm=norm)).extractor, 3).to(memory_format=CL)


def _images(n: int = 4) -> torch.Tensor:
    return torch.randint(0, 256, (n, 3, 32, 32), generator=torch.Generator().manual_seed(1)).float().contiguous(
        memory_format=CL)


def _counting(monkeypatch) -> list[str]:
    calls = []
    for name in ("separable_forward", "decoder_forward"):
        real = getattr(fused, name)
        monkeypatch.setattr(fused, name, lambda *args, real=real, name=name: calls.append(name) or real(*args))
    return calls


def test_inside_every_layer_is_a_twin_on_the_same_parameters_and_afterwards_the_original(fused_ext, monkeypatch):
    model = _model()
    originals = dict(model.named_modules())
    keys = {k: v.data_ptr() for k, v in model.state_dict().items()}
    layers = sum(isinstance(m, SeparableConv) for m in model.modules())
    calls = _counting(monkeypatch)
    with fused_layers(model) as on:
        assert on
        inside = dict(model.named_modules())
        assert sum(isinstance(m, FusedSeparableConv) for m in inside.values()) == layers == 12
        assert sum(isinstance(m, FusedDecoder) for m in inside.values()) == 1
        # The same state_dict keys on the same tensors: checkpoints and the optimizer see no change.
        assert {k: v.data_ptr() for k, v in model.state_dict().items()} == keys
        y = model(_images())
    assert calls.count("separable_forward") == 12 and calls.count("decoder_forward") == 1
    assert dict(model.named_modules()).keys() == originals.keys()
    assert all(m is originals[name] for name, m in model.named_modules())
    calls.clear()
    torch.testing.assert_close(model(_images()), y, rtol=1e-4, atol=1e-3)
    assert not calls


def test_gradients_reach_the_original_parameters(fused_ext):
    model, reference = _model(), _model()
    with fused_layers(model):
        model(_images()).square().mean().backward()
    reference(_images()).square().mean().backward()
    for (name, p), q in zip(model.named_parameters(), reference.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-3, atol=1e-5, msg=name)


def test_the_originals_are_back_after_an_error(fused_ext):
    model = _model()
    with pytest.raises(RuntimeError, match="boom"), fused_layers(model):
        raise RuntimeError("boom")
    assert not any(isinstance(m, (FusedSeparableConv, FusedDecoder)) for m in model.modules())


def test_input_the_kernels_do_not_take_runs_through_the_original_layers(fused_ext, monkeypatch):
    torch.manual_seed(0)
    layer = SeparableConv(ModelConfig(), 16, 32)
    decoder = Decoder(32, 3)
    calls = _counting(monkeypatch)
    x = torch.randn(3, 16, 8, 8)  # NCHW: not channels_last
    torch.testing.assert_close(FusedSeparableConv(layer)(x), layer(x))
    f = torch.randn(3, 32, 4, 4, dtype=torch.float64)
    torch.testing.assert_close(FusedDecoder(decoder.double())(f), decoder(f))
    assert not calls


def test_off_or_unbuildable_leaves_the_model_alone(monkeypatch):
    model = _model()
    before = list(model.modules())
    with fused_layers(model, enabled=False) as on:
        assert not on and list(model.modules()) == before
    monkeypatch.setenv("SSL_BALL_NO_FUSED", "1")
    with fused_layers(model) as on:
        assert not on and list(model.modules()) == before


def test_batchnorm_layers_are_twins_that_train_as_pytorch_does(fused_ext):
    """Training mode: the batch's statistics, and the running statistics updated as PyTorch does."""
    model, reference = _model(norm="batch").train(), _model(norm="batch").train()
    with fused_layers(model):
        assert sum(isinstance(m, FusedSeparableConv) for m in model.modules()) == 12
        model(_images(6)).square().mean().backward()
    reference(_images(6)).square().mean().backward()
    for (name, p), q in zip(model.named_parameters(), reference.parameters()):
        torch.testing.assert_close(p.grad, q.grad, rtol=1e-3, atol=1e-4, msg=lambda m, name=name: f"{name}: {m}")
    for (name, b), c in zip(model.named_buffers(), reference.buffers()):
        torch.testing.assert_close(b, c, rtol=1e-4, atol=1e-5, msg=lambda m, name=name: f"{name}: {m}")


def test_layers_the_kernel_does_not_compute_keep_their_pytorch_path(fused_ext):
    """No normalisation, or the residual after the ReLU (SPQR's layout)."""
    for config, fused_count in ((ModelConfig(norm="none"), 0), (ModelConfig(residual_after_relu=True), 3)):
        model = BallDetector(config)
        with fused_layers(model):
            kept = [m for m in model.modules() if isinstance(m, SeparableConv)]
            assert sum(isinstance(m, FusedSeparableConv) for m in model.modules()) == fused_count
            assert len(kept) == 12 - fused_count
        with pytest.raises(ValueError, match="does not compute"):
            FusedSeparableConv(next(m for m in kept if m.residual))


def test_a_twin_computes_its_layer(fused_ext):
    torch.manual_seed(0)
    layer = SeparableConv(ModelConfig(), 32, 32, residual=True, act=False).to(memory_format=CL)
    decoder = Decoder(32, 3)
    x = torch.randn(5, 32, 8, 8).contiguous(memory_format=CL)
    torch.testing.assert_close(FusedSeparableConv(layer)(x), layer(x.clone()), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(FusedDecoder(decoder)(x), decoder(x), rtol=1e-4, atol=1e-4)
