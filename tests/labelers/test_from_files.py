"""Backend ``labels``: existing YOLO / COCO detections matched to frames."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.labelers.from_files import FileLabeller

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
FRAME = {"frame_id": "log_upper_000001", "original_name": "images/shot7.jpg"}


def test_yolo_boxes_come_back_in_pixels(tmp_path):
    labels = tmp_path / "labels"
    labels.mkdir()
    (labels / "classes.txt").write_text("ball\nrobot\ngoalpost\n")
    (labels / "shot7.txt").write_text("0 0.5 0.25 0.1 0.2\n1 0.25 0.5 0.5 1.0 0.8\n2 0.9 0.9 0.1 0.1\n")
    det = FileLabeller(labels).label([(FRAME, np.zeros((480, 640, 3), np.uint8))])[0]
    assert [(d.cls, d.x1, d.y1, d.x2, d.y2, d.score) for d in det] == [
        ("ball", 288.0, 72.0, 352.0, 168.0, 1.0), ("robot", 0.0, 0.0, 320.0, 480.0, 0.8)]
    assert det[0].circle() == (320.0, 120.0, 40.0)


def test_coco_boxes_scores_and_unmatched_images(tmp_path):
    data = {"images": [{"id": 1, "file_name": "shot7.jpg", "width": 640, "height": 480},
                       {"id": "2", "file_name": "other.jpg"}],
            "categories": [{"id": 0, "name": "things"}, {"id": 3, "name": "sports ball"}],
            "annotations": [{"id": 1, "image_id": 1, "category_id": 3, "bbox": [10, 20, 30, 40], "score": 0.4}]}
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(data))
    labeller = FileLabeller(path)
    [det] = labeller.label([(FRAME, np.zeros((480, 640, 3), np.uint8))])[0]
    assert (det.cls, det.x1, det.y1, det.x2, det.y2, det.score) == ("ball", 10.0, 20.0, 40.0, 60.0, 0.4)
    assert labeller.unmatched() == ["other"]


@pytest.mark.parametrize("line,message", [
    ("0 0.5 0.5 0.1\n", "3 numbers after the class id"),
    ("7 0.5 0.5 0.1 0.1\n", "class id 7 has no name"),
    ("0 5 5 1 1\n", "normalised to 0..1"),
    ("0 0.5 0.5 0 0.1\n", "non-positive size"),
    ("ball 0.5 0.5 0.1 0.1\n", "expected 'class cx cy w h'"),
])
def test_bad_yolo_lines_name_the_file_and_line(tmp_path, line, message):
    (tmp_path / "classes.txt").write_text("ball\n")
    (tmp_path / "a.txt").write_text(line)
    with pytest.raises(InputError, match=rf"a\.txt: line 1: .*{message}"):
        FileLabeller(tmp_path)


def test_bad_coco_names_the_annotation(tmp_path):
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"images": [{"id": 1, "file_name": "a.jpg"}], "categories": [{"id": 1, "name": "ball"}],
                                "annotations": [{"image_id": 9, "category_id": 1, "bbox": [0, 0, 1, 1]}]}))
    with pytest.raises(InputError, match=r"c\.json: annotations\[0\]: image_id 9 is not in 'images'"):
        FileLabeller(path)


@pytest.mark.skipif(not (SHARED / "data").is_dir(), reason="../shared/data (real fixture files) is not here")
def test_real_roboeireann_labels_match_their_frames(tmp_path):
    from pipeline.extract import extract
    from pipeline.frames import ExtractConfig
    from pipeline.store import FramesStore

    root = SHARED / "data" / "spl-roboeireann"
    extract([root / "images"], tmp_path / "frames", ExtractConfig(), progress=False)
    names = {0: "ball", 1: "robot", 2: "goalpost", 3: "goalspot"}
    labeller = FileLabeller(root / "labels", yolo_names=names)
    dets = [d for meta, rgb in FramesStore(tmp_path / "frames").frames() for d in labeller.label([(meta, rgb)])[0]]
    assert labeller.unmatched() == []
    assert sum(d.cls == "ball" for d in dets) == 261  # every ball box of the dataset
    assert all(0 <= d.x1 < d.x2 <= 640 and 0 <= d.y1 < d.y2 <= 480 for d in dets)
