"""Every real export in ../shared/data/formats imports with the box count counted here
independently (regex / plain JSON walking), or is refused with an InputError saying why."""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import pytest

from pipeline import annotations
from pipeline.annotations.base import SkippedShapes
from pipeline.errors import InputError

FORMATS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "formats"
pytestmark = pytest.mark.skipif(not FORMATS.is_dir(), reason="../shared/data/formats (real exports) is not here")


def exports(pattern: str) -> list[Path]:
    return sorted(FORMATS.glob(pattern)) if FORMATS.is_dir() else []


def read(path: Path) -> tuple[list, list[SkippedShapes]]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        anns = annotations.read(path)
    return anns, [w.message for w in caught if isinstance(w.message, SkippedShapes)]


def count_boxes(anns) -> int:
    return sum(len(a.boxes) for a in anns)


@pytest.mark.parametrize("path", exports("cvat/*/*.xml"), ids=lambda p: p.parent.name)
def test_cvat(path):
    text = path.read_text(encoding="utf-8")
    boxes = [b for b in re.findall(r"<box\b[^>]*>", text) if not re.search(r'rotation="(?!0(\.0*)?")', b)]
    other = re.findall(r"<(polygon|polyline|points|skeleton|mask|cuboid|tag)\b", text)
    anns, skipped = read(path)
    assert annotations.detect(path) == "cvat"
    assert count_boxes(anns) == len(boxes) > 0
    assert bool(skipped) == bool(other)  # every non-box shape is reported, none turned into a box
    assert {b.label for a in anns for b in a.boxes} == set(re.findall(r'<box\b[^>]*\blabel="([^"]*)"', text))
    assert all(a.width and a.height and b.x2 > b.x1 and b.y2 > b.y1 for a in anns for b in a.boxes)


def test_cvat_details():
    street, _ = read(FORMATS / "cvat" / "sivadhanya_street" / "annotations.xml")
    assert len(street) == 12 and street[0].name == "OIG (1).jpg" and (street[0].width, street[0].height) == (173, 173)
    datumaro, [skipped] = read(FORMATS / "cvat" / "datumaro_export_project" / "annotations.xml")
    assert [a.name for a in datumaro] == ["Test/img0.jpg", "Train/img0.jpg", "Validation/img0.jpg"]  # images/<subset>/
    assert datumaro[0].boxes[0].attributes == {"occluded": True, "z_order": 1, "a1": "true", "a2": "v3", "a3": "0003",
                                               "a4": "2.4"}
    assert skipped.counts == {"polyline": 3, "polygon": 3, "points": 3} and len(skipped.left_out) == 3
    older, _ = read(FORMATS / "cvat" / "duytue_cvat_org_2020" / "annotations.xml")
    assert len(older) == 7 and sum(not a.boxes for a in older) == 5  # reviewed images without shapes stay


def latest(task: dict) -> list:
    live = [a for a in task.get("annotations", []) if not a.get("was_cancelled")]
    return max(live, key=lambda a: a.get("updated_at", ""))["result"] if live else []


@pytest.mark.parametrize("path", exports("labelstudio/*/*.json"), ids=lambda p: f"{p.parent.name}/{p.stem}")
def test_label_studio(path):
    results = [r for t in json.loads(path.read_text()) for r in latest(t)]
    rects = [r for r in results if r["type"] == "rectanglelabels"]
    upright = [r for r in rects if r["value"].get("rotation", 0) == 0]
    assert annotations.detect(path) == "labelstudio"
    if not upright:
        with pytest.raises(InputError, match=rf"only unsupported shapes: {len(rects)} rotated rectanglelabels"):
            annotations.read(path)
        return
    anns, skipped = read(path)
    assert count_boxes(anns) == len(upright)
    assert bool(skipped) == (len(results) > len(upright))
    assert all(0 <= b.x1 < b.x2 <= a.width and 0 <= b.y1 < b.y2 <= a.height for a in anns for b in a.boxes)


def test_label_studio_details():
    two_users, _ = read(FORMATS / "labelstudio" / "converter_yolo" / "data.json")
    assert [a.name for a in two_users] == ["/image1", "/image2"] and two_users[0].width == 2800
    assert {b.label for b in two_users[0].boxes} == {"parasites", "white"}
    overflow, _ = read(FORMATS / "labelstudio" / "converter_csv" / "csv_test.json")
    car = overflow[1].boxes[0]  # x 92.93 + 7.5 % and y 57.39 + 44.18 %: clipped to the image
    assert (car.x2, car.y2) == (768, 510) and car.score == pytest.approx(0.2962464632651445)
    sdk, [skipped] = read(FORMATS / "labelstudio" / "sdk_export_coco" / "data.json")
    assert skipped.counts == {"polygonlabels": 1, "keypointlabels": 2} and count_boxes(sdk) == 1


@pytest.mark.parametrize("path", exports("coco/*/*.json"), ids=lambda p: p.parent.name)
def test_coco(path):
    data = json.loads(path.read_text())
    assert annotations.detect(path) == "coco"
    anns, skipped = read(path)
    assert count_boxes(anns) == len(data["annotations"]) and not skipped
    assert len(anns) == len(data["images"])


@pytest.mark.parametrize("path", [FORMATS / "yolo" / "ultralytics_coco8" / "coco8" / "labels",
                                  FORMATS / "yolo" / "roboflow_cones_cubes_yolov8" / "test" / "labels"],
                         ids=lambda p: p.parents[1].name)
def test_yolo(path):
    lines = [line for f in path.rglob("*.txt") for line in f.read_text().splitlines() if line.strip()]
    assert annotations.detect(path) == "yolo"
    assert count_boxes(read(path)[0]) == len(lines)


@pytest.mark.parametrize("folder,fmt", [("cvat/sivadhanya_street", "cvat"), ("labelstudio/sdk_export_coco", "labelstudio"),
                                        ("coco/roboflow_chess_pieces_v23_test", "coco")])
def test_export_folders_with_one_annotation_file(folder, fmt):
    assert annotations.detect(FORMATS / folder) == fmt


def test_folder_with_two_exports_asks_which():
    with pytest.raises(InputError, match=r"holds 2 annotation files \(data\.json \(labelstudio\), data_obb\.json"):
        annotations.detect(FORMATS / "labelstudio" / "converter_yolo")
