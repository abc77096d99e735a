"""COCO JSON (``instances_*.json``, Roboflow and CVAT COCO exports, detector outputs).

``images`` give file names and sizes, ``annotations`` give ``bbox = [x, y, w, h]`` in pixels and
optionally ``score``; ``categories`` name the classes. Quirks of real exports are accepted:
string ids and ``iscrowd``, unused parent categories, images without annotations. Our writer adds
``circle = [cx, cy, r]`` (pixels) for ball circles, which other tools ignore and this reader keeps.
"""

from __future__ import annotations

import json
from pathlib import Path

from pipeline.annotations.base import Box, ImageAnnotations, label_set, pixel_boxes
from pipeline.errors import InputError
from pipeline.store import atomic_file

FILE_NAME = "instances_default.json"  # the name CVAT and Datumaro give COCO exports


def read_file(path: Path) -> list[ImageAnnotations]:
    """Every image of the file (with or without boxes), in file order."""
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
        box = Box(label, x, y, x + w, y + h, float(score) if isinstance(score, (int, float)) else None,
                  {"id": ann.get("id"), "iscrowd": str(ann.get("iscrowd", 0)) in ("1", "True", "true")})
        circle = ann.get("circle")
        if circle is not None:
            if not (isinstance(circle, list) and len(circle) == 3 and all(isinstance(v, (int, float)) for v in circle)
                    and circle[2] > 0):
                raise InputError(path, f"{where}: circle must be [cx, cy, r] with r > 0, got {circle!r}")
            box.cx, box.cy, box.r = map(float, circle)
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


def _int(value) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None
