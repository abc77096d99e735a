"""What the pinned numeric paths cost: training speed pinned (``pipeline.numerics``, as every
``python -m pipeline`` command runs) against the machine's own choice (``SSL_BALL_NATIVE_NUMERICS=1``),
in the same run.

    python benchmarks/numerics.py [--steps 150] [--repeat 3]

Each side runs in its own process (the paths are fixed when torch starts) on two threads, as the
study trains: the detector at its default size on 32 x 32 patches, batch 64 (fine-tuning), and
the proposer on 320 x 240 frames, batch 16. Prints optimizer steps per second, the best of
``--repeat`` processes per side, and the pinned side's ratio. On an AVX2 machine the pins change
MKL's path only (ATen and oneDNN pick AVX2 anyway); on an AVX-512 machine all three.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# One side: train each model ``steps`` steps after a warm-up, print steps/s of each.
SIDE = """
import sys, time
sys.path.insert(0, {root!r})
from pipeline import numerics
numerics.pin()
import torch
from pipeline.models import DetectionTask, FeatureExtractor, ModelConfig
from pipeline.models.proposer import BallProposer, ProposalTask
from pipeline.kernels import fused_layers
from pipeline.training import TrainConfig, make_optimizer

torch.set_num_threads(2)
g = torch.Generator().manual_seed(0)
config = TrainConfig(device="cpu", threads=2)


def rate(task, model, images, labels, steps, fused):
    # Steps/s of augment -> forward -> loss -> backward -> AdamW, after 10 warm-up steps.
    optimizer = make_optimizer(model, config)
    with fused_layers(model, fused):
        for i in range(steps + 10):
            if i == 10:
                start = time.perf_counter()
            x, y = task.augment(images, labels, g)
            loss = task.loss(model(x), task.targets(x, y))[0]
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    return steps / (time.perf_counter() - start)


images = (torch.rand(64, 3, 32, 32, generator=g) * 255).contiguous(memory_format=torch.channels_last)
label = torch.arange(64) % 2
xyr = torch.where(label[:, None] == 1, torch.rand(64, 3, generator=g) * 0.5 + 0.25, torch.tensor(float("nan")))
task = DetectionTask()
detector = task.build(FeatureExtractor(ModelConfig())).to(memory_format=torch.channels_last)
detector_rate = rate(task, detector, images, {{"label": label, "xyr": xyr}}, {steps}, True)
frames = (torch.rand(16, 3, 240, 320, generator=g) * 255).contiguous(memory_format=torch.channels_last)
balls = torch.tensor([[[100.0, 120.0, 8.0]]]).repeat(16, 1, 1)
proposer = BallProposer().to(memory_format=torch.channels_last)
proposer_rate = rate(ProposalTask(), proposer, frames, {{"balls": balls}}, max(10, {steps} // 5), False)
print(torch.backends.cpu.get_cpu_capability(), detector_rate, proposer_rate)
"""


def side(native: bool, steps: int) -> tuple[str, float, float]:
    env = {k: v for k, v in os.environ.items() if k not in ("ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "MKL_CBWR")}
    env["SSL_BALL_NATIVE_NUMERICS"] = "1" if native else "0"
    done = subprocess.run([sys.executable, "-c", SIDE.format(root=str(ROOT), steps=steps)], env=env,
                          capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(done.stderr)
    capability, detector, proposer = done.stdout.split()
    return capability, float(detector), float(proposer)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=150, help="timed detector steps per process")
    parser.add_argument("--repeat", type=int, default=3, help="processes per side; the fastest counts")
    args = parser.parse_args()
    best = {}
    for _ in range(args.repeat):
        for native in (False, True):  # interleaved: a slow minute of the machine hits both sides
            capability, detector, proposer = side(native, args.steps)
            old = best.get(native, (capability, 0.0, 0.0))
            best[native] = (capability, max(old[1], detector), max(old[2], proposer))
    print(f"training steps/s, 2 threads, best of {args.repeat} processes per side ({os.cpu_count()} cores)")
    print(f"{'numeric paths':<28} {'ATen level':>10} {'detector b64':>13} {'proposer b16':>13}")
    for native, name in ((True, "machine's own (native)"), (False, "pinned (the default)")):
        capability, detector, proposer = best[native]
        print(f"{name:<28} {capability:>10} {detector:>13.1f} {proposer:>13.2f}")
    print(f"{'pinned / native':<28} {'':>10} {best[False][1] / best[True][1]:>13.2f} "
          f"{best[False][2] / best[True][2]:>13.2f}")


if __name__ == "__main__":
    main()
