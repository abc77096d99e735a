"""YOLO and COCO readers on the real exports in ../shared/data/formats (made by other tools)."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.annotations import coco, yolo

FORMATS = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "formats"
pytestmark = pytest.mark.skipif(not FORMATS.is_dir(), reason="../shared/data/formats (real exports) is not here")


def test_ultralytics_coco8_names_from_the_dataset_yaml():
    anns = yolo.read_folder(FORMATS / "yolo" / "ultralytics_coco8" / "coco8" / "labels")
    assert len(anns) == 8 and {a.name.split("/")[0] for a in anns} == {"train", "val"}
    labels = {b.label for a in anns for b in a.boxes}
    assert {"person", "giraffe"} <= labels  # dict-style `names` in coco8.yaml
    assert all(0 <= b.x1 < b.x2 <= 1.001 and 0 <= b.y1 < b.y2 <= 1.001 for a in anns for b in a.boxes)


def test_roboflow_yolov8_list_names_two_levels_up():
    anns = yolo.read_folder(FORMATS / "yolo" / "roboflow_cones_cubes_yolov8" / "test" / "labels")
    assert len(anns) == 63 and {b.label for a in anns for b in a.boxes} <= {"cone", "cube"}


@pytest.mark.parametrize("path", sorted(FORMATS.glob("coco/*/*.json")) if FORMATS.is_dir() else [], ids=lambda p: p.parent.name)
def test_real_coco_exports_read(path):
    anns = coco.read_file(path)
    assert anns and all(a.name for a in anns)
    boxes = [b for a in anns for b in a.boxes]
    assert boxes and all(b.x2 > b.x1 and b.y2 > b.y1 for b in boxes)
