"""The format layer: write -> read round trips for every format, content detection, dispatch."""

from __future__ import annotations

import json
import warnings

import pytest
import yaml

from pipeline import annotations
from pipeline.annotations import labelstudio, yolo
from pipeline.annotations.base import Box, ImageAnnotations
from pipeline.errors import InputError
from pipeline.labelers.from_files import read_annotations

IMAGES = [
    ImageAnnotations("frames/log 1/000001.png", [
        Box("ball", 100.25, 80.5, 120.75, 101.0, 0.91, cx=110.5, cy=90.75, r=10.25),
        Box("robot", 300, 50, 420.5, 400, 0.42),
        Box("ball", 600, 460, 640, 480, None, cx=622, cy=472, r=25),  # partly outside: circle bigger than box
    ], 640, 480),
    ImageAnnotations("frames/log 1/000002.png", [], 640, 480),  # reviewed, nothing there
    ImageAnnotations("other/shot(3).jpg", [Box("robot", 1, 2, 31, 42, 0.5)], 320, 240),
]
CIRCLES = {"cvat", "coco", "labelstudio"}  # YOLO has no place for them


def read_back(fmt, out):
    if fmt != "labelstudio":
        return annotations.read(out)
    return labelstudio.read_file(out / labelstudio.FILE_NAME, use_predictions=True)  # nobody reviewed yet


@pytest.mark.parametrize("fmt", annotations.FORMATS)
def test_round_trip(tmp_path, fmt):
    written = annotations.write(fmt, tmp_path / fmt, IMAGES, labels=["ball", "robot"])
    assert all(p.is_file() and p.is_relative_to(tmp_path / fmt) for p in written)
    assert annotations.detect(tmp_path / fmt) == fmt
    back = {(a.stem if fmt == "yolo" else a.name): a for a in read_back(fmt, tmp_path / fmt)}
    assert len(back) == len(IMAGES)
    tol = 0.006 if fmt == "cvat" else 1e-3  # CVAT keeps 2 decimals, YOLO 6 of a fraction
    for image in IMAGES:
        got = back[image.stem if fmt == "yolo" else image.name]
        if fmt != "yolo" and (image.boxes or fmt != "labelstudio"):  # an empty LS result has no size
            assert (got.width, got.height) == (image.width, image.height)
        boxes = got.in_pixels(image.width, image.height)
        assert len(boxes) == len(image.boxes)
        for want, have in zip(image.boxes, boxes):
            x2, y2 = min(want.x2, image.width), min(want.y2, image.height)
            assert have.label == want.label
            assert (have.x1, have.y1, have.x2, have.y2) == pytest.approx((want.x1, want.y1, x2, y2), abs=tol)
            assert have.score == (None if want.score is None else pytest.approx(want.score, rel=1e-5))
            if fmt in CIRCLES:
                assert have.circle == (None if want.circle is None else pytest.approx(want.circle, abs=tol))


def test_coco_writer_categories_from_one(tmp_path):
    [path] = annotations.write("coco", tmp_path, IMAGES, labels=["robot"])
    data = json.loads(path.read_text())
    assert data["categories"] == [{"id": 1, "name": "robot", "supercategory": ""},
                                  {"id": 2, "name": "ball", "supercategory": ""}]
    first = data["annotations"][0]
    assert (first["category_id"], first["bbox"], first["iscrowd"]) == (2, [100.25, 80.5, 20.5, 20.5], 0)
    assert first["area"] == pytest.approx(20.5 * 20.5) and first["attributes"] == {"score": 0.91}
    assert [img["id"] for img in data["images"]] == [1, 2, 3]


def test_yolo_writer_names_clipping_and_stale_labels(tmp_path):
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels" / "stale.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    images = [ImageAnnotations("a.png", [Box("robot", -10, 0, 10, 10, 0.5), Box("ball", 700, 0, 720, 10)], 640, 480),
              ImageAnnotations("b.png", [Box("ball", 0.5, 0.5, 0.75, 1.0)], normalized=True)]
    written = yolo.write_folder(tmp_path, images, ["ball", "robot"])
    assert sorted(p.name for p in (tmp_path / "labels").iterdir()) == ["a.txt", "b.txt"]
    assert [p.name for p in written] == ["data.yaml", "a.txt", "b.txt"]
    assert yaml.safe_load((tmp_path / "data.yaml").read_text())["names"] == ["ball", "robot"]
    assert (tmp_path / "labels" / "a.txt").read_text() == "1 0.007812 0.010417 0.015625 0.020833 0.500000\n"
    assert (tmp_path / "labels" / "b.txt").read_text() == "0 0.625000 0.750000 0.250000 0.500000\n"


