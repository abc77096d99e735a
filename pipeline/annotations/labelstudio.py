"""Label Studio JSON export: a list of tasks, each ``{"data": {"image": ...}, "annotations": [...],
"predictions": [...]}``; every annotation / prediction has ``result`` regions whose ``value`` gives
x, y, width, height in percent of ``original_width`` / ``original_height``.

Reviewed vs not: a task's boxes are those of its latest non-cancelled annotation (by
``updated_at``, then id). A task without one was not reviewed and is left out, so an image in
the result means "a person looked at it" (an empty box list: nothing there). Predictions are our
own pre-annotations and are read only when asked (``use_predictions``).

``rectanglelabels`` are boxes, ``ellipselabels`` boxes with a circle; rotated rectangles,
rotated ellipses, polygons, keypoints, brushes, ... are counted and reported as in the CVAT reader (a task with only
those is left out; a file with no box is refused). Non-shape results (choices, text) are ignored.
Percentages slightly outside 0..100 (real exports have them) are clipped. Without
``original_width`` / ``original_height`` the boxes stay fractions (``normalized``); an image with
no regions has no size in the export.

The writer exports pseudo-labels as ``predictions``, boxes clipped to the image; a box with a circle also gets an ellipse
whose id is the rectangle's id + ``-circle``, which is how the reader pairs them again.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from xml.sax.saxutils import quoteattr

from pipeline.annotations.base import (
    Box,
    ImageAnnotations,
    load_json,
    number,
    pair_circles,
    pixel_boxes,
    report_skipped,
)
from pipeline.errors import InputError
from pipeline.store import atomic_file

FILE_NAME = "tasks.json"
CONFIG_NAME = "label_config.xml"
CIRCLE_SUFFIX = "-circle"
SLACK = 5.0  # percent outside the image that is clipped; more means the values are not percent
SHAPES = ("rectangle", "ellipse", "polygon", "keypoint", "brush", "polyline", "bitmask", "cuboid")


def load(path: Path) -> list:
    """The task list; malformed JSON names its line and column."""
    data = load_json(path)
    if not isinstance(data, list):
        raise InputError(path, "not a Label Studio export: expected a list of tasks")
    return data


def read_file(path: Path, use_predictions: bool = False) -> list[ImageAnnotations]:
    """The reviewed tasks' images and boxes; ``use_predictions``: unreviewed tasks give their latest prediction."""
    path = Path(path)
    tasks = load(path)
    images, skipped, left_out, reviewed = [], Counter(), [], 0
    for i, task in enumerate(tasks):
        where = f"[{i}]"
        if not isinstance(task, dict) or not isinstance(task.get("data"), dict):
            raise InputError(path, f"{where}: a task needs a 'data' object")
        name = task["data"].get("image")
        if not isinstance(name, str) or not name:
            raise InputError(path, f"{where}: data.image (the image path or URL) is missing")
        found = _latest(path, task, "annotations", where)
        reviewed += found is not None
        if found is None and use_predictions:
            found = _latest(path, task, "predictions", where)
        if found is None:
            continue
        result_where, result = found
        image, unsupported = _image(path, name, result, result_where)
        skipped.update(unsupported)
        if unsupported and not image.boxes:
            left_out.append(name)
        else:
            images.append(image)
    if tasks and not reviewed and not use_predictions:
        raise InputError(path, f"none of the {len(tasks)} tasks has a submitted annotation (predictions are not "
                               "reviews): annotate in Label Studio, then export again")
    report_skipped(path, images, skipped, left_out)
    return images


