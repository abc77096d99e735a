"""A fine-tuning stage's runs (``--seeds`` x every label fraction) one after another
(``finetune.workers: 1``, every thread of ``train.threads`` on one run) against side by side
(``--workers``, default 2: each run in its own process on a share of the threads), on the
study's splits with params.yaml's settings: the wall-clock seconds of each, alternating, and
whether both wrote the same bytes.

    python benchmarks/side_by_side.py                    # after dvc repro: data/splits, ~3 min
    python benchmarks/side_by_side.py --init edge --seeds 0 1 2 --repeats 3   # a whole stage

Run from the repository root (``--pretext`` holds the initialisations' checkpoints).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline import numerics  # noqa: E402

numerics.pin()  # as the CLI does, before torch

from pipeline.finetune import finetune, load_config  # noqa: E402
from pipeline.study import load_splits  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--splits", type=Path, default=Path("data/splits"))
    p.add_argument("--pretext", type=Path, default=Path("models/pretext"))
    p.add_argument("--params", type=Path, default=Path("params.yaml"))
    p.add_argument("--init", default="random")
    p.add_argument("--seeds", type=int, nargs="+", default=[0],
                   help="default: %(default)s (a stage runs finetune.seeds)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--repeats", type=int, default=2, help="timed runs of each; the median counts")
    args = p.parse_args(argv)
    if not (args.splits / "manifest.csv").is_file():
        p.error(f"{args.splits}: no split stage output here (run dvc repro first, or give --splits)")

    config, train, model = load_config(args.params)
    data = load_splits(args.splits)
    print(f"{args.splits}: {len(data)} patches; seeds {args.seeds}, fractions {config.label_fractions}, "
          f"{train.steps or train.epochs} {'steps' if train.steps else 'epochs'} each, "
          f"train.threads {train.threads}, init {args.init}")
    seconds: dict[int, list[float]] = {1: [], args.workers: []}
    outputs: dict[int, dict[str, bytes]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            for workers in seconds:
                root = Path(tmp) / f"{workers}-{repeat}"
                started = time.perf_counter()
                finetune(args.splits, args.init, args.seeds, root / "models", root / "curves",
                         replace(config, workers=workers), train, model, pretext_dir=args.pretext, progress=False,
                         data=data)
                seconds[workers].append(time.perf_counter() - started)
                outputs[workers] = {str(f.relative_to(root)): f.read_bytes() for f in sorted(root.rglob("*"))
                                    if f.is_file()}
                print(f"  workers {workers}: {seconds[workers][-1]:.1f} s", flush=True)
    one, many = statistics.median(seconds[1]), statistics.median(seconds[args.workers])
    print(f"one after another {one:.1f} s, {args.workers} side by side {many:.1f} s: {one / many:.2f}x "
          f"(median of {args.repeats}); the same bytes: {'yes' if outputs[1] == outputs[args.workers] else 'NO'}")
    return 0 if outputs[1] == outputs[args.workers] else 1


if __name__ == "__main__":
    raise SystemExit(main())
