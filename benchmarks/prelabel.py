"""Benchmark of the classical labeller and of patch cutting on 640x480 frames, one process.

    python benchmarks/prelabel.py [--frames 120]

Targets (issue 3): the classical labeller at least 30 frames/s per core; patch cutting at
least 10x the labeller's frame rate, so it is never the slow stage.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline import schema  # noqa: E402
from pipeline.labelers.classical import ClassicalLabeller  # noqa: E402
from pipeline.patches import PatchesConfig, cut_frame, frame_balls  # noqa: E402
from pipeline.prelabel import PrelabelConfig, _rows  # noqa: E402
from pipeline.simulate.render import ENVIRONMENTS, simulate_sequence  # noqa: E402

import pandas as pd  # noqa: E402


def frames(n: int) -> list[np.ndarray]:
    out = []
    per_env = max(1, n // len(ENVIRONMENTS))
    for env in ENVIRONMENTS:
        for i, (upper, _) in enumerate(simulate_sequence(11, env, per_env * 10)):
            if i % 10 == 0:
                out.append(upper.rgb)
    return out[:n]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=120)
    args = parser.parse_args()
    cv2.setNumThreads(1)  # per-core figures
    images = frames(args.frames)
    labeller = ClassicalLabeller()
    start = time.perf_counter()
    detections = [labeller.detect(rgb) for rgb in images]
    label_s = time.perf_counter() - start
    config = PrelabelConfig()
    tables = []
    for i, dets in enumerate(detections):
        rows = _rows(f"f{i}", dets, labeller, config)
        tables.append(pd.DataFrame(rows, columns=schema.LABELS.names))
    rng = np.random.default_rng(0)
    start = time.perf_counter()  # as the stage does it: the label table split once, then per frame
    balls = frame_balls(pd.concat(tables, ignore_index=True))
    n_patches = 0
    for i, rgb in enumerate(images):
        meta = {"frame_id": f"f{i}", "source": "bench", "camera": "upper", "condition": None}
        mine, origins = balls.get(f"f{i}", (np.zeros((0, 7)), []))
        n_patches += len(cut_frame(meta, rgb, mine, origins, PatchesConfig(), rng))
    patch_s = time.perf_counter() - start
    label_fps = len(images) / label_s
    patch_fps = len(images) / patch_s
    print(f"cores: {os.cpu_count()}  frames: {len(images)} (640x480, simulated, all conditions), one thread")
    print(f"classical labeller: {label_fps:7.1f} frames/s per core   (target >= 30)")
    print(f"patch cutting:      {patch_fps:7.1f} frames/s, {n_patches / patch_s:7.1f} patches/s "
          f"= {patch_fps / label_fps:4.1f}x the labeller (target >= 10x)")


if __name__ == "__main__":
    main()
