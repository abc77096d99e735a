"""CVAT for images 1.1 XML (``annotations.xml`` of a CVAT task, job or project export).

``<image name width height>`` elements hold ``<box xtl ytl xbr ybr>`` and ``<ellipse cx cy rx ry>``
shapes with ``<attribute name>`` children. An ellipse becomes its bounding box plus the circle
``r = (rx + ry) / 2``; a ``score`` attribute becomes ``Box.score``. Other shapes (polygon,
polyline, points, skeleton, mask, cuboid, tag, rotated boxes) are not boxes: they are counted
and reported (:class:`SkippedShapes`), never imported as boxes; an image holding only such
shapes is left out, and a file with no box at all is refused.

The writer emits, for a box with a circle, a ``<box>`` and an ``<ellipse>`` of the same label
sharing a ``group_id`` so the annotator can refine both; the reader merges them back into one
box (see :func:`pipeline.annotations.base.pair_circles`).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections import Counter
from pathlib import Path

from pipeline.annotations.base import (
    Box,
    ImageAnnotations,
    label_set,
    pair_circles,
    pixel_boxes,
    report_skipped,
)
from pipeline.errors import InputError
from pipeline.store import atomic_file

FILE_NAME = "annotations.xml"
UNSUPPORTED = ("polygon", "polyline", "points", "skeleton", "mask", "cuboid", "tag")


def parse(path: Path) -> ET.Element:
    """The root element; malformed XML names its line and column."""
    try:
        # ElementTree never fetches external entities; expat (>= 2.4) caps entity expansion.
        return ET.parse(path).getroot()
    except ET.ParseError as exc:
        line, column = exc.position
        problem = str(exc).split(": line")[0]  # expat's message without the position, given here
        raise InputError(path, f"not well-formed XML at line {line}, column {column + 1}: {problem}") from None
    except (LookupError, ValueError) as exc:  # an encoding Python lacks, or one expat cannot stream (UTF-32)
        raise InputError(path, f"XML in an encoding that cannot be read ({exc})") from None


def read_file(path: Path) -> list[ImageAnnotations]:
    """Every ``<image>`` with its boxes; warns (``SkippedShapes``) about shapes it could not import."""
    path = Path(path)
    root = parse(path)
    if root.tag != "annotations":
        raise InputError(path, f"root element is <{root.tag}>, not CVAT's <annotations>")
    if root.find("track") is not None:
        raise InputError(path, "holds <track> elements: CVAT for video is not supported, "
                               "export as CVAT for images 1.1")
    elements = root.findall("image")
    names = _names(path, elements)
    images, skipped, left_out = [], Counter(), []
    for i, (element, name) in enumerate(zip(elements, names)):
        where = f"image[{i}] {name!r}"
        shapes, unsupported = [], Counter()
        for j, shape in enumerate(element):
            kind = "rotated box" if shape.tag == "box" and _float(path, shape, "rotation", where, 0.0) % 360 else shape.tag
            if kind == "box":
                shapes.append((shape.get("group_id"), _box(path, shape, f"{where} shape[{j}] <box>")))
            elif kind == "ellipse":
                shapes.append((shape.get("group_id"), _ellipse(path, shape, f"{where} shape[{j}] <ellipse>")))
            else:
                unsupported[kind] += 1
        skipped.update(unsupported)
        if unsupported and not shapes:
            left_out.append(name)
            continue
        images.append(ImageAnnotations(name, pair_circles(shapes), _int(path, element, "width", where),
                                       _int(path, element, "height", where)))
    report_skipped(path, images, skipped, left_out)
    return images


def _names(path: Path, elements: list[ET.Element]) -> list[str]:
    """Image names; a project export repeats names across subsets, so those become ``subset/name``."""
    names = []
    for i, element in enumerate(elements):
        if not element.get("name"):
            raise InputError(path, f"image[{i}]: missing 'name'")
        names.append(element.get("name"))
    if len(set(names)) < len(names) and all(e.get("subset") for e in elements):
        names = [f"{e.get('subset')}/{n}" for e, n in zip(elements, names)]
    seen: dict[str, int] = {}
    for i, name in enumerate(names):
        if name in seen:
            raise InputError(path, f"image[{i}]: name {name!r} repeats image[{seen[name]}]")
        seen[name] = i
    return names


def _box(path: Path, shape: ET.Element, where: str) -> Box:
    x1, y1, x2, y2 = (_float(path, shape, key, where) for key in ("xtl", "ytl", "xbr", "ybr"))
    if not (x2 > x1 and y2 > y1):
        raise InputError(path, f"{where}: box has non-positive size ({x1}, {y1}, {x2}, {y2})")
    return _shape(path, shape, where, x1, y1, x2, y2)


def _ellipse(path: Path, shape: ET.Element, where: str) -> Box:
    cx, cy, rx, ry = (_float(path, shape, key, where) for key in ("cx", "cy", "rx", "ry"))
    if not (rx > 0 and ry > 0):
        raise InputError(path, f"{where}: ellipse has non-positive radius ({rx}, {ry})")
    # A rotated ellipse's bounding box: half sides sqrt((rx cos)^2 + (ry sin)^2) and the swap.
    angle = math.radians(_float(path, shape, "rotation", where, 0.0))
    hw, hh = math.hypot(rx * math.cos(angle), ry * math.sin(angle)), math.hypot(rx * math.sin(angle), ry * math.cos(angle))
    box = _shape(path, shape, where, cx - hw, cy - hh, cx + hw, cy + hh)
    box.cx, box.cy, box.r = cx, cy, (rx + ry) / 2
    return box


def _shape(path: Path, shape: ET.Element, where: str, x1: float, y1: float, x2: float, y2: float) -> Box:
    label = shape.get("label")
    if not label:
        raise InputError(path, f"{where}: missing 'label'")
    attributes: dict = {"occluded": shape.get("occluded") == "1", "z_order": int(_float(path, shape, "z_order", where, 0))}
    score = None
    for attribute in shape.findall("attribute"):
        name, text = attribute.get("name"), (attribute.text or "").strip()
        if not name:
            raise InputError(path, f"{where}: <attribute> without 'name'")
        if name == "score" and text:
            try:
                score = float(text)
            except ValueError:
                score = math.nan
            if not math.isfinite(score):
                raise InputError(path, f"{where}: score attribute {text!r} is not a number")
        elif name != "score":
            attributes[name] = text
    return Box(label, x1, y1, x2, y2, score, attributes)


def _float(path: Path, element: ET.Element, key: str, where: str, default: float | None = None) -> float:
    value = element.get(key)
    if value is None and default is not None:
        return default
    if value is None:
        raise InputError(path, f"{where}: missing '{key}'")
    try:
        number = float(value)
    except ValueError:
        number = math.nan
    if not math.isfinite(number):
        raise InputError(path, f"{where}: '{key}' must be a number, got {value!r}")
    return number


def _int(path: Path, element: ET.Element, key: str, where: str) -> int:
    value = _float(path, element, key, where)
    if value <= 0 or value != int(value):
        raise InputError(path, f"{where}: '{key}' must be a positive whole number, got {element.get(key)!r}")
    return int(value)


def write_file(path: Path, images: list[ImageAnnotations], labels: list[str] | None = None) -> Path:
    """A CVAT for images 1.1 file for a task of ``images`` (atomically); ``labels`` first in the label list."""
    path = Path(path)
    root = ET.Element("annotations")
    ET.SubElement(root, "version").text = "1.1"
    task = ET.SubElement(ET.SubElement(root, "meta"), "task")
    for key, value in (("name", "pseudo-labels"), ("size", str(len(images))), ("mode", "annotation")):
        ET.SubElement(task, key).text = value
    spec = ET.SubElement(task, "labels")
    for name in label_set(images, labels):
        label = ET.SubElement(spec, "label")
        ET.SubElement(label, "name").text = name
        ET.SubElement(label, "type").text = "any"
        # CVAT number attributes are integers (min/max/step), so a 0..1 score is kept as text.
        attribute = ET.SubElement(ET.SubElement(label, "attributes"), "attribute")
        for key, value in (("name", "score"), ("mutable", "False"), ("input_type", "text"),
                           ("default_value", ""), ("values", "")):
            ET.SubElement(attribute, key).text = value
    group = 0
    for i, image in enumerate(images):
        element = ET.SubElement(root, "image", id=str(i), name=image.name, width=str(image.width),
                                height=str(image.height))
        for box in pixel_boxes(image):
            common = {"label": box.label, "source": "auto", "occluded": "1" if box.attributes.get("occluded") else "0"}
            shapes = [ET.SubElement(element, "box", common, xtl=_num(box.x1), ytl=_num(box.y1), xbr=_num(box.x2),
                                    ybr=_num(box.y2), z_order="0")]
            if box.circle is not None:
                group += 1
                cx, cy, r = box.circle
                shapes.append(ET.SubElement(element, "ellipse", common, cx=_num(cx), cy=_num(cy), rx=_num(r),
                                            ry=_num(r), z_order="0"))
                for shape in shapes:
                    shape.set("group_id", str(group))
            if box.score is not None:
                for shape in shapes:
                    ET.SubElement(shape, "attribute", name="score").text = f"{box.score:.6g}"
    ET.indent(root)
    with atomic_file(path) as f:
        ET.ElementTree(root).write(f, encoding="utf-8", xml_declaration=True)
    return path


def _num(value: float) -> str:
    return f"{value:.2f}"  # CVAT's own precision
