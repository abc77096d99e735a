"""The pinned numeric paths: a model trained under another CPU's kernel choice is byte for byte the
same model, and the pins are what makes it so."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from pipeline import numerics

# Trains a tiny detector (fused separable layers, MKL's matrix products in the heads) and a tiny
# proposer (torch's convolutions: oneDNN) on the one training loop, two threads, and prints a hash
# of their weights. Pinned first, as `python -m pipeline` pins.
TRAIN = """
from pipeline import numerics
numerics.pin()
import hashlib, sys, tempfile
from pathlib import Path
import numpy as np, torch
sys.path.insert(0, {tests!r})
from test_training import SMALL, tiny_data
from pipeline.models import DetectionTask, FeatureExtractor
from pipeline.models.proposer import BallProposer, ProposalTask, ProposerConfig
from pipeline.training import FrameData, TrainConfig, fit, seed_everything

digest = hashlib.sha256()
config = TrainConfig(epochs=2, batch_size=16, device="cpu", threads=2, keep="last")
g = torch.Generator().manual_seed(0)
frames = [(f"f{{i}}", (torch.rand(64, 64, 3, generator=g) * 255).to(torch.uint8).numpy()) for i in range(8)]
circles = {{f"f{{i}}": np.array([[20 + 3 * i, 30, 4 + i % 3]], np.float32) for i in range(8)}}
runs = [(DetectionTask(), lambda: DetectionTask().build(FeatureExtractor(SMALL)), tiny_data(64)),
        (ProposalTask(), lambda: BallProposer(ProposerConfig((64, 64), (4, 4, 8, 8))),
         FrameData.from_frames(frames, circles, (64, 64)))]
for task, build, data in runs:
    seed_everything(0)
    model = build()
    with tempfile.TemporaryDirectory() as d:
        fit(task, model, data, data, config, state_path=Path(d) / "s.pt", metrics_csv=Path(d) / "c.csv",
            progress=False)
    for name, value in sorted(model.state_dict().items()):
        digest.update(name.encode() + value.detach().contiguous().numpy().tobytes())
print(torch.backends.cpu.get_cpu_capability(), digest.hexdigest())
"""

# What another machine's PyTorch would pick on its own, as far as this one can show it: another
# ATen level, another oneDNN level, another MKL path.
ANOTHER_CPU = {"ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "SSE41", "MKL_CBWR": "AVX"}


def train(env: dict[str, str]) -> tuple[str, str]:
    base = {k: v for k, v in os.environ.items() if k not in numerics.PINNED and k != numerics.OPT_OUT}
    code = TRAIN.format(tests=os.path.dirname(__file__))
    done = subprocess.run([sys.executable, "-c", code], env={**base, **env}, capture_output=True, text=True,
                          timeout=600)
    assert done.returncode == 0, done.stderr
    capability, digest = done.stdout.split()
    return capability, digest


@pytest.mark.skipif(not numerics.pinnable(), reason="the pinned level needs an x86-64 CPU with AVX2 and FMA")
def test_a_model_trained_under_another_cpus_kernel_choice_is_the_same_bytes():
    pinned = train({})
    assert pinned[0] == "AVX2"
    assert train(ANOTHER_CPU) == pinned
    # The test can fail: left to those settings, the same training gives other bytes.
    unpinned = train({**ANOTHER_CPU, numerics.OPT_OUT: "1"})
    assert unpinned[0] == "DEFAULT" and unpinned[1] != pinned[1]


def test_pins_need_avx2_and_fma_on_x86_64():
    assert numerics.pinnable({"sse4_2", "avx", "avx2", "fma"}, "x86_64")
    assert not numerics.pinnable({"sse4_2", "avx"}, "x86_64")  # no AVX2: the machine's own paths
    assert not numerics.pinnable({"avx2", "fma"}, "aarch64")


def test_kernel_flags_follow_the_pin(monkeypatch):
    monkeypatch.setattr(numerics, "pinnable", lambda: True)
    monkeypatch.delenv(numerics.OPT_OUT, raising=False)
    assert "-march=native" not in numerics.kernel_flags() and "-mavx2" in numerics.kernel_flags()
    monkeypatch.setenv(numerics.OPT_OUT, "1")
    assert numerics.kernel_flags() == ["-march=native"]
    assert numerics.pin() == {}
