"""Label Studio JSON: reviewed vs unreviewed tasks, percent geometry, pairing, unsupported regions."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import pytest

from pipeline.annotations import labelstudio
from pipeline.annotations.base import Box, ImageAnnotations, SkippedShapes
from pipeline.errors import InputError


def rect(x, y, w, h, label="ball", rotation=0, rid="r1", size=(200, 100), **extra):
    region = {"id": rid, "type": "rectanglelabels", "from_name": "label", "to_name": "image",
              "value": {"x": x, "y": y, "width": w, "height": h, "rotation": rotation, "rectanglelabels": [label]}, **extra}
    if size:
        region["original_width"], region["original_height"] = size
    return region


def task(name, *annotations, predictions=()):
    return {"data": {"image": name}, "annotations": list(annotations), "predictions": list(predictions)}


def annotation(*result, updated="2024-01-01T00:00:00Z", cancelled=False, aid=1):
    return {"id": aid, "result": list(result), "was_cancelled": cancelled, "updated_at": updated}


def write(tmp_path, tasks, name="export.json"):
    path = tmp_path / name
    path.write_text(json.dumps(tasks, indent=1))
    return path


def test_percent_to_pixels_and_latest_non_cancelled_annotation(tmp_path):
    path = write(tmp_path, [
        task("/data/upload/a.jpg",
             annotation(rect(10, 20, 5, 10), updated="2024-01-02T00:00:00Z", aid=1),
             annotation(rect(50, 50, 10, 10, label="robot", score=0.3), updated="2024-01-03T00:00:00Z", aid=2),
             annotation(rect(0, 0, 1, 1), updated="2024-01-09T00:00:00Z", cancelled=True, aid=3)),
    ])
    [ann] = labelstudio.read_file(path)
    assert (ann.name, ann.width, ann.height, ann.normalized) == ("/data/upload/a.jpg", 200, 100, False)
    [box] = ann.boxes
    assert (box.label, box.score) == ("robot", 0.3)
    assert [round(v, 9) for v in (box.x1, box.y1, box.x2, box.y2)] == [100, 50, 120, 60]


def test_unreviewed_tasks_are_left_out_and_predictions_only_on_request(tmp_path):
    path = write(tmp_path, [
        task("a.jpg", annotation()),  # reviewed: nothing there
        task("b.jpg", predictions=[{"result": [rect(1, 1, 5, 5)], "model_version": "m"}]),  # not reviewed
        task("c.jpg", annotation(rect(1, 1, 5, 5), cancelled=True)),  # skipped by the annotator
    ])
    assert [(a.name, a.boxes) for a in labelstudio.read_file(path)] == [("a.jpg", [])]
    assert [(a.name, len(a.boxes)) for a in labelstudio.read_file(path, use_predictions=True)] == [
        ("a.jpg", 0), ("b.jpg", 1)]


def test_nothing_reviewed_is_refused(tmp_path):
    path = write(tmp_path, [task("b.jpg", predictions=[{"result": [rect(1, 1, 5, 5)]}])])
    with pytest.raises(InputError, match="none of the 1 tasks has a submitted annotation"):
        labelstudio.read_file(path)


def test_slight_overflow_is_clipped_and_a_far_one_refused(tmp_path):
    path = write(tmp_path, [task("a.jpg", annotation(rect(92.93, 57.39, 7.5, 44.18)))])
    [box] = labelstudio.read_file(path)[0].boxes
    assert (box.x2, box.y2) == (200, 100) and round(box.x1, 6) == 185.86
    with pytest.raises(InputError, match=r"\[0\]\.annotations\[0\]\.result\[0\]: .*outside 0\.\.100: .*percent"):
        labelstudio.read_file(write(tmp_path, [task("a.jpg", annotation(rect(150, 10, 20, 20)))]))


def test_ellipse_circle_uses_both_radii_in_pixels(tmp_path):
    ellipse = {"id": "e", "type": "ellipselabels", "original_width": 200, "original_height": 100,
               "value": {"x": 50, "y": 50, "radiusX": 10, "radiusY": 30, "rotation": 0, "ellipselabels": ["ball"]}}
    [box] = labelstudio.read_file(write(tmp_path, [task("a.jpg", annotation(ellipse))]))[0].boxes
    assert box.circle == pytest.approx((100, 50, 25))  # radii 20 px and 30 px
    assert (box.x1, box.y1, box.x2, box.y2) == pytest.approx((80, 20, 120, 80))


def test_no_image_size_keeps_fractions(tmp_path):
    [ann] = labelstudio.read_file(write(tmp_path, [task("a.jpg", annotation(rect(10, 20, 30, 40, size=None)))]))
    assert ann.normalized and ann.width is None
    assert [round(v, 9) for v in vars(ann.in_pixels(100, 10)[0]).values() if isinstance(v, float)] == [10, 2, 40, 6]


def test_rotated_and_polygon_regions_are_skipped_and_reported(tmp_path):
    polygon = {"id": "p", "type": "polygonlabels", "value": {"points": [[1, 1], [2, 2], [3, 1]], "polygonlabels": ["x"]}}
    choice = {"id": "c", "type": "choices", "value": {"choices": ["good"]}}
    path = write(tmp_path, [task("a.jpg", annotation(rect(1, 1, 5, 5), rect(1, 1, 5, 5, rotation=30), polygon, choice)),
                            task("b.jpg", annotation(rect(1, 1, 5, 5, rotation=359)))])
    with pytest.warns(SkippedShapes) as caught:
        anns = labelstudio.read_file(path)
    assert [(a.name, len(a.boxes)) for a in anns] == [("a.jpg", 1)]
    assert caught[0].message.counts == {"rotated rectanglelabels": 2, "polygonlabels": 1}
    assert caught[0].message.left_out == ["b.jpg"]


def test_only_rotated_rectangles_are_refused(tmp_path):
    path = write(tmp_path, [task("a.jpg", annotation(rect(1, 1, 5, 5, rotation=10), rect(1, 1, 5, 5, rotation=20)))])
    with pytest.raises(InputError, match="only unsupported shapes: 2 rotated rectanglelabels"):
        labelstudio.read_file(path)


@pytest.mark.parametrize("tasks,message", [
    ({"data": {}}, "expected a list of tasks"),
    ([{"annotations": []}], r"\[0\]: a task needs a 'data' object"),
    ([{"data": {"text": "x"}}], r"\[0\]: data.image .* is missing"),
    ([task("a.jpg", annotation(rect(1, 1, 0, 5)))], r"\[0\]\.annotations\[0\]\.result\[0\]: box has non-positive size"),
    ([task("a.jpg", annotation(rect(1, 1, "5", 5)))], r"result\[0\]: value needs numbers x, y, width, height"),
    ([task("a.jpg", annotation({**rect(1, 1, 5, 5), "value": {"x": 1, "y": 1, "width": 5, "height": 5}}))],
     r"result\[0\]: value.rectanglelabels must list the label"),
    ([task("a.jpg", annotation(rect(1, 1, 5, 5, size=(0, 100))))], r"result\[0\]: original_width must be a positive"),
    ([task("a.jpg", {"id": 1})], r"\[0\]\.annotations\[0\]: needs a 'result' list"),
    ([task("a.jpg", annotation(rect(1, 1, 5, 5, rotation="none")))], r"result\[0\]: value.rotation must be a number"),
])
def test_bad_input_names_the_json_index(tmp_path, tasks, message):
    with pytest.raises(InputError, match=message):
        labelstudio.read_file(write(tmp_path, tasks))


def test_malformed_json_names_the_line(tmp_path):
    path = tmp_path / "export.json"
    path.write_text('[\n {"data": {"image": "a.jpg"}\n  "annotations": []}\n]\n')
    with pytest.raises(InputError, match=r"export\.json: not valid JSON \(Expecting ',' delimiter: line 3"):
        labelstudio.read_file(path)


def test_writer_makes_predictions_and_a_matching_config(tmp_path):
    images = [ImageAnnotations("a.jpg", [Box("ball", 10, 10, 30, 30, 0.8, cx=20, cy=20, r=10),
                                         Box("robot", -5, 0, 50, 120, 0.4), Box("robot", 300, 0, 310, 5)], 200, 100)]
    path = labelstudio.write_file(tmp_path / "tasks.json", images, model_version="yolo-world 1")
    [written] = json.loads(path.read_text())
    [prediction] = written["predictions"]
    assert written["data"] == {"image": "a.jpg"} and "annotations" not in written
    assert (prediction["model_version"], prediction["score"]) == ("yolo-world 1", 0.4)
    kinds = [(r["type"], r["id"]) for r in prediction["result"]]
    assert kinds == [("rectanglelabels", "p0"), ("ellipselabels", "p0-circle"), ("rectanglelabels", "p1")]
    robot = prediction["result"][2]["value"]
    assert (robot["x"], robot["y"], robot["width"], robot["height"]) == (0, 0, 25, 100)  # clipped to the image
    config = ET.parse(labelstudio.write_config(tmp_path / "label_config.xml", ["ball", "robot & co"])).getroot()
    controls = {c.tag: (c.get("name"), [lab.get("value") for lab in c]) for c in config if c.tag != "Image"}
    assert controls == {"RectangleLabels": ("label", ["ball", "robot & co"]),
                        "EllipseLabels": ("circle", ["ball", "robot & co"])}
    names = {r["from_name"] for r in prediction["result"]}
    assert names == {"label", "circle"} and config.find("Image").get("name") == "image"
