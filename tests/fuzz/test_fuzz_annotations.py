"""Fuzzing the annotation readers (CVAT XML, COCO JSON, YOLO txt + data.yaml, Label Studio JSON).

Valid exports are written by our own writers, then damaged at the byte level (cuts, flips) and at
the structure level (a JSON value or XML attribute replaced by NaN, inf, a negative or huge
number, a wrong type; ids that point nowhere; elements dropped or repeated; YOLO lines with the
wrong number of fields). Each case goes through ``annotations.detect`` and ``annotations.read``
as the refinement stage does. A result must be usable: finite boxes of positive size, positive
image sizes, finite scores and circles.
"""

from __future__ import annotations

import copy
import json
import math
import shutil
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from fuzz_harness import SETTINGS, cut_offsets, damaged, run_case
from hypothesis import given
from hypothesis import strategies as st

from pipeline import annotations
from pipeline.annotations import labelstudio
from pipeline.annotations.base import Box, ImageAnnotations, SkippedShapes

IMAGES = [
    ImageAnnotations("frames/log 1/000001.png", [
        Box("ball", 100.25, 80.5, 120.75, 101.0, 0.91, cx=110.5, cy=90.75, r=10.25),
        Box("robot", 300, 50, 420.5, 400, 0.42),
    ], 640, 480),
    ImageAnnotations("frames/log 1/000002.png", [], 640, 480),
    ImageAnnotations("other/shot3.jpg", [Box("ball", 1, 2, 31, 42, None, cx=16, cy=22, r=14)], 320, 240),
]


def _finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values)


def check_result(images: list[ImageAnnotations]) -> None:
    """What the refinement stage relies on in a result."""
    assert isinstance(images, list)
    for image in images:
        assert isinstance(image, ImageAnnotations) and isinstance(image.name, str) and image.name
        for side in (image.width, image.height):
            assert side is None or (isinstance(side, int) and side > 0), f"{image.name}: image size {side!r}"
        for box in image.boxes:
            assert isinstance(box.label, str) and box.label, f"{image.name}: label {box.label!r}"
            assert _finite(box.x1, box.y1, box.x2, box.y2), f"{image.name}: box {box}"
            assert box.x2 > box.x1 and box.y2 > box.y1, f"{image.name}: box {box}"
            assert box.score is None or _finite(box.score), f"{image.name}: score {box.score!r}"
            if box.circle is not None:
                assert _finite(*box.circle) and box.circle[2] > 0, f"{image.name}: circle {box.circle}"


def consume(path: Path) -> str:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        fmt = annotations.detect(path)
        images = annotations.read(path, yolo_names={0: "ball", 1: "robot"})
    assert fmt in annotations.FORMATS
    check_result(images)
    for warning in caught:
        assert issubclass(warning.category, SkippedShapes), f"unexpected warning {warning.message}"
    return "ok, shapes skipped" if caught else "ok"


# --- fixtures ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def exports(tmp_path_factory) -> dict[str, Path]:
    """One valid export per format; Label Studio's predictions become submitted annotations."""
    root = tmp_path_factory.mktemp("exports")
    out = {}
    for fmt in annotations.FORMATS:
        annotations.write(fmt, root / fmt, IMAGES, labels=["ball", "robot"])
        out[fmt] = root / fmt
    tasks_path = root / "labelstudio" / labelstudio.FILE_NAME
    tasks = json.loads(tasks_path.read_text())
    for i, t in enumerate(tasks):
        t["annotations"] = [{"id": i + 1, "result": t.pop("predictions")[0]["result"], "was_cancelled": False,
                             "updated_at": "2024-01-01T00:00:00Z"}]
    tasks_path.write_text(json.dumps(tasks, indent=1))
    (root / "labelstudio" / labelstudio.CONFIG_NAME).unlink()  # a folder with one export in it
    return out


_FILES = {"cvat": "annotations.xml", "coco": "instances_default.json", "labelstudio": labelstudio.FILE_NAME}


def _copy(src: Path, dst: Path) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    return dst


def test_fixtures_are_valid(exports, tmp_path):
    for fmt, folder in exports.items():
        target = _copy(folder, tmp_path / fmt)
        assert run_case(f"{fmt} (fixtures)", target, consume) == "ok"
        if fmt in _FILES:
            assert run_case(f"{fmt} (fixtures)", target / _FILES[fmt], consume) == "ok"


# --- byte level -------------------------------------------------------------------------------


@SETTINGS
@given(data=st.data())
def test_fuzz_annotation_bytes(exports, tmp_path, data):
    fmt = data.draw(st.sampled_from(annotations.FORMATS), label="format")
    folder = _copy(exports[fmt], tmp_path / "export")
    if fmt == "yolo":
        target = data.draw(st.sampled_from(sorted(p for p in folder.rglob("*") if p.is_file())), label="file")
    else:
        target = folder / _FILES[fmt]
    target.write_bytes(data.draw(damaged(target.read_bytes()), label="bytes"))
    run_case(fmt, folder if fmt == "yolo" else target, consume)