def test_yolo_writer_refuses_colliding_stems(tmp_path):
    images = [ImageAnnotations("a/x.png", [], 4, 4), ImageAnnotations("b/x.jpg", [], 4, 4)]
    with pytest.raises(InputError, match=r"x\.txt: images 'a/x.png' and 'b/x.jpg' share a file stem"):
        yolo.write_folder(tmp_path, images)
    assert not (tmp_path / "labels").exists()


def test_writers_need_the_image_size_and_a_known_format(tmp_path):
    with pytest.raises(ValueError, match="'a.png': width and height are needed"):
        annotations.write("coco", tmp_path, [ImageAnnotations("a.png", [Box("ball", 0, 0, 1, 1)])])
    with pytest.raises(ValueError, match="unknown annotation format 'voc'"):
        annotations.write("voc", tmp_path, IMAGES)


def test_reviewed_label_studio_export_reads_through_the_dispatcher(tmp_path):
    annotations.write("labelstudio", tmp_path, IMAGES)
    tasks = json.loads((tmp_path / labelstudio.FILE_NAME).read_text())
    for t in tasks[:2]:  # the annotator accepts the first two, leaves the third alone
        t["annotations"] = [{"id": 1, "result": t["predictions"][0]["result"], "was_cancelled": False}]
    (tmp_path / labelstudio.FILE_NAME).write_text(json.dumps(tasks))
    got = annotations.read(tmp_path)
    assert [(a.name, len(a.boxes)) for a in got] == [(IMAGES[0].name, 3), (IMAGES[1].name, 0)]
    assert got[0].boxes[0].circle == pytest.approx(IMAGES[0].boxes[0].circle)


def test_detection_reads_content_not_names(tmp_path):
    annotations.write("cvat", tmp_path / "c", IMAGES)
    (tmp_path / "c" / "annotations.xml").rename(tmp_path / "c" / "export.json")
    assert annotations.detect(tmp_path / "c" / "export.json") == "cvat"
    [coco_file] = annotations.write("coco", tmp_path / "k", IMAGES)
    coco_file.rename(tmp_path / "k" / "labels.xml")
    assert annotations.detect(tmp_path / "k" / "labels.xml") == "coco"
    annotations.write("labelstudio", tmp_path / "ls", IMAGES)  # tasks.json + label_config.xml (not an export)
    assert annotations.detect(tmp_path / "ls") == "labelstudio"


@pytest.mark.parametrize("files,message", [
    ({}, "no annotations found"),
    ({"a.json": "{}", "b.json": "[]"}, "no annotations found"),
    ({"a.json": '{"images": [], "annotations": []}', "b.json": '[{"data": {"image": "x"}}]'},
     r"holds 2 annotation files \(a\.json \(coco\), b\.json \(labelstudio\)\)"),
    ({"a.json": '{"images": [\n'}, r"a\.json: not valid JSON \(.*line 2"),
    ({"a.json": '{"categories": []}'}, "neither COCO .* nor Label Studio"),
    ({"a.xml": "<View/>"}, r"XML root is <View>, not CVAT's <annotations>"),
])
def test_detection_failures_say_why(tmp_path, files, message):
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    with pytest.raises(InputError, match=message):
        annotations.detect(tmp_path)


def test_missing_path_and_single_yolo_file(tmp_path):
    with pytest.raises(InputError, match="no such file or folder"):
        annotations.read(tmp_path / "nope")
    (tmp_path / "a.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    with pytest.raises(InputError, match="a single YOLO label file: give the folder"):
        annotations.read(tmp_path / "a.txt")


def test_the_files_labeller_reads_cvat_and_label_studio_too(tmp_path):
    annotations.write("cvat", tmp_path, IMAGES)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing skipped in our own export
        got = read_annotations(tmp_path / "annotations.xml")
    assert [len(a.boxes) for a in got] == [3, 0, 1]
