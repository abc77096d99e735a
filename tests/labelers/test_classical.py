"""Tests of the classical (weight-free) pseudo-labeller on simulator frames and real NAO images."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.labelers.base import Detection
from pipeline.labelers.classical import ClassicalConfig, ClassicalLabeller, segment
from pipeline.simulate.render import simulate_sequence

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
ROBO = SHARED / "data" / "spl-roboeireann"

# Measured (version 1): sim recall 0.60, precision 0.49; RoboEireann subset recall 0.48.
# Measured (version 2): sim recall 0.86, precision 0.60; RoboEireann subset recall 0.49.
# Measured (version 3): sim recall 0.63, precision 0.52; RoboEireann subset recall 0.57. Version 3
# trades these clear simulated balls for real frames (all 291 RoboEireann frames: ball F1 0.54 ->
# 0.63) and the whole demo (F1 0.28 -> 0.30): see pipeline/labelers/classical.py.
RECALL_FLOOR = 0.6
PRECISION_FLOOR = 0.45
ROBO_RECALL_FLOOR = 0.35


def _iou(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _match(dets: list[Detection], gts: list, ignore: list) -> tuple[int, int, int]:
    """Greedy by score at IoU >= 0.5; detections on ignored (small / hidden) balls count neither way."""
    used: set[int] = set()
    tp = fp = 0
    for d in sorted((d for d in dets if d.cls == "ball"), key=lambda d: -d.score):
        box = (d.x1, d.y1, d.x2, d.y2)
        best, bj = 0.5, -1
        for j, g in enumerate(gts):
            if j not in used and _iou(box, g) >= best:
                best, bj = _iou(box, g), j
        if bj >= 0:
            used.add(bj)
            tp += 1
        elif not any(_iou(box, g) >= 0.3 for g in ignore):
            fp += 1
    return tp, fp, len(gts)


@functools.lru_cache(maxsize=1)
def _sim_frames() -> list:
    frames = []
    for seed, env in ((3, "indoor"), (5, "white_balance"), (7, "outdoor_sun")):
        for i, (upper, _lower) in enumerate(simulate_sequence(seed, env, 60)):
            if i % 5 == 0:
                frames.append(upper)
    return frames


@functools.lru_cache(maxsize=1)
def _sim_results():
    lab = ClassicalLabeller()
    return [(f, lab.detect(f.rgb)) for f in _sim_frames()]


def _split(objects):
    gts, ign = [], []
    for o in objects:
        if o.cls != "ball":
            continue
        box = (o.x1, o.y1, o.x2, o.y2)
        (gts if o.r >= 5 and o.visible_fraction >= 0.5 and not o.cut_by_border else ign).append(box)
    return gts, ign


def test_sim_precision_recall():
    tp = fp = n = 0
    for frame, dets in _sim_results():
        gts, ign = _split(frame.objects)
        a, b, c = _match(dets, gts, ign)
        tp, fp, n = tp + a, fp + b, n + c
    assert n >= 10, "test scenes should contain clearly visible balls"
    recall, precision = tp / n, tp / max(1, tp + fp)
    print(f"sim recall {recall:.2f} precision {precision:.2f} ({tp}/{n}, fp {fp})")
    assert recall >= RECALL_FLOOR
    assert precision >= PRECISION_FLOOR


def test_detections_valid():
    for frame, dets in _sim_results():
        h, w = frame.rgb.shape[:2]
        for d in dets:
            assert d.cls in ("ball", "robot")
            assert 0 <= d.x1 < d.x2 <= w and 0 <= d.y1 < d.y2 <= h
            assert 0.0 <= d.score <= 1.0
            if d.cls == "ball":
                assert ClassicalConfig().min_ball_radius <= d.r <= ClassicalConfig().max_ball_radius
        assert sum(d.cls == "ball" for d in dets) <= ClassicalConfig().max_balls


def test_uniform_green_and_noise_give_no_balls():
    lab = ClassicalLabeller()
    green = np.zeros((480, 640, 3), np.uint8)
    green[...] = (40, 140, 50)
    assert not [d for d in lab.detect(green) if d.cls == "ball"]
    rng = np.random.default_rng(0)
    n_balls = 0
    for _ in range(5):
        noise = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        n_balls += sum(d.cls == "ball" for d in lab.detect(noise))
    assert n_balls <= 1
    assert lab.detect(np.zeros((4, 4, 3), np.uint8)) == []


def test_deterministic_and_label_api():
    frames = _sim_frames()[:6]
    lab = ClassicalLabeller()
    a = lab.label([({"frame_id": str(i)}, f.rgb) for i, f in enumerate(frames)])
    b = [ClassicalLabeller().detect(f.rgb.copy()) for f in frames]
    assert a == b
    assert lab.name == "classical" and isinstance(lab.version, str)


@pytest.mark.skipif(not (ROBO / "images").is_dir(), reason="shared RoboEireann frames not present (/work/shared)")
def test_roboeireann_recall():
    import cv2

    images = sorted((ROBO / "images").glob("*.jpg"))[::4][:60]
    lab = ClassicalLabeller()
    tp = n = 0
    for path in images:
        rgb = cv2.imread(str(path))[:, :, ::-1].copy()
        h, w = rgb.shape[:2]
        gts = []
        label = ROBO / "labels" / (path.stem + ".txt")
        if label.exists():
            for line in label.read_text().splitlines():
                p = line.split()
                if len(p) >= 5 and int(float(p[0])) == 0:
                    cx, cy, bw, bh = (float(v) for v in p[1:5])
                    gts.append(((cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h))
        a, _, c = _match(lab.detect(rgb), gts, [])
        tp, n = tp + a, n + c
    assert n > 0
    print(f"RoboEireann recall {tp / n:.2f} ({tp}/{n})")
    assert tp / n >= ROBO_RECALL_FLOOR


def test_a_candidate_found_too_small_is_refined_to_the_whole_ball():
    """The segmentation runs at a quarter of the resolution and its candidate can be half the
    ball (a white piece between dark patches): refinement in ``refine_reach`` candidate radii
    still finds the whole disc, where the 2 radii of version 3 cut it off."""
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[...] = (40, 140, 50)
    cv2.circle(rgb, (320, 240), 30, (235, 235, 235), -1)
    for dx, dy in ((0, 0), (17, 9), (-15, 12), (4, -18)):
        cv2.circle(rgb, (320 + dx, 240 + dy), 5, (25, 25, 25), -1)
    field = segment(rgb, ClassicalConfig()).field
    refined = ClassicalLabeller().ball_evidence(rgb, 320.0, 240.0, 12.0, field)
    assert refined is not None and abs(refined.r - 30) <= 2.5
    assert abs(refined.cx - 320) <= 2 and abs(refined.cy - 240) <= 2
    cut = ClassicalLabeller(ClassicalConfig(refine_reach=2.0)).ball_evidence(rgb, 320.0, 240.0, 12.0, field)
    assert cut is None or cut.r < 27
