"""The report's galleries: which detect overlays are shown, and patches drawn whatever the circle."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline.reporting import galleries


def test_overlays_shown_are_a_mix_of_hits_misses_and_false_positives(tmp_path):
    folder = tmp_path / "demo"
    (folder / "overlays").mkdir(parents=True)
    rows = []
    for i in range(12):  # 0-5: nothing, 6-7: misses, 8-9: hits, 10: hit + false positive, 11: false positive
        hits, misses, fps = int(i in (8, 9, 10)), int(i in (6, 7)), int(i in (10, 11))
        rows.append({"frame_id": f"f{i:02d}", "candidates": 5, "balls": hits + misses, "hits": hits,
                     "misses": misses, "false_positives": fps})
        cv2.imwrite(str(folder / "overlays" / f"f{i:02d}.png"), np.zeros((4, 4, 3), np.uint8))
    pd.DataFrame(rows).to_csv(folder / "frames.csv", index=False)
    items = galleries.overlay_items([folder], per_folder=4)
    assert [it["patch_id"] for it in items] == ["f08", "f06", "f10", "f00"]  # hit, miss, false positive, any
    assert items[2]["caption"] == "demo: f10 (1 hit, 0 misses, 1 false positive)"
    # Without outcomes (no labels): evenly spread.
    (folder / "frames.csv").unlink()
    assert [it["patch_id"] for it in galleries.overlay_items([folder], per_folder=4)] == ["f00", "f03", "f06", "f09"]


@pytest.mark.parametrize("xyr", [(0.5, 0.5, 0.25), (math.nan,) * 3, (50.0, -40.0, 1e6)])
def test_draw_patch_survives_any_circle(xyr):
    img = galleries.draw_patch(np.zeros((8, 8, 3), np.uint8), (0.5, 0.5, 0.3), xyr, zoom=4)
    assert img.shape == (32, 32, 3) and img[..., 1].max() > 100  # the true circle, green (anti-aliased)
