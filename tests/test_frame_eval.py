"""Full-frame evaluation: full-frame AP and per-frame outcomes against hand-computed values (the
truth from an annotation export is tested through ``detect`` in test_detect.py)."""

from __future__ import annotations

import math

import pandas as pd
import pytest

from pipeline import schema
from pipeline.frame_eval import frame_ap, frame_outcomes


def labels_table(rows) -> pd.DataFrame:
    """LABELS rows from (frame_id, cx, cy, r); r NaN -> a box (cx, cy) = centre, side 2 * 10."""
    out = []
    for fid, cx, cy, r in rows:
        half = 10 if math.isnan(r) else r
        out.append({"frame_id": fid, "cls": "ball", "x1": cx - half, "y1": cy - half, "x2": cx + half,
                    "y2": cy + half, "cx": cx if not math.isnan(r) else math.nan,
                    "cy": cy if not math.isnan(r) else math.nan, "r": r, "score": 1.0, "backend": "labels",
                    "backend_version": "1", "origin": "refined"})
    out.append({"frame_id": rows[0][0], "cls": "robot", "x1": 0, "y1": 0, "x2": 50, "y2": 90, "cx": math.nan,
                "cy": math.nan, "r": math.nan, "score": 1.0, "backend": "labels", "backend_version": "1",
                "origin": "refined"})
    return pd.DataFrame(out, columns=schema.LABELS.names)


def _dets(rows) -> pd.DataFrame:
    return pd.DataFrame([{"frame_id": f, "cx": cx, "cy": cy, "r": r, "score": s} for f, cx, cy, r, s in rows])


def test_frame_ap_equals_hand_computed_values():
    labels = labels_table([("a", 100, 100, 10), ("b", 50, 50, math.nan)])  # b: a 20 px box -> circle r = 10
    dets = _dets([("a", 100, 100, 10 / 0.9, 0.9),  # same centre, IoU (10 / 11.1)^2 = 0.81
                  ("a", 300, 300, 10, 0.8),  # false positive
                  ("c", 20, 20, 5, 0.95)])  # false positive in a frame without a ball
    m = frame_ap(dets, labels, ["a", "b", "c"])
    # Ranked: FP (0.95), TP (0.9), FP (0.8) with 2 balls: precision 0, 1/2, 1/3 at recall 0, 1/2, 1/2;
    # interpolated 1/2 up to recall 0.5: 51 of the 101 recall points -> AP = 51 * 0.5 / 101.
    ap = 51 * 0.5 / 101
    assert m["ap50"] == pytest.approx(ap)
    assert [m[f"ap{t}"] for t in (70, 75, 80, 85, 90, 95)] == pytest.approx([ap, ap, ap, 0, 0, 0])
    assert m["map_70_95"] == pytest.approx(ap / 2)
    assert (m["frames"], m["balls"], m["detections"]) == (3, 2, 3)
    # Frame b's ball, from its box, matched exactly; only frames a and b evaluated.
    m = frame_ap(_dets([("b", 50, 50, 10, 0.6), ("a", 100, 100, 10, 0.7)]), labels, ["a", "b"])
    assert m["ap50"] == pytest.approx(1.0) and m["map_70_95"] == pytest.approx(1.0)
    # Frame a only: its one detection matches; the ball of b is not counted.
    assert frame_ap(dets, labels, ["a"])["ap50"] == pytest.approx(1.0)
    # Default frames: every frame with a detection or a ball.
    assert frame_ap(dets, labels)["frames"] == 3
    assert math.isnan(frame_ap(dets, labels, ["c"])["ap50"])  # no ball: AP undefined


def test_frame_ap_per_radius_bin_leaves_out_the_other_bins():
    labels = labels_table([("a", 100, 100, 5), ("a", 300, 300, 20)])
    dets = _dets([("a", 500, 100, 6, 0.9),     # a far-ball-sized false positive
                  ("a", 300, 300, 20, 0.8),    # the near ball, exactly
                  ("a", 100, 300, 40, 0.7)])   # a false positive of a very near size
    m = frame_ap(dets, labels, ["a"])
    # all balls: FP, TP, FP with 2 balls -> 1/2 up to recall 1/2
    assert m["ap50"] == pytest.approx(51 * 0.5 / 101)
    bins = m["by_radius"]
    assert list(bins) == ["0-8", "8-16", "16-32", ">32"]
    # 0-8: its ball missed, the r 6 false positive counts, the near ball's match is left out
    assert bins["0-8"]["balls"] == 1 and bins["0-8"]["ap50"] == pytest.approx(0.0)
    # 16-32: found first; the false positives lie outside the bin and match nothing: left out
    assert bins["16-32"]["balls"] == 1 and bins["16-32"]["ap50"] == pytest.approx(1.0)
    assert bins["16-32"]["map_70_95"] == pytest.approx(1.0)
    assert bins["8-16"]["balls"] == 0 and math.isnan(bins["8-16"]["ap50"])
    assert sum(b["balls"] for b in bins.values()) == m["balls"] == 2


def test_frame_outcomes_count_what_the_overlay_shows():
    labels = labels_table([("a", 100, 100, 10), ("a", 200, 100, 10), ("b", 50, 50, 10)])
    dets = _dets([("a", 100, 100, 10, 0.9),  # hit
                  ("a", 101, 100, 10, 0.8),  # the same ball again: its ball is taken -> false positive
                  ("a", 200, 100, 10, 0.3),  # below the drawing threshold: not shown, not counted
                  ("c", 20, 20, 5, 0.95)])  # false positive in a frame without a ball
    got = frame_outcomes(dets, labels, ["a", "b", "c"], threshold=0.5)
    assert got.to_dict("records") == [
        {"frame_id": "a", "balls": 2, "hits": 1, "misses": 1, "false_positives": 1},
        {"frame_id": "b", "balls": 1, "hits": 0, "misses": 1, "false_positives": 0},
        {"frame_id": "c", "balls": 0, "hits": 0, "misses": 0, "false_positives": 1}]
