"""Detections drawn on frames: an overlay image per frame and a video per source and camera,
for a person to check what the detector found and missed (stage ``detect``'s ``--draw``)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline import schema

__all__ = ["Drawer", "draw", "DETECTION_COLOUR", "TRUTH_COLOUR"]


DETECTION_COLOUR = (255, 64, 0)  # RGB: orange-red
TRUTH_COLOUR = (0, 255, 255)  # RGB: cyan


def draw(rgb: np.ndarray, detections: pd.DataFrame, truth: pd.DataFrame | None = None,
         threshold: float = 0.5) -> np.ndarray:
    """A copy of the frame with the truth circles (cyan, thin) and the detections at or above
    ``threshold`` (orange, with their score), as RGB."""
    out = np.ascontiguousarray(rgb, np.uint8).copy()
    shift = 4  # sub-pixel drawing
    one = 1 << shift
    if truth is not None:
        for cx, cy, r in truth[["cx", "cy", "r"]].to_numpy(np.float64):
            cv2.circle(out, (int(cx * one), int(cy * one)), max(1, int(r * one)), TRUTH_COLOUR, 1, cv2.LINE_AA, shift)
    scale = max(0.45, out.shape[0] / 800)  # readable on a 320x240 lower image and a 640x480 upper one
    for cx, cy, r, s in detections[["cx", "cy", "r", "score"]].to_numpy(np.float64):
        if s < threshold:
            continue
        cv2.circle(out, (int(cx * one), int(cy * one)), max(1, int(r * one)), DETECTION_COLOUR, 2, cv2.LINE_AA, shift)
        org = (int(max(0, cx - r)), int(max(12, cy - r - 4)))
        # Dark outline under the text: the score stays legible on white lines and bright field.
        cv2.putText(out, f"{s:.2f}", org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, f"{s:.2f}", org, cv2.FONT_HERSHEY_SIMPLEX, scale, DETECTION_COLOUR, 1, cv2.LINE_AA)
    return out


class Drawer:
    """Overlay PNGs (``overlays/<frame id>.png``) and, with ``video``, one MP4 per source and
    camera (``video/<source>_<camera>.mp4``, mp4v; frame sizes differ between cameras)."""

    def __init__(self, out: Path, truth: Callable[[str], pd.DataFrame | None] | None, threshold: float, pngs: bool,
                 video: bool, fps: float = 10.0):
        self.out, self.threshold, self.pngs, self.video, self.fps = out, threshold, pngs, video, fps
        self.truth = truth
        self.writers: dict[str, cv2.VideoWriter] = {}
        if pngs:
            (out / "overlays").mkdir(parents=True, exist_ok=True)
        if video:
            (out / "video").mkdir(parents=True, exist_ok=True)

    def __call__(self, meta: dict, rgb: np.ndarray, table: pd.DataFrame) -> None:
        truth = None if self.truth is None else self.truth(meta["frame_id"])
        bgr = cv2.cvtColor(draw(rgb, table, truth, self.threshold), cv2.COLOR_RGB2BGR)
        if self.pngs:
            ok, buf = cv2.imencode(".png", bgr)
            (self.out / "overlays" / f"{schema.safe_name(meta['frame_id'])}.png").write_bytes(buf.tobytes())
        if self.video:
            key = schema.safe_name(f"{meta.get('source', '')}_{meta.get('camera', '')}")
            if key not in self.writers:
                path = self.out / "video" / f"{key}.mp4"
                self.writers[key] = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
                                                    (bgr.shape[1], bgr.shape[0]))
            self.writers[key].write(bgr)

    def close(self) -> None:
        for w in self.writers.values():
            w.release()
