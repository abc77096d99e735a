"""The reader bugs the fuzzing found, each as the smallest input that showed it.

Every case runs under the fuzz guards (time, address space, unchanged input) and checks the
clear error or the usable result that replaced the failure.
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from fuzz_harness import memory_limit, run_case
from test_fuzz_annotations import consume as consume_annotations
from test_fuzz_logs import _bhuman_frames, _rgb
from test_fuzz_logs import consume as consume_log

from pipeline import annotations, imaging
from pipeline.errors import InputError
from pipeline.imaging import FrameError
from pipeline.logs import bhuman as bh
from pipeline.logs.base import ReadReport


def _expect_input_error(path: Path, consume, match: str) -> None:
    with pytest.raises(InputError, match=match) as err:
        with memory_limit(384 << 20):
            consume(path)
    assert Path(path).resolve() in (err.value.path.resolve(), *err.value.path.resolve().parents)
    assert run_case("regressions", path, consume) == "InputError"


# --- logs and images --------------------------------------------------------------------------


def test_snappy_block_announcing_gigabytes_is_not_inflated(tmp_path):
    """Was: cramjam allocated the 4 GB the block's varint announced (the process aborted when
    that failed). Now: the block is refused before inflating and the log ends there."""
    path = tmp_path / "snappy.log"
    bh.write_log(path, _bhuman_frames(raw=False), queue="snappy", frames_per_block=2)
    data = bytearray(path.read_bytes())
    queue_at = _queue_offset(bytes(data))  # the queue tag, the u32 block size, then the snappy varint
    data[queue_at + 5 : queue_at + 10] = b"\xff\xff\xff\xff\x0f"
    path.write_bytes(bytes(data))
    report = ReadReport()
    with memory_limit(384 << 20):
        _, images = bh.READER.open(path, report)
        assert list(images) == []
    assert any("more than snappy can encode" in p for p in report.problems), report.problems
    assert run_case("regressions", path, consume_log) == "ok"


def _queue_offset(data: bytes) -> int:
    from test_fuzz_logs import _bhuman_layout

    return _bhuman_layout(data)[1]


def test_one_row_raw_image_with_a_huge_step_allocates_nothing(tmp_path):
    """Was: decode_raw padded the buffer to step * height bytes, 4 GB for step 2**32 - 1."""
    with memory_limit(384 << 20):
        rgb = imaging.decode_raw(bytes(range(6)), "rgb8", 2, 1, 0xFFFFFFFF)
    assert rgb.tolist() == [[[0, 1, 2], [3, 4, 5]]]


def _png_claiming(width: int, height: int) -> bytes:
    ok, buf = cv2.imencode(".png", np.zeros((12, 16, 3), np.uint8))
    data = bytearray(buf.tobytes())
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = zlib.crc32(bytes(data[12:29])).to_bytes(4, "big")
    return bytes(data)


def test_image_header_claiming_a_gigapixel_is_refused_before_decoding(tmp_path):
    """Was: a 92-byte PNG claiming 32767 x 32767 made OpenCV allocate 3.2 GB."""
    with memory_limit(384 << 20):
        for width, height in ((32767, 32767), (16383, 16383)):
            with pytest.raises(FrameError, match="claims|impossible size"):
                imaging.decode_compressed(_png_claiming(width, height))
    folder = tmp_path / "images"
    folder.mkdir()
    (folder / "a.png").write_bytes(_png_claiming(16383, 16383))
    assert run_case("regressions", folder, consume_log) == "ok, frames skipped"
    ok, jpeg = cv2.imencode(".jpg", _rgb(480, 640, 1))
    assert imaging.decode_compressed(jpeg.tobytes()).shape == (480, 640, 3)  # real frames still decode


def test_json_image_message_with_a_string_timestamp(tmp_path):
    """Was: ``"sec": "8"`` times 10**9 built a gigabyte string (MemoryError, hidden as a skip)."""
    from mcap.writer import Writer as McapWriter

    path = tmp_path / "stamp.mcap"
    with open(path, "wb") as f:
        writer = McapWriter(f)
        writer.start()
        schema_id = writer.register_schema("foxglove.RawImage", "jsonschema", b"{}")
        channel = writer.register_channel("/camera/upper/image", "json", schema_id)
        msg = {"timestamp": {"sec": "8", "nsec": 0}, "width": 2, "height": 1, "encoding": "rgb8", "data": "AAECAwQF"}
        writer.add_message(channel, log_time=1, data=json.dumps(msg).encode(), publish_time=1)
        writer.finish()
    from pipeline.logs import mcap

    report = ReadReport()
    with memory_limit(384 << 20):
        _, images = mcap.READER.open(path, report)
        assert list(images) == []
    assert "timestamp sec and nsec must be integers" in report.skipped[0]


# --- annotations ------------------------------------------------------------------------------


def _coco(tmp_path: Path, **changes) -> Path:
    doc = {"images": [{"id": 1, "file_name": "a.png", "width": 640, "height": 480}],
           "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "bbox": [1, 2, 3, 4]}],
           "categories": [{"id": 1, "name": "ball"}]}
    for key, value in changes.items():
        if key in ("width", "height", "file_name"):
            doc["images"][0][key] = value
        elif key in ("bbox", "score", "circle"):
            doc["annotations"][0][key] = value
        else:
            doc[key] = value
    path = tmp_path / "instances.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("changes, match", [
    ({"width": float("inf")}, "'width' must be a positive whole number"),  # was OverflowError
    ({"height": 0}, "'height' must be a positive whole number"),  # was an image of height 0
    ({"width": -640}, "'width' must be a positive whole number"),
    ({"bbox": [float("nan"), 1, 2, 3]}, "bbox must be"),  # was a NaN box
    ({"bbox": [1, 1, 10**400, 3]}, "bbox must be"),  # was OverflowError
    ({"bbox": [1e30, 1, 20, 3]}, "impossible size"),  # was a box of width 0 (1e30 + 20 == 1e30)
    ({"score": float("nan")}, "score must be a finite number"),
    ({"circle": [float("nan"), 1, 2]}, "circle must be"),
    ({"categories": 5}, "'categories' must be a list"),  # was TypeError
    ({"annotations": {"a": 1}}, "'annotations' must be a list"),  # was AttributeError
    ({"file_name": ""}, "'file_name' must be a non-empty string"),
    ({"categories": [{"id": 1}]}, "'name' must be a non-empty string"),  # was the label "None"
])
def test_coco_bogus_values(tmp_path, changes, match):
    _expect_input_error(_coco(tmp_path, **changes), consume_annotations, match)


def test_coco_repeated_image_id(tmp_path):
    path = _coco(tmp_path)
    doc = json.loads(path.read_text())
    doc["images"].append({"id": 1, "file_name": "b.png", "width": 640, "height": 480})
    path.write_text(json.dumps(doc))
    _expect_input_error(path, consume_annotations, r"images\[1\]: id 1 repeats images\[0\]")


@pytest.mark.parametrize("text, match", [
    ('{"images": [], "x": ' + "9" * 5000 + "}", "not valid JSON.*digits"),  # was ValueError
    ("[" * 100_000 + "]" * 100_000, "nested too deeply"),  # was RecursionError
    (b'{"images": []}\xff'.decode("latin-1"), "not UTF-8|not valid JSON"),
], ids=["5000-digit-number", "nested-100000-deep", "not-utf8"])
def test_json_that_python_cannot_load(tmp_path, text, match):
    path = tmp_path / "export.json"
    path.write_text(text, encoding="latin-1")
    _expect_input_error(path, consume_annotations, match)


def _ls(tmp_path: Path, *regions) -> Path:
    path = tmp_path / "tasks.json"
    path.write_text(json.dumps([{"data": {"image": "a.png"}, "annotations": [
        {"id": 1, "result": list(regions), "was_cancelled": False, "updated_at": "2024"}]}]))
    return path


def _region(kind="rectanglelabels", **extra):
    value = {"x": 10, "y": 10, "width": 5, "height": 5, "radiusX": 5, "radiusY": 5, kind: ["ball"]}
    region = {"type": kind, "original_width": 200, "original_height": 100, "value": value}
    for key, v in extra.items():
        (value if key in value or key == "rotation" else region)[key] = v
    return region


@pytest.mark.parametrize("regions, match", [
    ([_region(original_width=float("nan"))], "original_width must be a positive number"),  # was ValueError
    ([_region(original_width=float("inf"))], "original_width must be a positive number"),  # was OverflowError
    ([_region(original_height=0.5)], "original_height must be a positive number"),  # was height 0
    ([_region(), _region("ellipselabels", original_height=-1e9)], "original_height must be a positive"),  # was r < 0
    ([_region(x=10**400)], "value needs numbers"),  # was OverflowError in math.isfinite
    ([_region(rotation=float("inf"))], "rotation must be a number"),
    ([_region(score=float("nan"))], "score must be a finite number"),
    ([_region(rectanglelabels=[""])], "must list the label"),
])
def test_label_studio_bogus_values(tmp_path, regions, match):
    _expect_input_error(_ls(tmp_path, *regions), consume_annotations, match)


def test_label_studio_huge_annotation_id(tmp_path):
    """Was: OverflowError converting the id to a float to pick the latest annotation."""
    path = tmp_path / "tasks.json"
    path.write_text(json.dumps([{"data": {"image": "a.png"}, "annotations": [
        {"id": 10**400, "result": [_region()], "updated_at": "2024"},
        {"id": 2, "result": [], "updated_at": "2024"}]}]))
    assert run_case("regressions", path, consume_annotations) == "ok"


@pytest.mark.parametrize("declaration", ['encoding="no-such-codec"', 'encoding="utf-32"'])
def test_cvat_xml_in_an_encoding_expat_cannot_read(tmp_path, declaration):
    """Was: LookupError / ValueError from ElementTree."""
    path = tmp_path / "annotations.xml"
    path.write_text(f'<?xml version="1.0" {declaration}?><annotations/>')
    _expect_input_error(path, consume_annotations, "encoding that cannot be read")


def test_cvat_nan_score(tmp_path):
    path = tmp_path / "annotations.xml"
    path.write_text('<annotations><image name="a.png" width="6" height="4"><box label="ball" xtl="0" ytl="0" '
                    'xbr="2" ybr="2"><attribute name="score">nan</attribute></box></image></annotations>')
    _expect_input_error(path, consume_annotations, "score attribute 'nan' is not a number")


def _yolo(tmp_path: Path, yaml_text: str | None = "names: [ball]\n", label: bytes = b"0 0.5 0.5 0.1 0.1\n") -> Path:
    folder = tmp_path / "yolo"
    (folder / "labels").mkdir(parents=True)
    if yaml_text is not None:
        (folder / "data.yaml").write_text(yaml_text)
    (folder / "labels" / "a.txt").write_bytes(label)
    return folder


_BOMB = "".join(f"{c}: &{c} [{', '.join([f'*{p}'] * 10)}]\n" for p, c in zip("abcdefg", "bcdefgh"))


@pytest.mark.parametrize("yaml_text, label, match", [
    ("names: [ball]\n", b"0 0.5 0.5 0.1 0.1 \xff\n", "not UTF-8"),  # was UnicodeDecodeError
    ("names: [b\xe4ll]\n".encode("latin-1").decode("latin-1"), b"0 0.5 0.5 0.1 0.1\n", "not UTF-8"),
    ("a: &a [x, x, x, x, x, x, x, x, x, x]\n" + _BOMB + "names: [*h, *h]\n", b"", "must be a class name"),
    ("names: {null: ball}\n", b"", "names keys must be class ids"),  # was TypeError
    ("names: {.inf: ball}\n", b"", "names keys must be class ids"),  # was OverflowError
    ("names: " + "[" * 3000 + "]" * 3000 + "\n", b"", "nested too deeply|must be a class name"),
    ("names: [ball]\n", b"0 0.5 0.5 0.1 0.1 nan\n", "numbers must be finite"),  # was a NaN score
    ("names: [ball]\n", b"0 0.1 0.1 nan 0.2 0.3 0.3\n", "numbers must be finite"),  # NaN dropped by min()
], ids=["label-not-utf8", "yaml-not-utf8", "yaml-alias-bomb", "null-key", "inf-key", "yaml-nested-3000-deep",
        "nan-confidence", "nan-in-polygon"])
def test_yolo_bogus_files(tmp_path, yaml_text, label, match):
    folder = _yolo(tmp_path, None, label)
    (folder / "data.yaml").write_bytes(yaml_text.encode("latin-1") if "\xe4" in yaml_text else yaml_text.encode())
    _expect_input_error(folder, consume_annotations, match)


def test_yolo_classes_txt_not_utf8(tmp_path):
    folder = _yolo(tmp_path, None)
    (folder / "classes.txt").write_bytes(b"b\xe4ll\n")
    _expect_input_error(folder, consume_annotations, "not UTF-8")
    assert annotations.detect(folder) == "yolo"