def _latest(path: Path, task: dict, key: str, where: str) -> tuple[str, list] | None:
    """The ``result`` of the task's latest non-cancelled annotation (or prediction), with where it is."""
    entries = task.get(key) or []
    if not isinstance(entries, list):
        raise InputError(path, f"{where}.{key}: not a list")
    live = []
    for j, entry in enumerate(entries):
        if not isinstance(entry, dict) or not isinstance(entry.get("result"), list):
            raise InputError(path, f"{where}.{key}[{j}]: needs a 'result' list")
        if not entry.get("was_cancelled"):
            live.append((str(entry.get("updated_at") or entry.get("created_at") or ""), j, entry))
    if not live:
        return None
    _, j, entry = max(live, key=lambda e: (e[0], _number(e[2].get("id")), e[1]))
    return f"{where}.{key}[{j}].result", entry["result"]


def _number(value) -> float:
    found = number(value)
    return -math.inf if found is None else found


def _image(path: Path, name: str, result: list, where: str) -> tuple[ImageAnnotations, Counter]:
    width = height = None
    regions: list[tuple[str, Box]] = []
    unsupported: Counter = Counter()
    for k, region in enumerate(result):
        at = f"{where}[{k}]"
        if not isinstance(region, dict) or not isinstance(region.get("value"), dict):
            raise InputError(path, f"{at}: a result needs a 'value' object")
        kind, rotation = str(region.get("type", "")), region["value"].get("rotation") or 0
        if kind in ("rectanglelabels", "ellipselabels") and number(rotation) is None:
            raise InputError(path, f"{at}: value.rotation must be a number of degrees, got {rotation!r}")
        if kind in ("rectanglelabels", "ellipselabels") and number(rotation) % 360:
            unsupported[f"rotated {kind}"] += 1
        elif kind in ("rectanglelabels", "ellipselabels"):
            # Every region's size is checked, not only the first one's: the ellipse radius uses its own.
            region_width = _size(path, region, "original_width", at)
            region_height = _size(path, region, "original_height", at)
            width, height = width or region_width, height or region_height
            regions.append((str(region.get("id", "")), _region(path, kind, region, at)))
        elif kind.removesuffix("labels") in SHAPES:
            unsupported[kind] += 1
    ids = {rid.removesuffix(CIRCLE_SUFFIX) for rid, box in regions if box.circle and rid.endswith(CIRCLE_SUFFIX)}
    shapes = [(rid.removesuffix(CIRCLE_SUFFIX) if rid.removesuffix(CIRCLE_SUFFIX) in ids else None, box)
              for rid, box in regions]
    boxes = pair_circles(shapes)
    if width is None or height is None:  # no size in the export: keep fractions, in_pixels converts
        return ImageAnnotations(name, boxes, normalized=True), unsupported
    pixels = ImageAnnotations(name, boxes, width, height, normalized=True).in_pixels(width, height)
    return ImageAnnotations(name, pixels, width, height), unsupported


def _size(path: Path, region: dict, key: str, where: str) -> int | None:
    value = region.get(key)
    if value is None:
        return None
    size = number(value)
    if size is None or size < 1:
        raise InputError(path, f"{where}: {key} must be a positive number of pixels, got {value!r}")
    return int(size)


