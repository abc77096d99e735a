"""Benchmark of the classical labeller and of patch cutting on 640x480 frames, one process.

    python benchmarks/prelabel.py [--frames 120]

Targets (issue 3): the classical labeller at least 30 frames/s per core; patch cutting at
least 10x the labeller's frame rate, so it is never the slow stage.

Both figures are compute only, on frames already in memory: neither includes the frames store's
PNG decode, which both stages pay once per frame in the pipeline; it is timed on its own (and a
ratio with it added to both sides printed) so that the pipeline's wall time is not misread.
Each figure is the best of ``--repeat`` passes over the same frames (same rule for both).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pandas as pd  # noqa: E402

from pipeline import imaging, schema  # noqa: E402
from pipeline.labelers.classical import ClassicalLabeller  # noqa: E402
from pipeline.patchset import PatchesConfig, cut_frame, frame_balls  # noqa: E402
from pipeline.prelabel import PrelabelConfig, _rows  # noqa: E402
from pipeline.simulate.render import ENVIRONMENTS, simulate_sequence  # noqa: E402


def frames(n: int) -> list[np.ndarray]:
    out = []
    per_env = max(1, n // len(ENVIRONMENTS))
    for env in ENVIRONMENTS:
        for i, (upper, _) in enumerate(simulate_sequence(11, env, per_env * 10)):
            if i % 10 == 0:
                out.append(upper.rgb)
    return out[:n]


def cut_all(images: list[np.ndarray], labels: pd.DataFrame) -> int:
    """As the stage does it: the label table split once, then each frame cut with its own generator."""
    balls = frame_balls(labels)
    config = PatchesConfig()
    n_patches = 0
    for i, rgb in enumerate(images):
        meta = {"frame_id": f"f{i}", "source": "bench", "camera": "upper", "condition": None}
        mine, origins = balls.get(f"f{i}", (np.zeros((0, 7)), []))
        n_patches += len(cut_frame(meta, rgb, mine, origins, config, np.random.default_rng(i)))
    return n_patches


def best_of(repeat: int, run) -> tuple[float, object]:
    best, result = math.inf, None
    for _ in range(repeat):
        start = time.perf_counter()
        result = run()
        best = min(best, time.perf_counter() - start)
    return best, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--repeat", type=int, default=3, help="passes per figure; the fastest counts")
    args = parser.parse_args()
    cv2.setNumThreads(1)  # per-core figures
    images = frames(args.frames)
    labeller = ClassicalLabeller()
    label_s, detections = best_of(args.repeat, lambda: [labeller.detect(rgb) for rgb in images])
    config = PrelabelConfig()
    tables = [pd.DataFrame(_rows(f"f{i}", dets, labeller, config), columns=schema.LABELS.names)
              for i, dets in enumerate(detections)]
    labels = pd.concat(tables, ignore_index=True)
    patch_s, n_patches = best_of(args.repeat, lambda: cut_all(images, labels))
    stored = [imaging.encode_lossless(rgb, "png", 1) for rgb in images]  # as extract stores frames
    h, w = images[0].shape[:2]
    decode_s, _ = best_of(args.repeat, lambda: [imaging.decode_lossless(b, "png", w, h) for b in stored])
    n = len(images)
    label_fps, patch_fps, decode_fps = n / label_s, n / patch_s, n / decode_s
    print(f"cores: {os.cpu_count()}  frames: {n} (640x480, simulated, all conditions), one thread, "
          f"best of {args.repeat} passes")
    print(f"classical labeller: {label_fps:7.1f} frames/s per core   (target >= 30)")
    print(f"patch cutting:      {patch_fps:7.1f} frames/s, {n_patches / patch_s:7.1f} patches/s "
          f"= {patch_fps / label_fps:4.1f}x the labeller (target >= 10x)")
    print(f"(both exclude decoding; PNG decode of a stored frame: {decode_fps:6.1f} frames/s; with it in both "
          f"stages, patches = {(label_s + decode_s) / (patch_s + decode_s):4.1f}x prelabel)")


if __name__ == "__main__":
    main()
