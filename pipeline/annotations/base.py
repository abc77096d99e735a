"""What every annotation-format reader returns: boxes per image, named as in the export."""

from __future__ import annotations

import json
import math
import warnings
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath

from pipeline.errors import InputError


def read_text(path: Path) -> str:
    """A text file as UTF-8 (a byte-order mark is dropped); InputError where it is not UTF-8."""
    try:
        return Path(path).read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputError(path, f"not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except OSError as exc:
        raise InputError(path, f"cannot read: {exc.strerror or exc}") from None


def load_json(path: Path):
    """A JSON file's value; InputError for malformed JSON (naming line and column), numbers with
    more digits than Python converts, and nesting deeper than the parser's recursion limit."""
    text = read_text(path)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None
    except ValueError as exc:  # an integer of more than sys.get_int_max_str_digits() digits
        raise InputError(path, f"not valid JSON ({exc})") from None
    except RecursionError:
        raise InputError(path, "not valid JSON: nested too deeply to read") from None


def number(value) -> float | None:
    """``value`` as a finite float, or None where it is not a number (bools, strings, NaN,
    infinities and integers too large for a float count as not a number)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    try:
        out = float(value)
    except OverflowError:
        return None
    return out if math.isfinite(out) else None


# Ungrouped box + ellipse of one label overlapping at least this much are one object (see pair_circles).
PAIR_IOU = 0.5


@dataclass
class Box:
    """One labelled box. Pixels, or fractions of the image side when ``normalized``.

    ``cx, cy, r``: the ball circle where the format carries one (CVAT / Label Studio ellipses),
    else None; in the box's units (``cx`` and ``r`` as fractions of the width when normalised)."""

    label: str
    x1: float
    y1: float
    x2: float
    y2: float
    score: float | None = None
    attributes: dict = field(default_factory=dict)
    cx: float | None = None
    cy: float | None = None
    r: float | None = None

    @property
    def circle(self) -> tuple[float, float, float] | None:
        """``(cx, cy, r)``, or None when the format gave no circle (None or NaN fields)."""
        if self.cx is None or self.cy is None or self.r is None or math.isnan(self.r):
            return None
        return self.cx, self.cy, self.r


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
        out = []
        for b in self.boxes:
            circle = b.circle
            cx, cy, r = (circle[0] * width, circle[1] * height, circle[2] * width) if circle else (None, None, None)
            out.append(Box(b.label, b.x1 * width, b.y1 * height, b.x2 * width, b.y2 * height, b.score, b.attributes,
                           cx, cy, r))
        return out


class SkippedShapes(UserWarning):
    """Shapes a reader could not import as boxes (polygons, points, rotated boxes, ...).

    ``counts``: shape kind -> how many; ``left_out``: images dropped because they held only
    such shapes (importing them as "reviewed, nothing there" would teach false negatives)."""

    def __init__(self, path: Path, counts: dict[str, int], left_out: list[str]):
        self.path, self.counts, self.left_out = Path(path), dict(counts), list(left_out)
        message = f"{self.path}: skipped {describe(self.counts)} (only boxes and ellipses are imported)"
        if self.left_out:
            shown = ", ".join(self.left_out[:5]) + (", ..." if len(self.left_out) > 5 else "")
            message += f"; {len(self.left_out)} image(s) with no box left out: {shown}"
        super().__init__(message)


def describe(counts: dict[str, int]) -> str:
    """``{"polygon": 4, "points": 1}`` -> ``"4 polygon, 1 points"``, most frequent first."""
    return ", ".join(f"{n} {kind}" for kind, n in Counter(counts).most_common())


def report_skipped(path: Path, images: list[ImageAnnotations], skipped: dict[str, int], left_out: list[str]) -> None:
    """Refuse a file whose only shapes are unsupported ones; else warn about what was skipped."""
    if not skipped:
        return
    if not any(image.boxes for image in images):
        raise InputError(path, f"no boxes, only unsupported shapes: {describe(skipped)}; "
                               "this importer reads (unrotated) boxes and ellipses only")
    warnings.warn(SkippedShapes(path, skipped, left_out), stacklevel=3)


def iou(a: Box, b: Box) -> float:
    w = min(a.x2, b.x2) - max(a.x1, b.x1)
    h = min(a.y2, b.y2) - max(a.y1, b.y1)
    if w <= 0 or h <= 0:
        return 0.0
    inter = w * h
    return inter / ((a.x2 - a.x1) * (a.y2 - a.y1) + (b.x2 - b.x1) * (b.y2 - b.y1) - inter)


def pair_circles(shapes: list[tuple[str | None, Box]]) -> list[Box]:
    """Merge each box with the ellipse drawn for the same object into one Box (writers emit both).

    ``shapes``: ``(group, box)`` in document order; ellipses are the boxes with a circle. A box
    and an ellipse of the same label pair when they share a group (CVAT ``group_id``, our Label
    Studio ids), or, both ungrouped, when they overlap by ``PAIR_IOU`` (an annotator drew both).
    The pair keeps the box's corners and the ellipse's circle: each is what the annotator left.
    An unpaired ellipse stays an object of its own (box = its bounding box)."""
    candidates = sorted(
        ((iou(a, b), i, j) for i, (ga, a) in enumerate(shapes) if a.circle is None
         for j, (gb, b) in enumerate(shapes) if b.circle is not None and a.label == b.label and ga == gb),
        key=lambda c: (-c[0], c[1], c[2]))
    partner: dict[int, int] = {}
    taken: set[int] = set()
    for overlap, i, j in candidates:
        if i in partner or j in taken or (shapes[i][0] is None and overlap < PAIR_IOU):
            continue
        partner[i] = j
        taken.add(j)
    out = []
    for i, (_, box) in enumerate(shapes):
        if i in taken:
            continue
        if i in partner:
            ellipse = shapes[partner[i]][1]
            box = replace(box, score=box.score if box.score is not None else ellipse.score,
                          cx=ellipse.cx, cy=ellipse.cy, r=ellipse.r)
        out.append(box)
    return out


def pixel_boxes(image: ImageAnnotations) -> list[Box]:
    """The boxes in pixels for a writer, which needs the image size."""
    if image.width is None or image.height is None:
        raise ValueError(f"image {image.name!r}: width and height are needed to write it")
    return image.in_pixels(image.width, image.height)


def label_set(images: list[ImageAnnotations], labels: list[str] | None = None) -> list[str]:
    """``labels`` (in their order) plus any other label the boxes use, sorted: the class list."""
    given = list(labels or [])
    return given + sorted({b.label for image in images for b in image.boxes} - set(given))