def _region(path: Path, kind: str, region: dict, where: str) -> Box:
    """One rectangle / ellipse as fractions of the image side (clipped to it)."""
    value = region["value"]
    keys = ("x", "y", "width", "height") if kind == "rectanglelabels" else ("x", "y", "radiusX", "radiusY")
    numbers = [number(value.get(key)) for key in keys]
    if None in numbers:
        raise InputError(path, f"{where}: value needs numbers {', '.join(keys)}, got "
                               f"{ {k: value.get(k) for k in keys} }")
    labels = value.get(kind)
    if not (isinstance(labels, list) and labels and isinstance(labels[0], str) and labels[0]):
        raise InputError(path, f"{where}: value.{kind} must list the label, got {labels!r}")
    a, b, c, d = numbers
    if not (c > 0 and d > 0):
        problem = "box has non-positive size" if kind == "rectanglelabels" else "ellipse has non-positive radius"
        raise InputError(path, f"{where}: {problem} ({keys[2]} {c}, {keys[3]} {d})")
    x1, y1, x2, y2 = (a, b, a + c, b + d) if kind == "rectanglelabels" else (a - c, b - d, a + c, b + d)
    if min(x1, y1) < -SLACK or max(x2, y2) > 100 + SLACK:
        raise InputError(path, f"{where}: region ({x1:g}, {y1:g})-({x2:g}, {y2:g}) is outside 0..100: "
                               "Label Studio values are percent of the image")
    x1, y1, x2, y2 = (min(max(v, 0.0), 100.0) / 100 for v in (x1, y1, x2, y2))
    score = region.get("score")
    if isinstance(score, (int, float)) and not isinstance(score, bool):
        score = number(score)
        if score is None:
            raise InputError(path, f"{where}: score must be a finite number, got {region.get('score')!r}")
    else:
        score = None
    box = Box(labels[0], x1, y1, x2, y2, score, {"id": region.get("id")})
    if kind == "ellipselabels":
        # r as a fraction of the width: the mean of the radii in pixels needs the aspect ratio.
        width, height = number(region.get("original_width")), number(region.get("original_height"))
        aspect = height / width if width and height and width > 0 and height > 0 else 1.0
        box.cx, box.cy, box.r = a / 100, b / 100, (c + d * aspect) / 200
    if not (box.x2 > box.x1 and box.y2 > box.y1):
        raise InputError(path, f"{where}: region lies outside the image")
    return box


def write_file(path: Path, images: list[ImageAnnotations], model_version: str = "pseudo-labels") -> Path:
    """Tasks with the boxes as ``predictions`` (pre-annotations), written atomically."""
    path = Path(path)
    tasks = []
    for image in images:
        results = []
        for k, box in enumerate(pixel_boxes(image)):
            if box.x2 > 0 and box.y2 > 0 and box.x1 < image.width and box.y1 < image.height:  # else nothing to draw
                results.extend(_results(f"p{k}", box, image.width, image.height))
        scores = [b.score for b in image.boxes if b.score is not None]
        prediction = {"model_version": model_version, "result": results}
        if scores:
            prediction["score"] = min(scores)  # the task's least certain box: sort by it to review first
        tasks.append({"data": {"image": image.name}, "predictions": [prediction]})
    with atomic_file(path, "w") as f:
        json.dump(tasks, f, indent=1)
    return path


def _results(rid: str, box: Box, width: int, height: int) -> list[dict]:
    common = {"from_name": "label", "to_name": "image", "original_width": width, "original_height": height,
              "image_rotation": 0}
    if box.score is not None:
        common["score"] = box.score
    x1, y1 = max(box.x1, 0.0) / width * 100, max(box.y1, 0.0) / height * 100
    x2, y2 = min(box.x2, width) / width * 100, min(box.y2, height) / height * 100
    out = [{"id": rid, "type": "rectanglelabels", **common,
            "value": {"x": x1, "y": y1, "width": x2 - x1, "height": y2 - y1, "rotation": 0,
                      "rectanglelabels": [box.label]}}]
    if box.circle is not None:
        cx, cy, r = box.circle
        out.append({"id": rid + CIRCLE_SUFFIX, "type": "ellipselabels", **common, "from_name": "circle",
                    "value": {"x": cx / width * 100, "y": cy / height * 100, "radiusX": r / width * 100,
                              "radiusY": r / height * 100, "rotation": 0, "ellipselabels": [box.label]}})
    return out


def write_config(path: Path, labels: list[str]) -> Path:
    """The labeling config matching :func:`write_file`: rectangles and ellipses of each label."""
    items = "".join(f"\n    <Label value={quoteattr(label)}/>" for label in labels)
    text = (f'<View>\n  <Image name="image" value="$image"/>\n'
            f'  <RectangleLabels name="label" toName="image">{items}\n  </RectangleLabels>\n'
            f'  <EllipseLabels name="circle" toName="image">{items}\n  </EllipseLabels>\n</View>\n')
    with atomic_file(path, "w") as f:
        f.write(text)
    return Path(path)