@pytest.mark.parametrize("fmt", annotations.FORMATS)
def test_every_cut(exports, tmp_path, fmt):
    folder = _copy(exports[fmt], tmp_path / "export")
    target = folder / ("data.yaml" if fmt == "yolo" else _FILES[fmt])
    valid = target.read_bytes()
    for size in cut_offsets(len(valid), every_below=256, most=200):
        target.write_bytes(valid[:size])
        run_case(f"{fmt} (every cut)", folder if fmt == "yolo" else target, consume)
    if fmt == "yolo":
        target.write_bytes(valid)
        label = folder / "labels" / "000001.txt"
        valid = label.read_bytes()
        for size in range(len(valid)):
            label.write_bytes(valid[:size])
            run_case("yolo (every cut)", folder, consume)


# --- structure level: JSON --------------------------------------------------------------------

_BIG_DIGITS = "@@big-digits@@"
_DEEP = "@@deep@@"
NASTY = st.sampled_from([
    None, True, False, 0, -1, 1, 2, -1e9, 1e308, -1e308, 1e-320, float("nan"), float("inf"), float("-inf"),
    10**30, 2**63, "", "x", "1", "NaN", [], {}, [1, 2], [0, 0, 0, 0], [1, 1, float("nan"), 3], [1, 1, 1e308, 1e308],
    {"id": 1}, [[[[[]]]]], _BIG_DIGITS, _DEEP, "a" * 2000,
]).map(copy.deepcopy)  # a fresh list or dict each time: later mutations must not change the constants


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


def _get(node, path):
    for k in path:
        node = node[k]
    return node


@st.composite
def mutated_json(draw, doc):
    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, 3))):
        paths = list(_paths(doc))
        path = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(["replace", "replace", "replace", "delete", "repeat", "renumber"]))
        if not path:
            if op == "replace":
                doc = draw(NASTY)
            continue
        parent, key = _get(doc, path[:-1]), path[-1]
        if op == "replace":
            parent[key] = draw(NASTY)
        elif op == "delete":
            del parent[key]
        elif op == "repeat" and isinstance(parent, list):
            parent.insert(key, copy.deepcopy(parent[key]))
        elif op == "renumber":  # an id, image_id or category_id that points elsewhere
            parent[key] = draw(st.sampled_from([0, 1, 2, 3, 99, "1", "2", None]))
    return doc


def _dump(doc) -> str:
    text = json.dumps(doc)
    text = text.replace(json.dumps(_BIG_DIGITS), "9" * 5000)  # more digits than int() takes
    return text.replace(json.dumps(_DEEP), "[" * 100_000 + "]" * 100_000)  # deeper than json's recursion


@SETTINGS
@given(data=st.data())
def test_fuzz_json_structure(exports, tmp_path, data):
    fmt = data.draw(st.sampled_from(["coco", "labelstudio"]), label="format")
    doc = json.loads((exports[fmt] / _FILES[fmt]).read_text())
    path = tmp_path / _FILES[fmt]
    path.write_text(_dump(data.draw(mutated_json(doc), label="document")))
    run_case(f"{fmt} (structure)", path, consume)


# --- structure level: CVAT XML ----------------------------------------------------------------

_XML_VALUES = st.sampled_from(["nan", "NaN", "inf", "-inf", "-1", "0", "1e400", "1e308", "-1e308", "", "abc",
                               " 5 ", "0x10", "1_000", "\u0967\u0968", "3.5", "10", "640", "1", "2", "box",
                               "ball", "\x00"[:0] + "\u00e9"])
_XML_KEYS = ["name", "width", "height", "xtl", "ytl", "xbr", "ybr", "cx", "cy", "rx", "ry", "rotation", "z_order",
             "label", "group_id", "occluded", "subset"]


@SETTINGS
@given(data=st.data())
def test_fuzz_cvat_structure(exports, tmp_path, data):
    root = ET.parse(exports["cvat"] / _FILES["cvat"]).getroot()
    for _ in range(data.draw(st.integers(1, 3), label="mutations")):
        elements = list(root.iter())
        element = data.draw(st.sampled_from(elements), label="element")
        op = data.draw(st.sampled_from(["set", "set", "set", "unset", "drop", "repeat", "child"]), label="op")
        if op == "set":
            element.set(data.draw(st.sampled_from(_XML_KEYS), label="key"), data.draw(_XML_VALUES, label="value"))
        elif op == "unset" and element.attrib:
            del element.attrib[data.draw(st.sampled_from(sorted(element.attrib)), label="key")]
        elif op in ("drop", "repeat") and element is not root:
            parent = next(p for p in root.iter() if element in list(p))
            if op == "drop":
                parent.remove(element)
            else:
                parent.insert(list(parent).index(element), copy.deepcopy(element))
        elif op == "child":
            tag = data.draw(st.sampled_from(["box", "ellipse", "polygon", "attribute", "track", "image", "tag"]))
            ET.SubElement(element, tag, {k: data.draw(_XML_VALUES) for k in data.draw(
                st.lists(st.sampled_from(_XML_KEYS), max_size=5, unique=True))})
    encoding = data.draw(st.sampled_from(["utf-8", "utf-8", "utf-16", "latin-1"]), label="encoding")
    path = tmp_path / _FILES["cvat"]
    ET.ElementTree(root).write(path, encoding=encoding, xml_declaration=True)
    run_case("cvat (structure)", path, consume)


