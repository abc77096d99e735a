"""The project's AdamW (pipeline.optimizer) against torch.optim.AdamW: the same bits as the fused
one, the same update as the plain one, a state that resumes exactly, and no torch._dynamo."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest
import torch

from pipeline.models import DetectionTask, FeatureExtractor, ModelConfig
from pipeline.optimizer import AdamW

SMALL = ModelConfig(channels=(4, 8, 8), backbone_layers=3, classifier_hidden=(16,), regressor_hidden=(16,))


def _model(seed: int = 0):
    torch.manual_seed(seed)
    return DetectionTask().build(FeatureExtractor(SMALL))


def _train(model, optimizer, steps: int, lrs=None, zero_grad=None) -> None:
    images = torch.rand(8, 3, 32, 32, generator=torch.Generator().manual_seed(1)) * 255
    for k in range(steps):
        if lrs is not None:
            for group in optimizer.param_groups:
                group["lr"] = lrs[k]
        logits, xyr = model(images)
        (zero_grad or optimizer.zero_grad)()
        (logits.square().mean() + xyr.mean()).backward()
        optimizer.step()


@pytest.mark.parametrize("weight_decay", [0.0, 1e-2])
def test_the_update_is_torch_fused_adamws_bit_for_bit(weight_decay):
    ours_model, torch_model = _model(), _model()
    lrs = [1e-3 * (k + 1) / 5 for k in range(5)]  # a schedule changes lr between steps
    _train(ours_model, AdamW(ours_model.parameters(), lr=1e-3, weight_decay=weight_decay), 5, lrs)
    reference = torch.optim.AdamW(torch_model.parameters(), lr=1e-3, weight_decay=weight_decay, fused=True)
    _train(torch_model, reference, 5, lrs)
    for (name, a), b in zip(ours_model.state_dict().items(), torch_model.state_dict().values()):
        assert torch.equal(a, b), name


def test_the_update_is_plain_adamws_to_rounding():
    ours_model, plain_model = _model(), _model()
    _train(ours_model, AdamW(ours_model.parameters(), lr=1e-3, weight_decay=1e-2), 3)
    _train(plain_model, torch.optim.AdamW(plain_model.parameters(), lr=1e-3, weight_decay=1e-2, foreach=False), 3)
    for (name, a), b in zip(ours_model.state_dict().items(), plain_model.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6, msg=name)


def test_a_saved_state_resumes_to_the_same_bits():
    whole, resumed = _model(), _model()
    optimizer = AdamW(whole.parameters(), lr=1e-3, weight_decay=1e-2)
    _train(whole, optimizer, 4)
    first = AdamW(resumed.parameters(), lr=1e-3, weight_decay=1e-2)
    _train(resumed, first, 2)
    state = first.state_dict()
    second = AdamW(resumed.parameters(), lr=0.5)  # every setting comes back from the state
    second.load_state_dict(state)
    _train(resumed, second, 2)
    for (name, a), b in zip(whole.state_dict().items(), resumed.state_dict().values()):
        assert torch.equal(a, b), name
    with pytest.raises(ValueError, match="optimizer state for"):
        AdamW(list(whole.parameters())[:3], lr=1e-3).load_state_dict(state)


def test_parameters_without_a_gradient_stay_as_they_are():
    model = _model()
    frozen = next(model.parameters())
    frozen.requires_grad_(False)
    before = frozen.clone()
    _train(model, AdamW(model.parameters(), lr=1e-2, weight_decay=0.1), 2)
    assert torch.equal(frozen, before)


def test_training_never_imports_torch_dynamo():
    """Its import is what the optimizer saves: 1.8 s of every training process's start."""
    code = textwrap.dedent("""
        import pathlib, sys, tempfile
        import numpy as np, torch
        from pipeline.models import DetectionTask, FeatureExtractor, ModelConfig
        from pipeline.training import PatchData, TrainConfig, fit
        n = 32
        labels = torch.arange(n) % 2
        xyr = torch.where(labels[:, None] == 1, torch.full((n, 3), 0.5), torch.full((n, 3), float("nan")))
        data = PatchData((torch.rand(n, 3, 32, 32) * 255).to(torch.uint8), labels, xyr,
                         np.array([f"p{i}" for i in range(n)]), np.full(n, "indoor"), np.full(n, "train"))
        task = DetectionTask()
        model = task.build(FeatureExtractor(ModelConfig(channels=(4, 8, 8), backbone_layers=3)))
        fit(task, model, data, data, TrainConfig(epochs=1, batch_size=8),
            state_path=pathlib.Path(tempfile.mkdtemp()) / "state.pt", progress=False)
        print("torch._dynamo" in sys.modules)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stderr[-2000:]
