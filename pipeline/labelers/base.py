"""The labeller interface: frames in, scored boxes per class out.

Every backend (the paper's YOLO-World, the classical fallback, detections read from files)
returns :class:`Detection` lists, which the ``prelabel`` stage turns into rows of the
``schema.LABELS`` table.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from pathlib import Path
from dataclasses import dataclass
from typing import Protocol

import numpy as np

CLASSES = ("ball", "robot")


@dataclass
class Detection:
    """One box in pixels (x2, y2 exclusive), with the ball circle where the backend knows it."""

    cls: str  # one of CLASSES
    x1: float
    y1: float
    x2: float
    y2: float
    score: float  # 0..1, higher = more confident
    cx: float = math.nan
    cy: float = math.nan
    r: float = math.nan

    def circle(self) -> tuple[float, float, float]:
        """The ball circle: the backend's own, else inscribed in the box (r = (w + h) / 4)."""
        if not math.isnan(self.r):
            return self.cx, self.cy, self.r
        return (self.x1 + self.x2) / 2, (self.y1 + self.y2) / 2, ((self.x2 - self.x1) + (self.y2 - self.y1)) / 4


def ball_circle(x1: float, y1: float, x2: float, y2: float, width: int, height: int,
                border: float = 1.0) -> tuple[float, float, float]:
    """The ball circle of a box: inscribed, unless the box touches the image border, where the
    ball is cut: then the radius is half the longer side and the centre sits that far from the
    side the ball is still whole on (annotation tools give boxes, the patches need circles)."""
    w, h = x2 - x1, y2 - y1
    cut = {"left": x1 <= border, "right": x2 >= width - border, "top": y1 <= border, "bottom": y2 >= height - border}
    if not any(cut.values()):
        return (x1 + x2) / 2, (y1 + y2) / 2, (w + h) / 4
    r = max(w, h) / 2
    cx = x2 - r if cut["left"] and not cut["right"] else x1 + r if cut["right"] and not cut["left"] else (x1 + x2) / 2
    cy = y2 - r if cut["top"] and not cut["bottom"] else y1 + r if cut["bottom"] and not cut["top"] else (y1 + y2) / 2
    return cx, cy, r


def file_hash(path: Path) -> str:
    """The first 12 hex digits of a weights file's SHA-256 (of a model folder's files, by name):
    the labeller version a table records."""
    digest = hashlib.sha256()
    for part in sorted(p for p in path.iterdir() if p.is_file()) if path.is_dir() else [path]:
        if path.is_dir():
            digest.update(part.name.encode())
        with open(part, "rb") as f:
            for chunk in iter(lambda f=f: f.read(1 << 20), b""):
                digest.update(chunk)
    return digest.hexdigest()[:12]


class Labeller(Protocol):
    """A pseudo-labelling backend. ``version`` names the model (a weights hash, a library
    version) so a label table says exactly what produced it."""

    name: str
    version: str

    def label(self, frames: Sequence[tuple[dict, np.ndarray]]) -> list[list[Detection]]:
        """Detections for each ``(metadata, rgb)`` frame of a batch, in order."""
        ...