def test_cvat_entity_expansion_and_odd_declarations(tmp_path):
    """A billion-laughs file, an unknown declared encoding, a DTD with an external entity."""
    path = tmp_path / "annotations.xml"
    lol = "".join(f'<!ENTITY l{i} "{f"&l{i - 1};" * 10}">' for i in range(1, 10))
    cases = [
        f'<?xml version="1.0"?><!DOCTYPE a [<!ENTITY l0 "lol">{lol}]><annotations><image name="&l9;" '
        'width="1" height="1"/></annotations>',
        '<?xml version="1.0" encoding="no-such-codec"?><annotations/>',
        '<?xml version="1.0" encoding="utf-32"?><annotations/>',
        '<?xml version="1.0"?><!DOCTYPE a [<!ENTITY e SYSTEM "file:///etc/passwd">]>'
        '<annotations><image name="&e;" width="1" height="1"/></annotations>',
        "<annotations>" + "<x>" * 50_000 + "</x>" * 50_000 + "</annotations>",
    ]
    for text in cases:
        path.write_text(text, encoding="utf-8")
        run_case("cvat (structure)", path, consume)


# --- structure level: YOLO --------------------------------------------------------------------

_FIELD = st.sampled_from(["0", "1", "2", "-1", "0.5", "0.1", "1.0", "nan", "inf", "-inf", "1e400", "-0.5", "2.0",
                          "x", "1e-320", "9" * 5000, "0x1", "\u0967", "0.5e0"])


@SETTINGS
@given(data=st.data())
def test_fuzz_yolo_structure(exports, tmp_path, data):
    folder = _copy(exports["yolo"], tmp_path / "export")
    label = folder / "labels" / "000001.txt"
    lines = [" ".join(data.draw(st.lists(_FIELD, min_size=0, max_size=9), label="fields"))
             for _ in range(data.draw(st.integers(0, 4), label="lines"))]
    label.write_text("\n".join(lines) + "\n")
    names = data.draw(st.sampled_from([
        None, "names: [ball, robot]", "names: {0: ball, 1: robot}", "names: {a: ball}", "names: 5", "names:",
        "names: [[1, 2], {x: y}]", "names: {0: [ball]}", "names: {1e400: ball}", "names: {-1: ball, 0: robot}",
        "[1, 2", "names: !!python/object:os.system x", "nc: 2\n", "\t- bad",
        "a: &a [x, x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
        "c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c, *c]\n"
        "e: &e [*d, *d, *d, *d, *d, *d, *d, *d, *d, *d]\nf: &f [*e, *e, *e, *e, *e, *e, *e, *e, *e, *e]\n"
        "g: &g [*f, *f, *f, *f, *f, *f, *f, *f, *f, *f]\nnames: [*g, *g, *g, *g, *g, *g, *g, *g, *g, *g]\n",
        "names: " + "[" * 400 + "]" * 400,  # deeper ones (RecursionError) are in test_fuzz_regressions
    ]), label="data.yaml")
    if names is None:
        (folder / "data.yaml").unlink()
    else:
        (folder / "data.yaml").write_text(names)
    run_case("yolo (structure)", folder, consume)


def test_undecodable_text_files(exports, tmp_path):
    """Bytes that are not UTF-8 in every text file a reader opens."""
    for fmt in annotations.FORMATS:
        folder = _copy(exports[fmt], tmp_path / fmt)
        files = sorted(p for p in folder.rglob("*") if p.is_file())
        for target in files:
            valid = target.read_bytes()
            for bad in (b"\xff\xfe\x00", b"\xc3(", b"\x80"):
                target.write_bytes(valid[:20] + bad + valid[20:])
                run_case(f"{fmt} (encoding)", folder, consume)
            target.write_bytes(valid)
    yolo = folder = _copy(exports["yolo"], tmp_path / "classes")
    (yolo / "data.yaml").unlink()
    (yolo / "classes.txt").write_bytes(b"ball\n\xff\xferobot\n")
    run_case("yolo (encoding)", folder, consume)
