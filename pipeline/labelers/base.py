"""The labeller interface: frames in, scored boxes per class out.

Every backend (the paper's YOLO-World, the classical fallback, detections read from files)
returns :class:`Detection` lists, which the ``prelabel`` stage turns into rows of the
``schema.LABELS`` table.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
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


class Labeller(Protocol):
    """A pseudo-labelling backend. ``version`` names the model (a weights hash, a library
    version) so a label table says exactly what produced it."""

    name: str
    version: str

    def label(self, frames: Sequence[tuple[dict, np.ndarray]]) -> list[list[Detection]]:
        """Detections for each ``(metadata, rgb)`` frame of a batch, in order."""
        ...
