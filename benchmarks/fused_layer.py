"""Forward + backward time of one separable layer: PyTorch ``SeparableConv`` vs the fused kernel
(``pipeline.kernels.fused``), for every channel combination of the detector; and of the pretext
tasks' whole ``Decoder`` (c = 32 at 4x4 -> out = 3 or 1 channels at 32x32) vs ``fused.decoder_forward``.

    python benchmarks/fused_layer.py                    # 2 threads, batches 64 128 256 512
    python benchmarks/fused_layer.py --threads 1 --batches 64 256 --repeats 9
    python benchmarks/fused_layer.py --only decoder      # just the decoder rows

Each cell: median over ``--repeats`` timed runs of ``--steps`` forward+backward steps, the two
contestants interleaved run by run so that a noisy shared machine slows both alike. The gradient
fed to backward is a random channels_last tensor (``.sum().backward()`` would give a stride-0
gradient that takes other code paths and distorts the timings). Parameter gradients are reset
to None each step on both sides (the fused side then allocates, as PyTorch does).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.kernels import fused  # noqa: E402
from pipeline.kernels import FusedDecoder, FusedSeparableConv  # noqa: E402
from pipeline.models.detector import ModelConfig, SeparableConv  # noqa: E402
from pipeline.pretext.common import Decoder  # noqa: E402

# (cin, cout, side, residual, act) as in the detector (residual layers: act on; the last layer
# of a stage has act off, which is not timed separately: it only drops the ReLU).
COMBOS = [(3, 8, 32, False, True), (8, 16, 32, False, True), (16, 32, 16, False, True),
          (32, 32, 16, True, True), (32, 32, 8, True, True)]


def _step(module: torch.nn.Module, x: torch.Tensor, dy: torch.Tensor) -> None:
    """One forward + backward of ``module`` (a PyTorch layer, or its fused twin as
    ``pipeline.training.fit`` swaps it in on the CPU)."""
    for p in module.parameters():
        p.grad = None
    x.grad = None
    module(x).backward(dy)


def _compare(contestants: dict, repeats: int, steps: int) -> tuple[float, float]:
    """Medians (torch, fused) in ms, the contestants interleaved run by run."""
    times: dict[str, list[float]] = {k: [] for k in contestants}
    for fn in contestants.values():  # warm-up
        _time(fn, 2)
    for _ in range(repeats):
        for name, fn in contestants.items():
            times[name].append(_time(fn, steps))
    return statistics.median(times["torch"]), statistics.median(times["fused"])


def _time(fn, steps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(steps):
        fn()
    return (time.perf_counter() - t0) / steps * 1e3


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batches", type=int, nargs="+", default=[64, 128, 256, 512])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--only", choices=["all", "layers", "decoder"], default="all")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    if fused.load() is None:
        sys.exit("fused kernel unavailable (see the warning above)")
    print(f"extension ready in {time.perf_counter() - t0:.1f} s; threads {args.threads}, "
          f"median of {args.repeats} x {args.steps} steps, ms per forward+backward")
    print(f"{'layer':>22} {'batch':>6} {'torch':>9} {'fused':>9} {'ratio':>7}")
    torch.manual_seed(0)
    ratios = []
    for cin, cout, side, residual, act in COMBOS if args.only in ("all", "layers") else []:
        layer = SeparableConv(ModelConfig(), cin, cout, residual=residual, act=act)
        layer.to(memory_format=torch.channels_last)
        for batch in args.batches:
            cl = torch.channels_last
            x = torch.randn(batch, cin, side, side).contiguous(memory_format=cl).requires_grad_(cin != 3)
            dy = torch.randn(batch, cout, side, side).contiguous(memory_format=cl)
            contestants = {"torch": functools.partial(_step, layer, x, dy),
                           "fused": functools.partial(_step, FusedSeparableConv(layer), x, dy)}
            t, f = _compare(contestants, args.repeats, args.steps)
            ratios.append(t / f)
            name = f"{cin}->{cout} @{side}" + (" res" if residual else "")
            print(f"{name:>22} {batch:>6} {t:>9.3f} {f:>9.3f} {t / f:>6.2f}x", flush=True)
    for out in (3, 1) if args.only in ("all", "decoder") else ():
        dec = Decoder(32, out)  # channels_last parameters, as in the model
        for batch in args.batches:
            cl = torch.channels_last
            x = torch.randn(batch, 32, 4, 4).contiguous(memory_format=cl).requires_grad_()
            dy = torch.randn(batch, out, 32, 32).contiguous(memory_format=cl)
            contestants = {"torch": functools.partial(_step, dec, x, dy),
                           "fused": functools.partial(_step, FusedDecoder(dec), x, dy)}
            t, f = _compare(contestants, args.repeats, args.steps)
            ratios.append(t / f)
            name = f"decoder 32@4->{out}@32"
            print(f"{name:>22} {batch:>6} {t:>9.3f} {f:>9.3f} {t / f:>6.2f}x", flush=True)
    gm = statistics.geometric_mean(ratios)
    print(f"geometric mean ratio {gm:.2f}x (min {min(ratios):.2f}x, max {max(ratios):.2f}x)")


if __name__ == "__main__":
    main()
