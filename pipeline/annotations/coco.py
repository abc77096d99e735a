"""COCO JSON (``instances_*.json``, Roboflow and CVAT COCO exports, detector outputs).

``images`` give file names and sizes, ``annotations`` give ``bbox = [x, y, w, h]`` in pixels and
optionally ``score``; ``categories`` name the classes. Quirks of real exports are accepted:
string ids and ``iscrowd``, unused parent categories, images without annotations. Our writer adds
``circle = [cx, cy, r]`` (pixels) for ball circles, which other tools ignore and this reader keeps.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from pipeline.annotations.base import Box, ImageAnnotations, label_set, load_json, number, pixel_boxes
from pipeline.errors import InputError
from pipeline.store import atomic_file

FILE_NAME = "instances_default.json"  # the name CVAT and Datumaro give COCO exports


def read_file(path: Path) -> list[ImageAnnotations]:
    """Every image of the file (with or without boxes), in file order."""
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("images"), list):
        raise InputError(path, "not a COCO file: expected an object with 'images', 'annotations', 'categories'")
    for key in ("categories", "annotations"):
        if not isinstance(data.get(key, []), list):
            raise InputError(path, f"'{key}' must be a list, got {type(data[key]).__name__}")
    categories = {}
    for i, c in enumerate(data.get("categories", [])):
        if not isinstance(c, dict):
            continue
        name = c.get("name")
        if not (isinstance(name, (str, int)) and not isinstance(name, bool) and str(name)):
            raise InputError(path, f"categories[{i}]: 'name' must be a non-empty string, got {name!r}")
        categories[str(c.get("id"))] = str(name)
    images: dict[str, ImageAnnotations] = {}
    first: dict[str, int] = {}
    for i, img in enumerate(data["images"]):
        if not isinstance(img, dict) or "id" not in img or "file_name" not in img:
            raise InputError(path, f"images[{i}]: needs 'id' and 'file_name'")
        name, image_id = img["file_name"], str(img["id"])
        if not (isinstance(name, str) and name):
            raise InputError(path, f"images[{i}]: 'file_name' must be a non-empty string, got {name!r}")
        if image_id in first:
            raise InputError(path, f"images[{i}]: id {img['id']!r} repeats images[{first[image_id]}]")
        first[image_id] = i
        images[image_id] = ImageAnnotations(name=name, boxes=[], width=_side(path, img, "width", i),
                                            height=_side(path, img, "height", i))
    for i, ann in enumerate(data.get("annotations", [])):
        where = f"annotations[{i}]"
        if not isinstance(ann, dict):
            raise InputError(path, f"{where}: not an object")
        image = images.get(str(ann.get("image_id")))
        if image is None:
            raise InputError(path, f"{where}: image_id {ann.get('image_id')!r} is not in 'images'")
        label = categories.get(str(ann.get("category_id")))
        if label is None:
            raise InputError(path, f"{where}: category_id {ann.get('category_id')!r} is not in 'categories'")
        bbox = ann.get("bbox")
        values = [number(v) for v in bbox] if isinstance(bbox, list) else []
        if len(values) != 4 or None in values:
            raise InputError(path, f"{where}: bbox must be [x, y, width, height] (finite numbers), got {bbox!r}")
        x, y, w, h = values
        # x + w > x, not only w > 0: at 1e30 a width of 20 pixels is lost to rounding.
        if not (w > 0 and h > 0 and math.isfinite(x + w) and math.isfinite(y + h) and x + w > x and y + h > y):
            raise InputError(path, f"{where}: bbox has non-positive or impossible size {bbox}")
        score = ann.get("score")
        if isinstance(score, (int, float)) and not isinstance(score, bool):
            score = number(score)
            if score is None:
                raise InputError(path, f"{where}: score must be a finite number, got {ann.get('score')!r}")
        else:
            score = None
        box = Box(label, x, y, x + w, y + h, score,
                  {"id": ann.get("id"), "iscrowd": str(ann.get("iscrowd", 0)) in ("1", "True", "true")})
        circle = ann.get("circle")
        if circle is not None:
            values = [number(v) for v in circle] if isinstance(circle, list) else []
            if len(values) != 3 or None in values or not values[2] > 0:
                raise InputError(path, f"{where}: circle must be [cx, cy, r] with r > 0, got {circle!r}")
            box.cx, box.cy, box.r = values
        image.boxes.append(box)
    return list(images.values())


def write_file(path: Path, images: list[ImageAnnotations], labels: list[str] | None = None) -> Path:
    """A COCO detection file (atomically): category ids from 1 in ``labels`` order, then the rest sorted."""
    path = Path(path)
    names = label_set(images, labels)
    category = {name: i for i, name in enumerate(names, 1)}
    out_images, annotations = [], []
    for image_id, image in enumerate(images, 1):
        out_images.append({"id": image_id, "file_name": image.name, "width": image.width, "height": image.height})
        for box in pixel_boxes(image):
            w, h = box.x2 - box.x1, box.y2 - box.y1
            ann = {"id": len(annotations) + 1, "image_id": image_id, "category_id": category[box.label],
                   "bbox": [box.x1, box.y1, w, h], "area": w * h, "iscrowd": 0, "segmentation": []}
            if box.score is not None:
                ann["score"] = box.score
                ann["attributes"] = {"score": box.score}  # what CVAT's COCO importer keeps
            if box.circle is not None:
                ann["circle"] = list(box.circle)
            annotations.append(ann)
    data = {"images": out_images, "annotations": annotations,
            "categories": [{"id": i, "name": name, "supercategory": ""} for name, i in category.items()]}
    with atomic_file(path, "w") as f:
        json.dump(data, f, indent=1)
    return path


def _side(path: Path, img: dict, key: str, i: int) -> int | None:
    """An image's width or height: None where the export leaves it out, else a positive whole number."""
    value = img.get(key)
    if value is None:
        return None
    side = number(value)
    if side is None and isinstance(value, str):
        try:
            side = number(float(value))
        except ValueError:
            side = None
    if side is None or side < 1 or side != int(side):
        raise InputError(path, f"images[{i}]: '{key}' must be a positive whole number, got {value!r}")
    return int(side)
