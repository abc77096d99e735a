"""Real NAO patches for the tests that compare engines: the RoboEireann frames of ../shared cut as
SPQR's robot cuts them, and SPQR's published model beside them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[3] / "shared"
SPQR_MODEL = SHARED / "models" / "spqr-2024"
REAL = SHARED / "data" / "spl-roboeireann"


def real_grey_patches(n: int = 1000) -> np.ndarray:
    """``n`` grey patches [N, 32, 32] of the RoboEireann frames, cut as SPQR's robot cuts them: half
    at labelled balls (the spot moved up to a radius), half at random places of the same size."""
    import cv2

    from pipeline import spqr

    rng = np.random.default_rng(0)
    out = []
    labels = sorted((REAL / "labels").glob("*.txt"))
    while len(out) < n:
        label = labels[int(rng.integers(len(labels)))]
        rows = [line.split() for line in label.read_text().split("\n") if line.startswith("0 ")]
        if not rows:
            continue
        image = next((REAL / "images").glob(label.stem + ".*"))
        frame = spqr.grey(cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB))
        height, width = frame.shape
        cx, cy, w, h = (float(v) for v in rows[int(rng.integers(len(rows)))][1:])
        r = (w * width + h * height) / 4
        side = spqr.window_side(r)
        spot = (int(cx * width + rng.uniform(-r, r)), int(cy * height + rng.uniform(-r, r)))
        out.append(spqr.extract_patch(frame, spot, side))
        out.append(spqr.extract_patch(frame, (int(rng.integers(width)), int(rng.integers(height))), side))
    return np.stack(out[:n])
