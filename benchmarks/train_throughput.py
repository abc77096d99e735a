"""Training throughput (patches/s: batch from resident uint8 data, targets, forward, loss, backward,
AdamW step) of the full detector (both heads, DetectionTask) and of each pretext model, against
a plain reference: the same layers as a straightforward ``nn.Sequential`` (float32, NCHW
contiguous, the model's own normalisation - GroupNorm unless ``--norm batch`` - default
threads, input normalised by a separate op, torch's default AdamW).

    python benchmarks/train_throughput.py                     # CPU (+ CUDA when present), ~3 min
    python benchmarks/train_throughput.py --sizes 256 --steps 5 --models detector
    python benchmarks/train_throughput.py --device cuda --sizes 512 1024 4096
    python benchmarks/train_throughput.py --maml              # only the MAML section (~1 min on CPU)
    SSL_BALL_NO_FUSED=1 python benchmarks/train_throughput.py --no-maml   # ours without the fused kernels
    python benchmarks/train_throughput.py --device cpu --no-maml --threads 1 --clock cpu --repeats 5
                                                              # steadiest on a shared machine

Both sides run the identical data path (index into the same uint8 tensor, the task's targets and
loss), so the ratio measures the model's layers, layout and optimizer. Ours is what
``pipeline.training.fit`` runs: the task's model (``pipeline.models.detector``: channels_last,
in-place residual adds, ReLU after the pools), on the CPU inside ``fused_layers`` (the separable
layers and the pretext decoder swapped for their fused C++ twins, ``pipeline.kernels``), and
``pipeline.training.make_optimizer`` (fused AdamW). Every number is the median of ``--repeats``
timed runs of ``--steps`` steps after ``--warmup`` steps, alternating ours / reference so that a
noisy machine slows both alike. ``--threads`` sets torch's threads for both sides; ``--clock
cpu`` times the process's CPU time instead of the elapsed time.

Measured on a 2-core CPU (AMD EPYC, AVX2; torch 2.13.0+cpu, 2 threads, wall clock, a quiet
machine), ratios ours / reference with GroupNorm on both sides, ``--device cpu --no-maml``, two
runs (first / second):

    batch                 64            128            256            512
    detector      2.31x / 2.48x  2.66x / 2.71x  2.60x / 2.85x  3.18x / 2.99x
    colorization  2.36x / 2.32x  2.19x / 2.26x  2.28x / 2.15x  3.43x / 2.88x
    edge          2.34x / 2.44x  2.29x / 2.22x  2.35x / 2.27x  3.20x / 2.95x
    triplet       2.41x / 2.48x  2.54x / 2.37x  2.72x / 2.28x  3.41x / 3.01x
    geometric mean 2.61x / 2.52x (min 2.19x / 2.15x); ours 2,839-4,945 patches/s

Without the fused kernels (``SSL_BALL_NO_FUSED=1``, same reference, a run between those two)
ours gives 1.41-1.97x (geometric mean 1.60x). Until December 2026 the reference used BatchNorm,
which is slower on the CPU than the model's GroupNorm and so flattered ours (1.90-2.06x
geometric mean then, about 1.6x against GroupNorm).
Single cells move by up to about 0.4x between runs of the same code on this shared machine.

The MAML section (part of the default run; ``--maml`` runs it alone) times meta-iterations of
``pipeline.meta_learning.meta_train`` itself with the stage's default sizes (4 tasks per meta-batch,
support 16 + query 32, the full detector), second- and first-order, ``--maml-steps`` inner
steps. Each configuration runs in a fresh subprocess, which reports meta-iterations/s (median
over the iterations after the first) and peak memory: on CUDA ``torch.cuda.max_memory_allocated``
(tensors only); on the CPU the growth of the process's resident set (sampled) from
just before the first meta-iteration to the end - coarse (allocator caching and page
granularity included) but honest: tracemalloc cannot see torch's C++ allocations.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.models import DetectionTask, FeatureExtractor, ModelConfig  # noqa: E402
from pipeline.kernels import fused_layers  # noqa: E402
from pipeline.pretext import TASKS  # noqa: E402
from pipeline.pretext.common import grayscale  # noqa: E402
from pipeline.training import PatchData, TrainConfig, make_optimizer  # noqa: E402

MODELS = ("detector", "colorization", "edge", "triplet")


# ---------------------------------------------------------------------------------------------
# The reference: the same layers, written plainly.


class RefNormalize(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.register_buffer("mean", torch.tensor(config.mean).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(config.std).view(1, 3, 1, 1))

    def forward(self, x):
        return (x.float() - self.mean) / self.std


class RefResidual(nn.Module):
    def __init__(self, body: nn.Module):
        super().__init__()
        self.body = body

    def forward(self, x):
        return torch.relu(x + self.body(x))


def ref_norm(config: ModelConfig, channels: int) -> nn.Module:
    """The model's own normalisation (GroupNorm by default), as the model builds it."""
    return nn.GroupNorm(config.norm_groups, channels) if config.norm == "group" else nn.BatchNorm2d(channels)


