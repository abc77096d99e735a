"""What every annotation-format reader returns: boxes per image, named as in the export."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import PurePosixPath


@dataclass
class Box:
    """One labelled box. Pixels, or fractions of the image side when ``normalized``."""

    label: str
    x1: float
    y1: float
    x2: float
    y2: float
    score: float | None = None
    attributes: dict = field(default_factory=dict)


@dataclass
class ImageAnnotations:
    """The boxes of one image. ``name`` is the image's path as the export writes it."""

    name: str
    boxes: list[Box]
    width: int | None = None
    height: int | None = None
    normalized: bool = False  # YOLO: coordinates are fractions of width / height

    @property
    def stem(self) -> str:
        """File name without folders and extension: how exports are matched to frames."""
        return PurePosixPath(self.name.replace("\\", "/")).stem

    def in_pixels(self, width: int, height: int) -> list[Box]:
        """The boxes in pixels of an image of ``width`` x ``height``."""
        if not self.normalized:
            return list(self.boxes)
        return [Box(b.label, b.x1 * width, b.y1 * height, b.x2 * width, b.y2 * height, b.score, b.attributes)
                for b in self.boxes]
