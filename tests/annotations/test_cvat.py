"""CVAT for images 1.1: shapes, attributes, box + ellipse pairing, unsupported shapes, bad input."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import pytest

from pipeline.annotations import cvat
from pipeline.annotations.base import Box, ImageAnnotations, SkippedShapes
from pipeline.errors import InputError

HEAD = '<?xml version="1.0" encoding="utf-8"?>\n<annotations>\n<version>1.1</version>\n'


def xml_file(tmp_path, body: str, name: str = "annotations.xml"):
    path = tmp_path / name
    path.write_text(HEAD + body + "</annotations>\n")
    return path


def image(shapes: str, name: str = "a.png", extra: str = "") -> str:
    return f'<image id="0" name="{name}" width="640" height="480"{extra}>{shapes}</image>\n'


def test_box_attributes_and_score(tmp_path):
    path = xml_file(tmp_path, image(
        '<box label="ball" occluded="1" xtl="10" ytl="20" xbr="30.5" ybr="40" z_order="2">'
        '<attribute name="score">0.75</attribute><attribute name="kind">white</attribute></box>'))
    [ann] = cvat.read_file(path)
    assert (ann.name, ann.width, ann.height) == ("a.png", 640, 480)
    [box] = ann.boxes
    assert (box.label, box.x1, box.y1, box.x2, box.y2, box.score) == ("ball", 10, 20, 30.5, 40, 0.75)
    assert box.attributes == {"occluded": True, "z_order": 2, "kind": "white"} and box.circle is None


def test_ellipse_is_its_bounding_box_plus_circle(tmp_path):
    path = xml_file(tmp_path, image('<ellipse label="ball" cx="100" cy="50" rx="12" ry="8"/>'
                                    '<ellipse label="ball" cx="300" cy="200" rx="4" ry="2" rotation="90"/>'))
    upright, rotated = cvat.read_file(path)[0].boxes
    assert (upright.x1, upright.y1, upright.x2, upright.y2, upright.circle) == (88, 42, 112, 58, (100, 50, 10))
    # turned by 90 degrees the long radius is vertical
    assert [round(v, 9) for v in (rotated.x1, rotated.y1, rotated.x2, rotated.y2)] == [298, 196, 302, 204]


@pytest.mark.parametrize("shapes,count", [
    # grouped: one object whatever the overlap (the annotator moved the ellipse)
    (('<box label="ball" xtl="0" ytl="0" xbr="20" ybr="20" group_id="4"/>'
      '<ellipse label="ball" cx="200" cy="200" rx="10" ry="10" group_id="4"/>'), 1),
    # ungrouped but the same object: the annotator drew both
    ('<box label="ball" xtl="0" ytl="0" xbr="20" ybr="20"/><ellipse label="ball" cx="11" cy="10" rx="10" ry="10"/>', 1),
    # ungrouped and apart, or another label, or other groups: separate objects
    ('<box label="ball" xtl="0" ytl="0" xbr="20" ybr="20"/><ellipse label="ball" cx="200" cy="200" rx="10" ry="10"/>', 2),
    (('<box label="robot" xtl="0" ytl="0" xbr="20" ybr="20" group_id="1"/>'
      '<ellipse label="ball" cx="10" cy="10" rx="10" ry="10" group_id="1"/>'), 2),
    (('<box label="ball" xtl="0" ytl="0" xbr="20" ybr="20" group_id="1"/>'
      '<ellipse label="ball" cx="10" cy="10" rx="10" ry="10" group_id="2"/>'), 2),
])
def test_box_and_ellipse_pairing(tmp_path, shapes, count):
    boxes = cvat.read_file(xml_file(tmp_path, image(shapes)))[0].boxes
    assert len(boxes) == count
    if count == 1:  # the pair keeps the box's corners and the ellipse's circle
        assert (boxes[0].x1, boxes[0].y2) == (0, 20) and boxes[0].circle is not None


def test_refined_ellipse_and_box_come_back_as_one_box(tmp_path):
    path = cvat.write_file(tmp_path / "a.xml", [ImageAnnotations("a.png", [
        Box("ball", 10, 10, 30, 30, 0.9, cx=20, cy=20, r=10), Box("robot", 100, 100, 200, 300, 0.5)], 640, 480)])
    tree = ET.parse(path)
    ellipse = tree.find("image/ellipse")
    ellipse.set("cx", "22.5")  # the annotator nudges the circle, the box stays
    ellipse.set("rx", "11")
    tree.write(path)
    ball, robot = cvat.read_file(path)[0].boxes
    assert (ball.x1, ball.y1, ball.x2, ball.y2, ball.score) == (10, 10, 30, 30, 0.9)
    assert ball.circle == (22.5, 20, 10.5) and robot.circle is None


def test_writer_emits_a_valid_cvat_task(tmp_path):
    images = [ImageAnnotations("frames/x 1.png", [Box("ball", 1, 2, 11, 12, 0.5, cx=6, cy=7, r=5)], 640, 480),
              ImageAnnotations("y.png", [], 320, 240)]
    root = ET.parse(cvat.write_file(tmp_path / "out.xml", images, labels=["robot"])).getroot()
    assert root.findtext("version") == "1.1"
    labels = root.findall("meta/task/labels/label")
    assert [lab.findtext("name") for lab in labels] == ["robot", "ball"]
    assert all(lab.findtext("attributes/attribute/name") == "score" for lab in labels)
    first, second = root.findall("image")
    assert first.attrib == {"id": "0", "name": "frames/x 1.png", "width": "640", "height": "480"}
    assert second.attrib["id"] == "1" and len(second) == 0
    box, ellipse = first
    assert (box.tag, ellipse.tag) == ("box", "ellipse") and box.get("group_id") == ellipse.get("group_id")
    assert ellipse.get("label") == "ball" and box.findtext("attribute") == "0.5"


def test_writer_is_atomic(tmp_path):
    path = tmp_path / "out.xml"
    path.write_text("old")
    with pytest.raises(ValueError, match="width and height"):
        cvat.write_file(path, [ImageAnnotations("a.png", [Box("ball", 0, 0, 1, 1)])])
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["out.xml"]


def test_unsupported_shapes_are_counted_and_images_with_only_those_left_out(tmp_path):
    path = xml_file(tmp_path, image('<box label="ball" xtl="0" ytl="0" xbr="5" ybr="5"/><polygon label="ball" points="1,1;2,2;3,1"/>'
                                    '<box label="ball" xtl="0" ytl="0" xbr="5" ybr="5" rotation="30"/>')
                    + image('<points label="ball" points="1,1"/>', name="b.png") + image("", name="c.png"))
    with pytest.warns(SkippedShapes) as caught:
        anns = cvat.read_file(path)
    assert [(a.name, len(a.boxes)) for a in anns] == [("a.png", 1), ("c.png", 0)]  # b.png: nothing importable
    [warning] = caught
    assert warning.message.counts == {"polygon": 1, "rotated box": 1, "points": 1}
    assert warning.message.left_out == ["b.png"] and "b.png" in str(warning.message)


def test_a_file_with_only_unsupported_shapes_is_refused(tmp_path):
    path = xml_file(tmp_path, image('<polygon label="a" points="1,1;2,2;3,1"/><polygon label="a" points="1,1;2,2;3,1"/>'
                                    '<skeleton label="s"><points label="1" points="1,1"/></skeleton>'))
    with pytest.raises(InputError, match=r"only unsupported shapes: 2 polygon, 1 skeleton"):
        cvat.read_file(path)


def test_project_export_names_repeated_per_subset_get_the_subset(tmp_path):
    box = '<box label="a" xtl="0" ytl="0" xbr="1" ybr="1"/>'
    path = xml_file(tmp_path, image(box, extra=' subset="Train"') + image(box, extra=' subset="Test"'))
    assert [a.name for a in cvat.read_file(path)] == ["Train/a.png", "Test/a.png"]
    with pytest.raises(InputError, match=r"image\[1\]: name 'a.png' repeats image\[0\]"):
        cvat.read_file(xml_file(tmp_path, image(box) + image(box)))


@pytest.mark.parametrize("body,message", [
    ('<track id="0" label="ball"><box frame="0" xtl="0" ytl="0" xbr="1" ybr="1"/></track>',
     "CVAT for video is not supported, export as CVAT for images 1.1"),
    (image('<box label="a" xtl="5" ytl="0" xbr="5" ybr="1"/>'), r"image\[0\] 'a.png' shape\[0\] <box>: box has non-positive size"),
    (image('<box label="a" ytl="0" xbr="5" ybr="1"/>'), r"shape\[0\] <box>: missing 'xtl'"),
    (image('<box xtl="0" ytl="0" xbr="5" ybr="1"/>'), r"shape\[0\] <box>: missing 'label'"),
    (image('<box label="a" xtl="zero" ytl="0" xbr="5" ybr="1"/>'), r"'xtl' must be a number, got 'zero'"),
    (image('<ellipse label="a" cx="5" cy="5" rx="0" ry="1"/>'), r"<ellipse>: ellipse has non-positive radius"),
    (image('<box label="a" xtl="0" ytl="0" xbr="5" ybr="1"><attribute name="score">high</attribute></box>'),
     "score attribute 'high' is not a number"),
    ('<image id="0" name="a.png" height="480"></image>', r"image\[0\] 'a.png': missing 'width'"),
    ('<image id="0" width="4" height="480"></image>', r"image\[0\]: missing 'name'"),
])
def test_bad_input_names_the_element(tmp_path, body, message):
    with pytest.raises(InputError, match=message):
        cvat.read_file(xml_file(tmp_path, body))


def test_malformed_xml_names_the_line(tmp_path):
    path = xml_file(tmp_path, '<image id="0" name="a.png" width="4" height="4">\n<box label="a" xtl="0"\n</image>\n')
    with pytest.raises(InputError, match=r"annotations\.xml: not well-formed XML at line 6, column 1: not well-formed"):
        cvat.read_file(path)


def test_other_xml_is_not_cvat(tmp_path):
    path = tmp_path / "label_config.xml"
    path.write_text('<View><Image name="image" value="$image"/></View>')
    with pytest.raises(InputError, match=r"root element is <View>, not CVAT's <annotations>"):
        cvat.read_file(path)


def test_nan_circle_counts_as_none():
    assert Box("ball", 0, 0, 1, 1, cx=math.nan, cy=math.nan, r=math.nan).circle is None