def ref_separable(config: ModelConfig, cin: int, cout: int, residual: bool = False) -> nn.Module:
    body = nn.Sequential(nn.Conv2d(cin, cin, 3, padding=1, groups=cin, bias=False),
                         nn.Conv2d(cin, cout, 1, bias=False), ref_norm(config, cout))
    return RefResidual(body) if residual else nn.Sequential(body, nn.ReLU())


def ref_extractor(config: ModelConfig) -> nn.Sequential:
    c1, c2, c3 = config.channels
    split = config.backbone_layers // 3
    res = [ref_separable(config, c3, c3, True) for _ in range(config.backbone_layers)]
    return nn.Sequential(RefNormalize(config),
                         ref_separable(config, 3, c1), ref_separable(config, c1, c2), nn.MaxPool2d(2),
                         ref_separable(config, c2, c3), *res[:split], nn.MaxPool2d(2),
                         *res[split:], nn.MaxPool2d(2))


def ref_mlp(sizes) -> nn.Sequential:
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class RefDetector(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.extractor = ref_extractor(config)
        self.classifier = ref_mlp([config.feature_dim, *config.classifier_hidden, 1])
        self.regressor = nn.Sequential(ref_mlp([config.feature_dim, *config.regressor_hidden, 3]), nn.Sigmoid())

    def forward(self, x):
        f = self.extractor(x).flatten(1)
        return self.classifier(f)[:, 0], self.regressor(f)


class RefEncoderDecoder(nn.Module):
    def __init__(self, config: ModelConfig, out_channels: int):
        super().__init__()
        c = config.channels[-1]
        self.net = nn.Sequential(
            ref_extractor(config),
            nn.ConvTranspose2d(c, c, 4, stride=2, padding=1), nn.ReLU(),
            nn.ConvTranspose2d(c, c // 2, 4, stride=2, padding=1), nn.ReLU(),
            nn.ConvTranspose2d(c // 2, c // 4, 4, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(c // 4, out_channels, 3, padding=1), nn.Sigmoid())

    def forward(self, x):
        return self.net(grayscale(x).expand(-1, 3, -1, -1).contiguous())


class RefEmbedding(nn.Module):
    def __init__(self, config: ModelConfig, dim: int):
        super().__init__()
        self.net = nn.Sequential(ref_extractor(config), nn.Flatten(), nn.Linear(config.feature_dim, dim))

    def forward(self, x):
        return nn.functional.normalize(self.net(x), dim=1)


def build(name: str, config: ModelConfig):
    """(task, our model, the reference model)."""
    task = DetectionTask() if name == "detector" else TASKS[name]()
    ours = task.build(FeatureExtractor(config))
    if name == "detector":
        ref = RefDetector(config)
    elif name == "triplet":
        ref = RefEmbedding(config, task.embedding_dim)
    else:
        ref = RefEncoderDecoder(config, 3 if name == "colorization" else 1)
    return task, ours, ref


# ---------------------------------------------------------------------------------------------


def synthetic_data(n: int, size: int, device: torch.device) -> PatchData:
    g = torch.Generator().manual_seed(0)
    low = torch.randint(0, 256, (n, 3, size // 4, size // 4), generator=g).float()
    images = nn.functional.interpolate(low, size=size, mode="bilinear", align_corners=False).round().to(torch.uint8)
    images = images.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)  # NHWC storage, as PatchData keeps it
    labels = torch.arange(n) % 2
    xyr = torch.rand(n, 3, generator=g) * 0.5 + 0.25
    xyr[labels == 0] = float("nan")
    ids = np.array([f"p{i}" for i in range(n)])
    return PatchData(images, labels, xyr, ids, np.full(n, "x"), np.full(n, "train")).to(device)


def make_step(task, model, data: PatchData, batch: int, device: torch.device, amp: bool, contiguous_input: bool,
              plain_optimizer: bool = False):
    if plain_optimizer:  # the reference: torch's default AdamW (a loop of per-tensor ops on the CPU)
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    else:  # ours: the optimizer pipeline.training.fit builds
        optimizer = make_optimizer(model, TrainConfig(lr=1e-4, weight_decay=1e-2))
    scaler = torch.amp.GradScaler(device.type, enabled=amp)
    rng = np.random.default_rng(0)
    n = len(data)

    # Ours runs its separable layers as pipeline.training.fit does: fused on the CPU where the kernel builds.
    fused = not plain_optimizer and device.type == "cpu"

    def step():
        index = torch.from_numpy(rng.integers(0, n, batch)).to(device)
        images, labels = data.batch(index)
        if contiguous_input:
            images = images.contiguous()
        with torch.autocast(device.type, enabled=amp), fused_layers(model, fused):
            loss, _ = task.loss(model(images), task.targets(images, labels))
        optimizer.zero_grad()
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()

    return step


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
clock = CLOCKS["wall"]


def timed(step, steps: int, device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = clock()
    for _ in range(steps):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return clock() - t


def run(device: torch.device, models, sizes, steps: int, warmup: int, repeats: int, reference: bool,
        norm: str = "group") -> None:
    config = ModelConfig(norm=norm)
    amp = device.type == "cuda"
    data = synthetic_data(4096, config.patch_size, device)
    print(f"\n== {device.type}" + (f" ({torch.cuda.get_device_name()})" if device.type == "cuda" else "")
          + f": torch {torch.__version__}, threads {torch.get_num_threads()}, os.cpu_count() {os.cpu_count()}"
          + (", amp float16" if amp else ", float32")
          + (", CPU-time clock" if clock is CLOCKS["cpu"] else "") + f", norm {config.norm} on both sides")
    head = f"{'model':<13}{'batch':>6}{'ours p/s':>12}" + (f"{'ref p/s':>12}{'ratio':>8}" if reference else "")
    print(head)
    ratios = []
    for name in models:
        for batch in sizes:
            torch.manual_seed(0)
            task, ours, ref = build(name, config)
            contestants = {"ours": make_step(task, ours.to(device), data, batch, device, amp, False)}
            if reference:
                contestants["ref"] = make_step(task, ref.to(device), data, batch, device, False, True, True)
            for step in contestants.values():
                timed(step, warmup, device)
            times = {k: [] for k in contestants}
            for _ in range(repeats):
                for k, step in contestants.items():
                    times[k].append(timed(step, steps, device))
            rate = {k: batch * steps / statistics.median(v) for k, v in times.items()}
            line = f"{name:<13}{batch:>6}{rate['ours']:>12,.0f}"
            if reference:
                ratios.append(rate["ours"] / rate["ref"])
                line += f"{rate['ref']:>12,.0f}{ratios[-1]:>7.2f}x"
            print(line, flush=True)
    if ratios:
        print(f"geometric mean ratio ours/reference on {device.type}: {statistics.geometric_mean(ratios):.2f}x "
              f"(min {min(ratios):.2f}x)")


# ---------------------------------------------------------------------------------------------
# MAML: meta-iterations/s and memory, second- vs first-order


class RssSampler:
    """Peak growth of the resident set while the block runs, sampled every 2 ms from
    /proc/self/statm: ru_maxrss only rises past the process's earlier peak, so memory that the
    meta-graph reuses from before would read as +0."""

    def __enter__(self):
        import threading

        self.page = os.sysconf("SC_PAGE_SIZE")
        self.before = self.peak = self._rss()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        return self

    def _rss(self) -> int:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * self.page

    def _run(self) -> None:
        while not self.stop.wait(0.002):
            self.peak = max(self.peak, self._rss())

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join()
        self.peak = max(self.peak, self._rss())

    @property
    def growth_mb(self) -> float:
        return (self.peak - self.before) / 2**20


def maml_child(order: str, device: str, steps: int, iterations: int, threads: int) -> dict:
    """One configuration, run in a fresh process (so its memory peak is its own)."""
    import json

    from pipeline.meta_learning import MamlParams, meta_train
    from pipeline.models import BallDetector

    params = MamlParams(meta_iterations=iterations, inner_steps=steps, first_order=order == "first", val_every=0,
                        device=device, threads=threads)
    torch.set_num_threads(threads or torch.get_num_threads())
    data = synthetic_data(2048, 32, torch.device("cpu"))
    tasks = {f"c{i}": data.subset(np.arange(i, len(data), 4)) for i in range(4)}
    torch.manual_seed(0)
    model = BallDetector()
    dev = torch.device(device)
    model.to(dev)
    # One plain forward/backward first, so that loading kernels and libraries is not counted as the meta-graph's.
    images, labels = tasks["c0"].to(dev).batch(np.arange(16))
    task = DetectionTask()
    task.loss(model(images), task.targets(images, labels))[0].backward()
    model.zero_grad(set_to_none=True)
    sampler = RssSampler()
    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    ends = [time.perf_counter()]  # the end of each iteration (the history holds no wall-clock time)

    def tick(row: dict) -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize()
        ends.append(time.perf_counter())

    with sampler:
        meta_train(model, tasks, {}, params, on_iteration_end=tick)
    seconds = np.diff(ends)[1:].tolist()  # the first iteration includes warm-up
    out = {"order": order, "device": device, "steps": steps, "threads": torch.get_num_threads(),
           "it_per_s": 1 / statistics.median(seconds),
           "rss_growth_mb": sampler.growth_mb}
    if dev.type == "cuda":
        out["cuda_peak_mb"] = (torch.cuda.max_memory_allocated() - base) / 2**20
    print(json.dumps(out))
    return out


def run_maml(devices, steps_list, iterations: int, threads: int) -> None:
    import json
    import subprocess

    print(f"\n== MAML meta-iterations (meta_batch 4, support 16 + query 32, full detector, {iterations} iterations "
          f"per run, fresh process each)")
    print(f"{'device':<8}{'K':>3}{'order':>8}{'threads':>8}{'it/s':>8}{'peak memory':>30}")
    for device in devices:
        for steps in steps_list:
            for order in ("second", "first"):
                cmd = [sys.executable, __file__, "--maml-child", order, device.type, str(steps), str(iterations),
                       str(threads)]
                done = subprocess.run(cmd, capture_output=True, text=True, check=False)
                if done.returncode:
                    print(f"{device.type:<8}{steps:>3}{order:>8}  failed: {done.stderr.strip().splitlines()[-1:]}")
                    continue
                r = json.loads(done.stdout.strip().splitlines()[-1])
                memory = (f"{r['cuda_peak_mb']:.0f} MiB CUDA (max allocated)" if "cuda_peak_mb" in r
                          else f"+{r['rss_growth_mb']:.0f} MiB peak RSS")
                print(f"{device.type:<8}{steps:>3}{order:>8}{r['threads']:>8}{r['it_per_s']:>8.2f}{memory:>30}",
                      flush=True)


def main(argv=None) -> None:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--maml-child":
        order, device, steps, iterations, threads = sys.argv[2:7]
        maml_child(order, device, int(steps), int(iterations), int(threads))
        return
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    p.add_argument("--sizes", nargs="+", type=int, default=[64, 128, 256, 512])
    p.add_argument("--steps", type=int, default=3, help="timed steps per run (default %(default)s)")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3, help="timed runs; the median counts (default %(default)s)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                   help="auto: the CPU, then CUDA when present")
    p.add_argument("--threads", type=int, default=0,
                   help="torch CPU threads for both sides (default: torch's default); 1 gives steadier numbers "
                        "on a machine that other jobs share")
    p.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                   help="wall: elapsed time (default); cpu: this process's CPU time, which time spent waiting "
                        "for a core other jobs hold does not inflate - with --threads 1 the steadiest measure "
                        "on a shared machine (with more threads it counts OpenMP's spinning too)")
    p.add_argument("--norm", choices=["group", "batch"], default="group",
                   help="the model's normalisation, used by both sides (default: the model's default, group)")
    p.add_argument("--no-maml", action="store_true", help="skip the MAML section")
    p.add_argument("--no-reference", action="store_true")
    p.add_argument("--maml", action="store_true", help="only the MAML section (the default run includes it)")
    p.add_argument("--maml-steps", nargs="+", type=int, default=[1, 3], help="inner steps K (default %(default)s)")
    p.add_argument("--maml-iterations", type=int, default=8, help="meta-iterations per run (default %(default)s)")
    p.add_argument("--maml-threads", type=int, default=1,
                   help="torch CPU threads of the MAML runs, as the stage's maml.threads (default %(default)s)")
    args = p.parse_args(argv)
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    if args.device != "auto":
        devices = [torch.device(args.device)]
    if args.threads:
        torch.set_num_threads(args.threads)
    global clock
    clock = CLOCKS[args.clock]
    if not args.maml:
        for device in devices:
            run(device, args.models, args.sizes, args.steps, args.warmup, args.repeats, not args.no_reference,
                args.norm)
    if not args.no_maml:
        run_maml(devices, args.maml_steps, args.maml_iterations, args.maml_threads)


if __name__ == "__main__":
    main()
