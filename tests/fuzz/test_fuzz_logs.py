"""Fuzzing the log readers (B-Human .log, MCAP, video, image folders) from small valid files.

Every case goes through the public entry points a user's file takes: ``logs.detect`` picks the
reader by content, ``open`` walks the file, every image is fetched and decoded as extraction does.
The accepted outcomes are those of ``fuzz_harness.run_case``.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from fuzz_harness import SETTINGS, check_messages, cut_offsets, damaged, run_case
from google.protobuf.timestamp_pb2 import Timestamp
from hypothesis import given
from hypothesis import strategies as st

from pipeline import imaging, logs
from pipeline.imaging import FrameError
from pipeline.logs import bhuman as bh
from pipeline.logs import mcap
from pipeline.logs.base import ReadReport, decode


def _rgb(h: int, w: int, seed: int) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([x * 255 // w, y * 255 // h, np.full_like(x, 37 * seed % 256)], axis=2)
    return img.astype(np.uint8)


def consume(path: Path) -> str:
    """What extraction does with a log: detect, open, fetch and decode every image."""
    report = ReadReport()
    reader = logs.detect(path)
    _, images = reader.open(path, report)
    bad = 0
    for image in images:
        try:
            rgb = decode(image.encoding, image.fetch(), image.width, image.height, image.step)
        except FrameError as exc:  # extraction counts the frame as corrupt and goes on
            check_messages([str(exc)])
            bad += 1
            continue
        assert rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.dtype == np.uint8 and rgb.size > 0
    check_messages(report.problems + report.skipped)
    return "ok, frames skipped" if bad or report.skipped else "ok"


# --- B-Human ----------------------------------------------------------------------------------


def _bhuman_frames(raw: bool) -> list[bh.ThreadFrame]:
    frames = []
    for t in range(2):
        for camera, (h, w) in (("upper", (16, 16)), ("lower", (8, 16))):
            rgb = _rgb(h, w, t)
            msgs = [("idCameraInfo", bh.camera_info_payload(camera, w, h))]
            if raw:
                msgs.append(("idCameraImage", bh.camera_image_payload(imaging.rgb_to_yuyv(rgb), 100 + t,
                                                                        legacy_half_height=t == 1)))
            else:
                msgs.append(("idJPEGImage", bh.jpeg_image_payload(rgb, 100 + t)))
            frames.append(bh.ThreadFrame(camera.capitalize(), msgs))
        frames.append(bh.ThreadFrame("Motion", [("idJointSensorData", bytes(12))]))
    return frames


def _bhuman_layout(data: bytes) -> tuple[list[tuple[int, int]], int]:
    """(offset, width) of every size and count field of a log the writer made, and the offset of
    its message queue."""
    fields, pos, queue_at = [], 0, 0

    def string(p: int) -> int:
        fields.append((p, 4))
        return p + 4 + struct.unpack_from("<I", data, p)[0]

    while pos < len(data):
        tag = data[pos]
        pos += 1
        if tag == bh.TAG_SETTINGS:
            fields.append((pos, 4))  # version
            pos += 4
            pos = string(string(pos))
            fields.append((pos, 4))
            pos = string(string(pos + 4))
        elif tag == bh.TAG_MESSAGE_IDS:
            fields.append((pos, 1))
            n, pos = data[pos], pos + 1
            for _ in range(n):
                pos = string(pos)
        elif tag == bh.TAG_TYPE_INFO:
            for nested in (0, 1, 2):
                fields.append((pos, 4))
                n, pos = struct.unpack_from("<I", data, pos)[0] & 0x7FFFFFFF, pos + 4
                for _ in range(n):
                    if nested == 0:
                        pos = string(pos)
                        continue
                    pos = string(pos)
                    fields.append((pos, 4))
                    m, pos = struct.unpack_from("<I", data, pos)[0], pos + 4
                    for _ in range(m):
                        pos = string(string(pos)) if nested == 1 else string(pos)
        elif tag == bh.TAG_QUEUE:
            queue_at = pos - 1
            fields += [(pos, 4), (pos + 4, 4)]
            size_low = struct.unpack_from("<I", data, pos)[0]
            pos += 8
            end = len(data) if size_low == bh.UNKNOWN_SIZE else pos + size_low
            pos = _bhuman_messages(data, pos, end, fields)
        elif tag == bh.TAG_INDICES:
            fields += [(pos + 1, 4), (pos + 5, 4), (pos + 9, 4)]
            break
        elif tag == bh.TAG_COMPRESSED_QUEUE:
            queue_at = pos - 1
            while pos < len(data):
                fields.append((pos, 4))
                fields.append((pos + 4, 4))  # the snappy length varint
                pos += 4 + struct.unpack_from("<I", data, pos)[0]
        else:
            raise AssertionError(f"fixture walker lost at byte {pos - 1} (tag {tag})")
    return fields, queue_at


def _bhuman_messages(data: bytes, pos: int, end: int, fields: list) -> int:
    while pos < end:
        fields.append((pos, 4))
        header = struct.unpack_from("<I", data, pos)[0]
        size = header >> 8
        if size >= 12:  # image payloads start with width, height, stamp (and JPEG size)
            fields += [(pos + 4, 4), (pos + 8, 4), (pos + 12, 4), (pos + 16, 4)]
        pos += 4 + size
    return pos


@pytest.fixture(scope="module")
def bhuman_logs(tmp_path_factory) -> dict[str, tuple[bytes, list, int]]:
    root = tmp_path_factory.mktemp("bhuman")
    out = {}
    for queue in ("robot", "simrobot", "snappy"):
        for raw in (False, True):
            path = root / f"{queue}-{'raw' if raw else 'jpeg'}.log"
            settings = bh.Settings(location="Field", scenario="Game") if raw else None
            bh.write_log(path, _bhuman_frames(raw), settings=settings, queue=queue, frames_per_block=2)
            data = path.read_bytes()
            out[path.stem] = (data, *_bhuman_layout(data))
    return out


@pytest.mark.parametrize("name", ["robot-jpeg", "simrobot-raw", "snappy-jpeg"])
def test_bhuman_fixtures_are_valid(bhuman_logs, tmp_path, name):
    path = tmp_path / "x.log"
    path.write_bytes(bhuman_logs[name][0])
    assert run_case("bhuman (fixtures)", path, consume) == "ok"


@pytest.mark.parametrize("region", ["whole", "queue"])
@SETTINGS
@given(data=st.data())
def test_fuzz_bhuman(bhuman_logs, tmp_path, region, data):
    """Damage anywhere, or in the message queue only (past the header most damage ends in)."""
    name = data.draw(st.sampled_from(sorted(bhuman_logs)), label="fixture")
    valid, fields, queue_at = bhuman_logs[name]
    path = tmp_path / "fuzz.log"
    path.write_bytes(data.draw(damaged(valid, fields, start=queue_at if region == "queue" else 0), label="bytes"))
    run_case("bhuman" if region == "whole" else "bhuman (queue)", path, consume)


@pytest.mark.parametrize("name", ["robot-raw", "simrobot-jpeg", "snappy-raw"])
def test_bhuman_every_cut(bhuman_logs, tmp_path, name):
    valid, _, _ = bhuman_logs[name]
    path = tmp_path / "cut.log"
    for size in cut_offsets(len(valid), most=250):
        path.write_bytes(valid[:size])
        run_case("bhuman (every cut)", path, consume)


@pytest.mark.parametrize("name", ["robot-jpeg", "simrobot-raw", "snappy-jpeg"])
def test_bhuman_every_size_field_huge(bhuman_logs, tmp_path, name):
    valid, fields, _ = bhuman_logs[name]
    overwrite_size_fields(valid, fields, (0xFFFFFFFF, 0x7FFFFFFF, 0x00FFFFFF, len(valid)), tmp_path / "huge.log",
                          "bhuman (size fields)")


def overwrite_size_fields(valid: bytes, fields, values, path: Path, reader: str) -> None:
    """Each (offset, width) size / count field of ``valid`` set to each of ``values`` (little
    endian, truncated to the field's width), one case each."""
    for at, width in fields:
        for value in values:
            out = bytearray(valid)
            out[at : at + width] = (value & ((1 << 8 * width) - 1)).to_bytes(width, "little")
            path.write_bytes(bytes(out))
            run_case(reader, path, consume)


# --- MCAP -------------------------------------------------------------------------------------

_MCAP_VARIANTS = {
    "foxglove-compressed-protobuf-zstd": dict(schema="foxglove_compressed", compression="zstd"),
    "foxglove-raw-json-none": dict(schema="foxglove_raw", encoding="json", compression="none"),
    "foxglove-raw-protobuf-lz4": dict(schema="foxglove_raw", compression="lz4"),
    "ros2-image-none": dict(schema="ros2_image", compression="none"),
    "ros2-compressed-lz4": dict(schema="ros2_compressed", compression="lz4"),
}


def _mcap_fields(data: bytes) -> list[tuple[int, int]]:
    """(offset, width) of record lengths, chunk sizes, string / map lengths and summary offsets."""
    fields = []

    def records(pos: int, end: int) -> None:
        while pos + 9 <= end:
            opcode, length = struct.unpack_from("<BQ", data, pos)
            fields.append((pos + 1, 8))
            body = pos + 9
            if opcode == 0x06:  # chunk: start, end, uncompressed size, crc, compression, records length
                fields.extend([(body + 16, 8), (body + 24, 4), (body + 28, 4)])
                name_len = struct.unpack_from("<I", data, body + 28)[0]
                at = body + 32 + name_len
                fields.append((at, 8))
                if data[body + 32 : at] == b"":
                    records(at + 8, at + 8 + struct.unpack_from("<Q", data, at)[0])
            elif opcode == 0x03:  # schema: id, name, encoding, data (u32 lengths)
                fields.extend([(body, 2), (body + 2, 4)])
            elif opcode == 0x04:  # channel: id, schema id, topic length
                fields.extend([(body, 2), (body + 2, 2), (body + 4, 4)])
            elif opcode == 0x05:  # message: channel id, sequence, times
                fields.extend([(body, 2), (body + 6, 8)])
            elif opcode == 0x08:  # chunk index: times, chunk start offset, chunk length, offsets map length
                fields.extend([(body + 16, 8), (body + 24, 8), (body + 32, 4)])
            elif opcode == 0x0B:  # statistics: counts, then the channel message counts map
                fields.extend([(body, 8), (body + 8, 2), (body + 10, 4), (body + 30, 8), (body + 46, 4)])
            elif opcode == 0x0D:  # metadata index: offset, length
                fields.extend([(body, 8), (body + 8, 8)])
            elif opcode == 0x0E:  # summary offset: group start, group length
                fields.extend([(body + 1, 8), (body + 9, 8)])
            elif opcode == 0x02:  # footer: summary start, summary offset start
                fields.extend([(body, 8), (body + 8, 8)])
            pos = body + length

    records(len(mcap.MAGIC), len(data) - len(mcap.MAGIC))
    return fields


@pytest.fixture(scope="module")
def mcap_logs(tmp_path_factory) -> dict[str, tuple[bytes, list]]:
    root = tmp_path_factory.mktemp("mcap")
    out = {}
    for name, kwargs in _MCAP_VARIANTS.items():
        path = root / f"{name}.mcap"
        images = [mcap.McapImage(camera, i + 1, rgb=_rgb(8, 8, i), raw_encoding="yuyv" if i % 2 else "rgb8")
                  for i, camera in enumerate(["upper", "lower"] * 2)]
        mcap.write_mcap(path, images, metadata={"condition": "lab"}, chunk_size=400, **kwargs)
        data = path.read_bytes()
        out[name] = (data, _mcap_fields(data))
    return out


def test_mcap_fixtures_are_valid(mcap_logs, tmp_path):
    for name, (data, _) in mcap_logs.items():
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(data)
        assert run_case("mcap (fixtures)", path, consume) == "ok"


@SETTINGS
@given(data=st.data())
def test_fuzz_mcap(mcap_logs, tmp_path, data):
    name = data.draw(st.sampled_from(sorted(mcap_logs)), label="fixture")
    valid, fields = mcap_logs[name]
    path = tmp_path / "fuzz.mcap"
    path.write_bytes(data.draw(damaged(valid, fields), label="bytes"))
    run_case("mcap", path, consume)


@pytest.mark.parametrize("name", ["foxglove-compressed-protobuf-zstd", "ros2-image-none"])
def test_mcap_every_cut(mcap_logs, tmp_path, name):
    valid, _ = mcap_logs[name]
    path = tmp_path / "cut.mcap"
    for size in cut_offsets(len(valid), every_below=128, most=300):
        path.write_bytes(valid[:size])
        run_case("mcap (every cut)", path, consume)


@pytest.mark.parametrize("name", ["foxglove-raw-json-none", "ros2-image-none", "foxglove-compressed-protobuf-zstd"])
def test_mcap_every_size_field_huge(mcap_logs, tmp_path, name):
    valid, fields = mcap_logs[name]
    overwrite_size_fields(valid, fields, (0xFFFFFFFFFFFFFFFF, 0xFFFFFFFF, 0x7FFFFFFF, len(valid)),
                          tmp_path / "huge.mcap", "mcap (size fields)")


_U32 = st.one_of(st.integers(0, 64), st.sampled_from([0x7FFFFFFF, 0x80000000, 0xFFFFFFFF, 1 << 20, 1 << 16]),
                 st.integers(0, 0xFFFFFFFF))


@SETTINGS
@given(data=st.data())
def test_fuzz_mcap_image_message_fields(tmp_path, data):
    """Well-formed files whose image messages carry impossible sizes, steps, encodings or data."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from mcap_protobuf.writer import Writer as ProtobufWriter
    from mcap_ros2.writer import Writer as Ros2Writer

    path = tmp_path / "fields.mcap"
    if data.draw(st.booleans(), label="consistent"):
        # A readable image (rows padded to the step, the last row's padding maybe left out),
        # then perhaps one field made huge.
        encoding = data.draw(st.sampled_from(sorted(mcap._BYTES_PER_PIXEL)), label="encoding")
        bpp = mcap._BYTES_PER_PIXEL[encoding]
        width, height = 2 * data.draw(st.integers(1, 4), label="pairs"), data.draw(st.integers(1, 6), label="height")
        step = width * bpp + data.draw(st.integers(0, 5), label="padding")
        size = step * height - data.draw(st.integers(0, step - width * bpp), label="last row short by")
        payload = bytes(range(256)) * (size // 256) + bytes(range(size % 256))
        huge = data.draw(st.sampled_from([None, "width", "height", "step"]), label="huge field")
        if huge:
            value = data.draw(st.sampled_from([0x7FFFFFFF, 0xFFFFFFFF, 1 << 20]), label="huge value")
            width, height, step = (value if huge == k else v for k, v in
                                   (("width", width), ("height", height), ("step", step)))
    else:
        width, height = data.draw(_U32, label="width"), data.draw(_U32, label="height")
        step = data.draw(_U32, label="step")
        encoding = data.draw(st.sampled_from(sorted(imaging.RAW_ENCODINGS) + ["16UC1", "", "jpeg"]), label="encoding")
        payload = bytes(data.draw(st.integers(0, 3000), label="data length"))
    family = data.draw(st.sampled_from(["protobuf", "ros2", "json"]), label="family")
    with open(path, "wb") as f:
        if family == "protobuf":
            writer = ProtobufWriter(f)
            msg = RawImage(timestamp=Timestamp(seconds=1), frame_id="upper", width=width, height=height,
                           encoding=encoding, step=step, data=payload)
            writer.write_message("/camera/upper/image", msg, log_time=1, publish_time=1)
        elif family == "ros2":
            writer = Ros2Writer(f)
            schema = writer.register_msgdef(*mcap._ROS2_DEFINITIONS["ros2_image"])
            writer.write_message("/camera/upper/image", schema, {
                "header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "upper"}, "height": height,
                "width": width, "encoding": encoding, "is_bigendian": 0, "step": step, "data": payload}, log_time=1)
        else:
            import base64
            import json

            from mcap.writer import Writer as McapWriter

            writer = McapWriter(f)
            writer.start()
            schema_id = writer.register_schema("foxglove.RawImage", "jsonschema", b"{}")
            channel = writer.register_channel("/camera/upper/image", "json", schema_id)
            value = st.one_of(st.just(width), st.just(-1), st.just(1.5), st.just("8"), st.none(),
                              st.just(10**30), st.just(float("nan")))
            msg = {"timestamp": {"sec": data.draw(value), "nsec": 0}, "width": data.draw(value),
                   "height": data.draw(value), "step": data.draw(value), "encoding": encoding,
                   "data": data.draw(st.sampled_from([base64.b64encode(payload).decode(), "!!", 5]))}
            writer.add_message(channel, log_time=1, data=json.dumps(msg).encode(), publish_time=1)
        writer.finish()
    run_case("mcap (message fields)", path, consume)


# --- video and image folders ------------------------------------------------------------------


@pytest.fixture(scope="module")
def videos(tmp_path_factory) -> dict[str, bytes]:
    root = tmp_path_factory.mktemp("video")
    out = {}
    for container, fourcc in (("avi", "MJPG"), ("mp4", "mp4v")):
        path = root / f"v.{container}"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10.0, (32, 32))
        assert writer.isOpened()
        for i in range(4):
            writer.write(_rgb(32, 32, i)[:, :, ::-1].copy())
        writer.release()
        out[container] = path.read_bytes()
    return out


@SETTINGS
@given(data=st.data())
def test_fuzz_video(videos, tmp_path, data):
    container = data.draw(st.sampled_from(sorted(videos)), label="container")
    path = tmp_path / f"fuzz.{container}"
    path.write_bytes(data.draw(damaged(videos[container]), label="bytes"))
    run_case("video", path, consume)


def test_video_every_cut(videos, tmp_path):
    for container, valid in videos.items():
        path = tmp_path / f"cut.{container}"
        for size in cut_offsets(len(valid), every_below=64, most=150):
            path.write_bytes(valid[:size])
            run_case("video (every cut)", path, consume)


def _image_files() -> dict[str, bytes]:
    bgr = _rgb(12, 16, 3)[:, :, ::-1].copy()
    out = {}
    for ext in ("png", "jpg", "bmp", "webp", "tiff"):
        ok, buf = cv2.imencode(f".{ext}", bgr)
        assert ok
        out[ext] = buf.tobytes()
    return out


IMAGE_FILES = _image_files()
# Where the files keep width and height: PNG IHDR, BMP header, JPEG SOF0 (found below), WebP VP8.
_IMAGE_FIELDS = {"png": [(16, 4), (20, 4)], "bmp": [(2, 4), (18, 4), (22, 4), (34, 4)], "webp": [(4, 4), (16, 4)]}
_sof = IMAGE_FILES["jpg"].find(b"\xff\xc0")
_IMAGE_FIELDS["jpg"] = [(_sof + 2, 2), (_sof + 5, 2), (_sof + 7, 2)]


def _tiff_fields(data: bytes) -> list[tuple[int, int]]:
    """The IFD offset, and the values of ImageWidth (256) and ImageLength (257) in the first IFD."""
    assert data[:2] == b"II"
    ifd = struct.unpack_from("<I", data, 4)[0]
    fields = [(4, 4)]
    for k in range(struct.unpack_from("<H", data, ifd)[0]):
        entry = ifd + 2 + 12 * k
        tag, kind = struct.unpack_from("<HH", data, entry)
        if tag in (256, 257, 273, 279):  # width, length, strip offsets, strip byte counts
            fields.append((entry + 8, 2 if kind == 3 else 4))
    return fields


_IMAGE_FIELDS["tiff"] = _tiff_fields(IMAGE_FILES["tiff"])


def _folder_fields(ext: str) -> list[tuple[int, int]]:
    return _IMAGE_FIELDS[ext]


@pytest.mark.filterwarnings("ignore::UserWarning:PIL.TiffImagePlugin")  # Pillow on a damaged TIFF header
@SETTINGS
@given(data=st.data())
def test_fuzz_image_folder(tmp_path, data):
    ext = data.draw(st.sampled_from(sorted(IMAGE_FILES)), label="format")
    folder = tmp_path / "images"
    folder.mkdir(exist_ok=True)
    for old in folder.iterdir():
        old.unlink()
    (folder / "upper_000001.png").write_bytes(IMAGE_FILES["png"])
    (folder / f"upper_000002.{ext}").write_bytes(data.draw(damaged(IMAGE_FILES[ext], _folder_fields(ext)),
                                                           label="bytes"))
    run_case("image folder", folder, consume)


@pytest.mark.filterwarnings("ignore::UserWarning:PIL.TiffImagePlugin")
@pytest.mark.parametrize("ext", sorted(IMAGE_FILES))
def test_image_header_sizes_huge(tmp_path, ext):
    """Width and height fields claiming huge images, one at a time and all together: decoding
    must refuse, not allocate."""
    folder = tmp_path / "images"
    folder.mkdir()
    valid = IMAGE_FILES[ext]
    fields = _IMAGE_FIELDS[ext]
    for chosen in [[f] for f in fields] + [fields]:
        for value in (0xFFFFFFFF, 0x7FFFFFFF, 0xFFFF, 0x8000, 0x7FFF, 0x3FFF, 0x1000):
            out = bytearray(valid)
            for at, width in chosen:
                if ext == "jpg":
                    out[at : at + width] = (value & 0xFFFF).to_bytes(2, "big")
                elif ext == "png":
                    out[at : at + width] = (value & 0x7FFFFFFF).to_bytes(4, "big")
                else:
                    out[at : at + width] = (value & ((1 << 8 * width) - 1)).to_bytes(width, "little")
            if ext == "png":  # keep the IHDR checksum right, or libpng stops at it
                out[29:33] = zlib.crc32(bytes(out[12:29])).to_bytes(4, "big")
            (folder / f"a.{ext}").write_bytes(bytes(out))
            run_case("image folder (size fields)", folder, consume)
