"""COCO JSON (``instances_*.json``, Roboflow and CVAT COCO exports, detector outputs).

``images`` give file names and sizes, ``annotations`` give ``bbox = [x, y, w, h]`` in pixels and
optionally ``score``; ``categories`` name the classes. Quirks of real exports are accepted:
string ids and ``iscrowd``, unused parent categories, images without annotations.
"""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.annotations.base import Box, ImageAnnotations
from pipeline.errors import InputError


def read_file(path: Path) -> list[ImageAnnotations]:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(path, f"not valid JSON ({exc})") from None
    if not isinstance(data, dict) or not isinstance(data.get("images"), list):
        raise InputError(path, "not a COCO file: expected an object with 'images', 'annotations', 'categories'")
    categories = {str(c.get("id")): str(c.get("name")) for c in data.get("categories", []) if isinstance(c, dict)}
    images: dict[str, ImageAnnotations] = {}
    for i, img in enumerate(data["images"]):
        if not isinstance(img, dict) or "id" not in img or "file_name" not in img:
            raise InputError(path, f"images[{i}]: needs 'id' and 'file_name'")
        images[str(img["id"])] = ImageAnnotations(name=str(img["file_name"]), boxes=[],
                                                  width=_int(img.get("width")), height=_int(img.get("height")))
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
        if not (isinstance(bbox, list) and len(bbox) == 4 and all(isinstance(v, (int, float)) for v in bbox)):
            raise InputError(path, f"{where}: bbox must be [x, y, width, height], got {bbox!r}")
        x, y, w, h = map(float, bbox)
        if w <= 0 or h <= 0:
            raise InputError(path, f"{where}: bbox has non-positive size {bbox}")
        score = ann.get("score")
        image.boxes.append(Box(label, x, y, x + w, y + h, float(score) if isinstance(score, (int, float)) else None,
                               {"id": ann.get("id"), "iscrowd": str(ann.get("iscrowd", 0)) in ("1", "True", "true")}))
    return list(images.values())


def _int(value) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None
