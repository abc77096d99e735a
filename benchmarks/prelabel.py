"""Benchmark of the classical labeller and of patch cutting on 640x480 frames, one process; and
the labeller's ball precision / recall / F1 on the real RoboEireann frames.

    python benchmarks/prelabel.py [--frames 120] [--real ../shared/data/spl-roboeireann]
                                  [--published ../shared/models/spqr-2024]

Targets: the classical labeller at least 30 frames/s per core; patch cutting at least 10x the
labeller's frame rate, so it is never the slow stage; on real frames ball F1 >= 0.65 at box IoU
0.5 (issue 16). The real-frames rows compare the default settings with versions 3's and 2's,
measured in the same run (skipped, saying why, where the frames are absent), and ``prelabel.backend
detector`` with a published model that needs no labels (``--published``: SPQR's, where present).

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
from pipeline.labelers.classical import ClassicalConfig, ClassicalLabeller  # noqa: E402
from pipeline.metrics import match_counts  # noqa: E402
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


# The settings that version 4 changed, as version 3 had them; and those version 3 changed, as version 2 had them.
VERSION_3 = {"refine_reach": 2.0, "region_margin": 1}
VERSION_2 = {**VERSION_3, "max_ball_radius": 70.0, "score_threshold": 0.6, "ball_dark_ratio": 0.8,
             "field_dark_ratio": 0.45, "field_bright_ratio": math.inf}


def real_quality(labeller, frames: dict[str, np.ndarray], labels: pd.DataFrame, threshold: float = 0.0
                 ) -> tuple[float, float, float, float]:
    """(frames/s, ball precision, recall, F1) at box IoU 0.5 against the labelled ball boxes, of a
    prelabel backend's balls scoring at least ``threshold``."""
    balls = labels[labels["cls"] == "ball"]
    truth = {f: g[["x1", "y1", "x2", "y2"]].to_numpy(float) for f, g in balls.groupby("frame_id")}
    started = time.perf_counter()
    found = {f: [d for d in labeller.label([({"frame_id": f}, rgb)])[0] if d.cls == "ball" and d.score >= threshold]
             for f, rgb in frames.items()}
    seconds = time.perf_counter() - started
    tp = fp = fn = 0
    for f, dets in found.items():
        boxes = np.array([[d.x1, d.y1, d.x2, d.y2] for d in dets], float).reshape(-1, 4)
        a, b, c = match_counts(boxes, np.array([d.score for d in dets]), truth.get(f, np.zeros((0, 4))), 0.5)
        tp, fp, fn = tp + a, fp + b, fn + c
    return (len(frames) / seconds, tp / max(1, tp + fp), tp / max(1, tp + fn), 2 * tp / max(1, 2 * tp + fp + fn))


def report_real(data: Path, published: Path) -> None:
    if not (data / "images").is_dir():
        print(f"real frames: skipped, no {data}/images (the RoboEireann set of ../shared)")
        return
    from real_frames import load_set  # beside this script

    from pipeline.labels import RefineConfig

    frames, index, labels, _ = load_set(data, RefineConfig())
    frames = {f: frames[f] for f in index["frame_id"]}
    print(f"real frames: {len(frames)} labelled RoboEireann frames, {int((labels['cls'] == 'ball').sum())} balls; "
          "ball boxes matched at IoU 0.5")
    print("| settings | frames/s per core | precision | recall | F1 |")
    print("|---|---|---|---|---|")
    for name, config in (("default (version 4)", ClassicalConfig()), ("version 3", ClassicalConfig(**VERSION_3)),
                         ("version 2", ClassicalConfig(**VERSION_2))):
        fps, precision, recall, f1 = real_quality(ClassicalLabeller(config), frames, labels)
        print(f"| {name} | {fps:.1f} | {precision:.3f} | {recall:.3f} | {f1:.3f} |")
    if (published / "feature_extractor_spqr.onnx").is_file():
        # No labels of the team's: SPQR's published model on the classical candidates, kept at the
        # pre-label threshold as stage prelabel keeps them.
        from pipeline.labelers.detector import DetectorLabeller
        from pipeline.params import stage_config
        from pipeline.proposals import DetectConfig

        params = Path(__file__).resolve().parents[1] / "params.yaml"
        threshold = stage_config(PrelabelConfig, params, "prelabel").score_threshold
        detect = stage_config(DetectConfig, params, "detect", {"proposals": "classical"})
        labeller = DetectorLabeller(published, detect, stage_config(PatchesConfig, params, "patches").ball_share)
        fps, precision, recall, f1 = real_quality(labeller, frames, labels, threshold)
        print(f"| detector: {published.name}, classical candidates, score >= {threshold} | {fps:.1f} | "
              f"{precision:.3f} | {recall:.3f} | {f1:.3f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=120)
    parser.add_argument("--repeat", type=int, default=3, help="passes per figure; the fastest counts")
    parser.add_argument("--real", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data"
                        / "spl-roboeireann", help="real frames with YOLO labels (images/, labels/)")
    parser.add_argument("--published", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "models"
                        / "spqr-2024", help="a model in SPQR's three-file layout, as prelabel.backend detector")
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
    report_real(args.real, args.published)


if __name__ == "__main__":
    main()
