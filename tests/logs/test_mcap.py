"""MCAP reader and writers: exact pixel round trips for every schema and encoding, cameras and
timestamps, metadata, files cut short or damaged, the input left untouched, and the precise error
for each of the real MCAP files in ../shared. Fixtures are written at test time."""

from __future__ import annotations

import gc
import hashlib
import json
import weakref
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
from mcap_ros2.decoder import DecoderFactory as Ros2Decoders
from mcap_ros2.writer import Writer as Ros2Writer

from pipeline import imaging
from pipeline.errors import InputError
from pipeline.logs import mcap
from pipeline.logs.base import ReadReport, decode
from pipeline.logs.mcap import READER, McapImage, write_mcap

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
REAL = SHARED / "data" / "formats" / "mcap"

# (schema, encoding) pairs the writer supports; encoding None is the schema's default.
FORMATS = [
    ("foxglove_compressed", "protobuf"),
    ("foxglove_compressed", "json"),
    ("foxglove_raw", "protobuf"),
    ("foxglove_raw", "json"),
    ("ros2_image", None),
    ("ros2_compressed", None),
]
RAW_FORMATS = [f for f in FORMATS if f[0] in ("foxglove_raw", "ros2_image")]
COMPRESSED_FORMATS = [f for f in FORMATS if f not in RAW_FORMATS]
RAW_ENCODINGS = ["yuyv", "yuv422_yuy2", "uyvy", "yuv422", "rgb8", "bgr8", "mono8"]
W, H = 32, 24


def _noise(seed: int, height: int = H, width: int = W) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


def _smooth(seed: int) -> np.ndarray:
    """A gradient JPEG keeps closely (noise would not)."""
    y, x = np.mgrid[0:H, 0:W]
    img = np.stack([x * 255 // W, y * 255 // H, np.full_like(x, 40 * seed % 256)], axis=2)
    return img.astype(np.uint8)


def _read(path: Path) -> tuple[list, ReadReport, object]:
    report = ReadReport()
    info, images = READER.open(path, report)
    return list(images), report, info


def _rgb(image) -> np.ndarray:
    return decode(image.encoding, image.fetch(), image.width, image.height, image.step)


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --- detection ------------------------------------------------------------------------------


def test_sniff_by_content_including_damaged_magic():
    assert READER.sniff(Path("x.bin"), mcap.MAGIC + b"\x01")
    assert READER.sniff(Path("x.mcap"), b"\x89MCAP0\n\x01")  # so open() can explain the damage
    assert not READER.sniff(Path("x.mcap"), b"\x89PNG\r\n\x1a\n")
    assert not READER.sniff(Path("x.mcap"), b"")


def test_registry_detects_mcap_by_content_whatever_the_name(tmp_path):
    try:
        from pipeline.logs import detect
    except ImportError as exc:  # the other readers are written at the same time
        pytest.skip(f"registry not importable yet: {exc}")
    path = tmp_path / "log.mcap"
    write_mcap(path, [McapImage("upper", 1, rgb=_smooth(0))])
    renamed = tmp_path / "log.bin"
    renamed.write_bytes(path.read_bytes())
    try:
        found = [detect(path), detect(renamed)]
    except ImportError as exc:
        pytest.skip(f"a built-in reader does not import yet: {exc}")
    assert found == [READER, READER]


# --- round trips ----------------------------------------------------------------------------


@pytest.mark.parametrize("schema,encoding", RAW_FORMATS)
@pytest.mark.parametrize("raw_encoding", RAW_ENCODINGS)
def test_raw_pixels_round_trip_exactly(tmp_path, schema, encoding, raw_encoding):
    path = tmp_path / "raw.mcap"
    originals = [_noise(i) for i in range(3)]
    images = [McapImage("upper", 10 + i, rgb=rgb, raw_encoding=raw_encoding) for i, rgb in enumerate(originals)]
    write_mcap(path, images, schema=schema, encoding=encoding)
    images, report, _ = _read(path)
    assert len(images) == 3 and report == ReadReport()
    for image, rgb in zip(images, originals):
        assert (image.encoding, image.width, image.height) == (raw_encoding, W, H)
        assert image.step == W * {"rgb8": 3, "bgr8": 3, "mono8": 1}.get(raw_encoding, 2)
        payload = image.fetch()
        assert payload == mcap._rgb_to_raw(rgb, raw_encoding)  # the bytes written
        expected = imaging.decode_raw(payload, raw_encoding, W, H, image.step)
        assert np.array_equal(_rgb(image), expected)
        if raw_encoding in ("rgb8", "bgr8"):
            assert np.array_equal(_rgb(image), rgb)


@pytest.mark.parametrize("schema,encoding", RAW_FORMATS)
def test_raw_bytes_are_written_as_given(tmp_path, schema, encoding):
    path = tmp_path / "raw.mcap"
    yuyv = bytes(range(256)) * (W * 2 * H // 256)
    write_mcap(path, [McapImage("lower", 5, raw=yuyv, raw_encoding="yuv422_yuy2", width=W, height=H)],
               schema=schema, encoding=encoding)
    [image], _, _ = _read(path)
    assert image.fetch() == yuyv and (image.encoding, image.step) == ("yuv422_yuy2", 2 * W)


@pytest.mark.parametrize("schema,encoding", COMPRESSED_FORMATS)
@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_compressed_images_round_trip(tmp_path, schema, encoding, compression):
    path = tmp_path / "jpeg.mcap"
    originals = [_smooth(i) for i in range(4)]
    write_mcap(path, [McapImage("lower", 100 + i, rgb=rgb, quality=95) for i, rgb in enumerate(originals)],
               schema=schema, encoding=encoding, compression=compression)
    images, report, _ = _read(path)
    assert [i.encoding for i in images] == ["compressed"] * 4 and report == ReadReport()
    for image, rgb in zip(images, originals):
        assert np.abs(_rgb(image).astype(int) - rgb).mean() < 3


@pytest.mark.parametrize("schema,encoding", COMPRESSED_FORMATS)
def test_png_is_lossless_and_ready_bytes_are_kept(tmp_path, schema, encoding):
    path = tmp_path / "png.mcap"
    noise = _noise(7)
    ready = imaging.encode_compressed(_smooth(1), "webp")
    images = [McapImage("upper", 1, rgb=noise, format="png"), McapImage("upper", 2, compressed=ready, format="webp")]
    write_mcap(path, images, schema=schema, encoding=encoding)
    png, webp = _read(path)[0]
    assert np.array_equal(_rgb(png), noise)
    assert webp.fetch() == ready


# --- cameras, timestamps, order, metadata ---------------------------------------------------


@pytest.mark.parametrize(
    "topic,frame_id,camera",
    [
        ("/camera/upper/image", "", "upper"),
        ("/nao/CameraTop", "", "upper"),
        ("/image", "top_camera", "upper"),
        ("/camera/lower/image", "", "lower"),
        ("/image", "CameraBottom", "lower"),
        ("/cam_bot/image_raw", "", "lower"),
        ("/camera/upper/image", "lower_camera", "upper"),  # the topic is asked first
        ("/robot/topic", "optical_frame", "/robot/topic"),  # "robot", "topic" are no camera names
    ],
)
def test_camera_from_topic_or_frame_id(tmp_path, topic, frame_id, camera):
    path = tmp_path / "cam.mcap"
    write_mcap(path, [McapImage("x", 1, rgb=_smooth(0), topic=topic, frame_id=frame_id)])
    assert _read(path)[0][0].camera == camera


@pytest.mark.parametrize("schema,encoding", FORMATS)
def test_message_stamp_else_log_time(tmp_path, schema, encoding):
    path = tmp_path / "stamps.mcap"
    write_mcap(path, [McapImage("upper", 1_700_000_000_123_456_789, rgb=_smooth(0), log_time_ns=5),
                      McapImage("upper", 0, rgb=_smooth(1), log_time_ns=1_700_000_001_000_000_000)],
               schema=schema, encoding=encoding)
    assert [i.timestamp_ns for i in _read(path)[0]] == [1_700_000_000_123_456_789, 1_700_000_001_000_000_000]


def test_images_come_in_log_time_order_across_chunks(tmp_path):
    path = tmp_path / "order.mcap"
    log_times = list(np.random.default_rng(3).permutation(60) * 1000 + 1)
    write_mcap(path, (McapImage("upper" if t % 2 else "lower", int(t), compressed=b"\xff\xd8" + bytes(300))
                      for t in log_times), chunk_size=2000)
    assert [i.timestamp_ns for i in _read(path)[0]] == sorted(log_times)


@pytest.mark.parametrize(
    "metadata,condition",
    [
        ({"condition": "gym", "environment": "indoor"}, "gym"),
        ({"environment": "outdoor", "robot": "Nao05"}, "outdoor"),
        ({"scenario": "penalty"}, "penalty"),
        ({"robot": "Nao05"}, None),
        (None, None),
    ],
)
def test_condition_from_metadata(tmp_path, metadata, condition):
    path = tmp_path / "meta.mcap"
    write_mcap(path, [McapImage("upper", 1, rgb=_smooth(0))], metadata=metadata)
    assert _read(path)[2].condition == condition


def test_source_info_lists_image_channels(tmp_path):
    path = tmp_path / "two.mcap"
    write_mcap(path, [McapImage(c, t, rgb=_smooth(0)) for t, c in enumerate(["upper", "lower", "upper"], 1)],
               schema="ros2_compressed")
    info = _read(path)[2]
    assert info.format == "mcap"
    assert info.extra["channels"] == [
        {"topic": "/camera/upper/image/compressed", "schema": "sensor_msgs/msg/CompressedImage",
         "message_encoding": "cdr", "messages": 2},
        {"topic": "/camera/lower/image/compressed", "schema": "sensor_msgs/msg/CompressedImage",
         "message_encoding": "cdr", "messages": 1},
    ]


def test_ros2_schema_names_without_msg_and_unchunked_files(tmp_path):
    """Old-style "sensor_msgs/CompressedImage" names; messages outside chunks (a scan finds them)."""
    chunked = tmp_path / "chunked.mcap"
    write_mcap(chunked, [McapImage("x", t * 10**9, rgb=_smooth(t), topic="/image", frame_id="CameraTop", log_time_ns=t)
                         for t in (3, 1, 2)], schema="ros2_compressed")
    path = tmp_path / "old.mcap"
    with open(chunked, "rb") as src, open(path, "wb") as f:
        writer = McapWriter(f, use_chunking=False)
        writer.start(profile="ros2", library="test")
        for schema, channel, message in make_reader(src).iter_messages(log_time_order=False):
            schema_id = writer.register_schema("sensor_msgs/CompressedImage", schema.encoding, schema.data)
            channel_id = writer.register_channel(channel.topic, channel.message_encoding, schema_id)
            writer.add_message(channel_id, log_time=message.log_time, data=message.data, publish_time=0)
        writer.finish()
    images, report, info = _read(path)
    assert [(i.camera, i.timestamp_ns) for i in images] == [("upper", t * 10**9) for t in (1, 2, 3)]
    assert report == ReadReport() and info.extra["channels"][0]["schema"] == "sensor_msgs/CompressedImage"


# --- writer ---------------------------------------------------------------------------------


@pytest.mark.parametrize("schema,encoding", FORMATS)
def test_standard_mcap_tools_read_what_we_write(tmp_path, schema, encoding):
    path = tmp_path / "std.mcap"
    write_mcap(path, [McapImage("upper", 7, rgb=_smooth(0), raw_encoding="yuyv")], schema=schema, encoding=encoding,
               metadata={"condition": "lab"})
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[ProtobufDecoders(), Ros2Decoders()])
        if encoding == "json":
            [(schema_record, _, message)] = list(reader.iter_messages())
            assert json.loads(schema_record.data)["title"] == schema_record.name
            decoded = json.loads(message.data)
            assert decoded["timestamp"] == {"sec": 0, "nsec": 7}
        else:
            [(_, channel, _, decoded)] = list(reader.iter_decoded_messages())
            assert channel.topic.startswith("/camera/upper/image")
        assert [m.metadata for m in reader.iter_metadata()] == [{"condition": "lab"}]


def test_writer_streams_images(tmp_path):
    """Images are written as they come: the writer keeps no reference to earlier ones."""
    refs = []

    def images():
        for i in range(6):
            rgb = _noise(i)
            refs.append(weakref.ref(rgb))
            yield McapImage("upper", i + 1, rgb=rgb, raw_encoding="rgb8")
            del rgb
            gc.collect()
            assert all(r() is None for r in refs[:-1])

    write_mcap(tmp_path / "stream.mcap", images(), schema="foxglove_raw")


def test_writer_is_atomic(tmp_path):
    path = tmp_path / "log.mcap"
    write_mcap(path, [McapImage("upper", 1, rgb=_smooth(0))])
    before = _sha(path)
    with pytest.raises(ValueError, match="neither rgb nor"):
        write_mcap(path, [McapImage("upper", 1, rgb=_smooth(0)), McapImage("upper", 2)])
    assert _sha(path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.mcap"]


def test_writer_rejects_bad_arguments(tmp_path):
    one = [McapImage("upper", 1, rgb=_smooth(0))]
    with pytest.raises(ValueError, match="unknown MCAP image schema"):
        write_mcap(tmp_path / "a.mcap", one, schema="png")
    with pytest.raises(ValueError, match="cdr"):
        write_mcap(tmp_path / "a.mcap", one, schema="ros2_image", encoding="json")
    with pytest.raises(ValueError, match="raw encoding"):
        rgb16 = McapImage("upper", 1, rgb=_smooth(0), raw_encoding="rgb16")
        write_mcap(tmp_path / "a.mcap", [rgb16], schema="foxglove_raw")
    assert not list(tmp_path.iterdir())


# --- damaged and unusual files --------------------------------------------------------------


def _cut(path: Path, size: int, out: Path) -> Path:
    out.write_bytes(path.read_bytes()[:size])
    return out


def test_cut_file_keeps_every_complete_message_before_the_cut(tmp_path):
    path = tmp_path / "full.mcap"
    payloads = [imaging.encode_compressed(_noise(i), "png") for i in range(8)]
    write_mcap(path, [McapImage("upper", i + 1, compressed=p, format="png") for i, p in enumerate(payloads)],
               compression="none", metadata={"condition": "field"})
    data = path.read_bytes()
    for k in (1, 4, 7):
        cut_at = data.index(payloads[k]) + len(payloads[k]) // 2  # inside message k
        images, report, info = _read(_cut(path, cut_at, tmp_path / "cut.mcap"))
        assert [i.fetch() for i in images] == payloads[:k]
        assert info.condition == "field"  # metadata is written first, so a cut file keeps it
        assert report.truncated and report.dropped_bytes > 0
        assert any(f"file ends at byte {cut_at}" in p and "cut off" in p and f"kept the {k} " in p
                   for p in report.problems)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
@pytest.mark.parametrize("chunk_size", [20_000, 1 << 20])  # 5 chunks; one chunk cut in its middle
def test_cut_compressed_chunks_give_a_prefix(tmp_path, compression, chunk_size):
    path = tmp_path / "full.mcap"
    payloads = [imaging.encode_compressed(_noise(i, 48, 64), "png") for i in range(40)]  # 9 kB each
    write_mcap(path, [McapImage("lower", i + 1, compressed=p, format="png") for i, p in enumerate(payloads)],
               compression=compression, chunk_size=chunk_size)
    size = path.stat().st_size
    kept = []
    for cut_at in range(3 * size // 10, size, size // 10):
        images, report, _ = _read(_cut(path, cut_at, tmp_path / "cut.mcap"))
        assert [i.fetch() for i in images] == payloads[: len(images)] and report.truncated
        kept.append(len(images))
    assert kept == sorted(kept) and 0 < kept[0] < kept[-1] <= 40


def test_cut_before_any_image_is_an_input_error(tmp_path):
    path = tmp_path / "full.mcap"
    write_mcap(path, [McapImage("upper", 1, rgb=_smooth(0))], compression="none")
    for size in (5, 8, 30):
        with pytest.raises(InputError, match="cut off") as err:
            READER.open(_cut(path, size, tmp_path / "cut.mcap"), ReadReport())
        assert err.value.path == tmp_path / "cut.mcap"


@pytest.fixture(scope="module")
def small_log(tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("mcap") / "small.mcap"
    images = [McapImage(c, i + 1, rgb=_noise(i), raw_encoding="yuyv") for i, c in enumerate(["upper", "lower"] * 3)]
    write_mcap(path, images, schema="foxglove_raw", metadata={"condition": "lab"}, chunk_size=3000)
    return path.read_bytes()


def _read_all_or_input_error(path: Path) -> None:
    try:
        images, _, _ = _read(path)
    except InputError:
        return
    for image in images:
        try:
            _rgb(image)
        except imaging.FrameError:
            pass


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_damaged_files_give_input_errors_or_skips_never_tracebacks(tmp_path, small_log, data):
    damaged = bytearray(small_log)
    if data.draw(st.booleans(), label="truncate"):
        damaged = damaged[: data.draw(st.integers(0, len(damaged) - 1), label="size")]
    for _ in range(data.draw(st.integers(0, 4), label="flips")):
        if damaged:
            damaged[data.draw(st.integers(0, len(damaged) - 1), label="at")] = data.draw(st.integers(0, 255))
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(damaged))
    _read_all_or_input_error(path)


def test_every_cut_of_a_small_file(tmp_path, small_log):
    path = tmp_path / "cut.mcap"
    for size in range(0, len(small_log), 7):
        path.write_bytes(small_log[:size])
        _read_all_or_input_error(path)


def test_undecodable_messages_and_formats_are_skipped_and_listed(tmp_path):
    path = tmp_path / "bad.mcap"
    good = imaging.encode_compressed(_smooth(0))
    write_mcap(path, [McapImage("upper", 1, compressed=good), McapImage("upper", 2, compressed=b"...", format="h264"),
                      McapImage("upper", 3, compressed=good)], schema="foxglove_compressed", encoding="json",
              compression="none")
    data = path.read_bytes()  # damage the third message's JSON so it no longer parses
    third = data.rindex(b'{"timestamp": {"sec"')
    path.write_bytes(data[:third] + b"#" + data[third + 1 :])
    images, report, _ = _read(path)
    assert [i.timestamp_ns for i in images] == [1]
    assert len(report.skipped) == 2
    assert "/camera/upper/image/compressed at log time 2" in report.skipped[0] and "'h264'" in report.skipped[0]
    assert "/camera/upper/image/compressed at log time 3: cannot decode" in report.skipped[1]


def test_unknown_raw_encoding_is_skipped(tmp_path):
    path = tmp_path / "depth.mcap"
    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        schema = writer.register_msgdef(*mcap._ROS2_DEFINITIONS["ros2_image"])
        header = {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "upper_camera"}
        writer.write_message("/depth", schema, {"header": header, "height": H, "width": W, "encoding": "16UC1",
                                                "step": 2 * W, "data": bytes(2 * W * H)}, log_time=1)
        writer.finish()
    images, report, _ = _read(path)
    assert images == [] and "raw encoding '16UC1' is not supported" in report.skipped[0]


def _json_file(path: Path, schema_name: str, message_encoding: str, schema_encoding: str = "jsonschema") -> Path:
    with open(path, "wb") as f:
        writer = McapWriter(f)
        writer.start()
        schema_id = writer.register_schema(schema_name, schema_encoding, b"{}")
        channel_id = writer.register_channel("/camera/upper/image/compressed", message_encoding, schema_id)
        writer.add_message(channel_id, log_time=1, data=b"\xa0", publish_time=1)
        writer.finish()
    return path


def test_image_channel_without_decoder_is_an_input_error(tmp_path):
    path = _json_file(tmp_path / "cbor.mcap", "foxglove.CompressedImage", "cbor")
    with pytest.raises(InputError, match="message encoding 'cbor' .* no decoder"):
        READER.open(path, ReadReport())


def test_no_image_channel_lists_what_the_file_has(tmp_path):
    path = _json_file(tmp_path / "mouse.mcap", "MouseEvent", "json")
    with pytest.raises(InputError, match=r"no image channel: found /camera/upper/image/compressed \(MouseEvent\); "
                                         r"expected foxglove.CompressedImage, foxglove.RawImage"):
        READER.open(path, ReadReport())


def test_empty_file_and_missing_file(tmp_path):
    path = tmp_path / "empty.mcap"
    write_mcap(path, [])
    with pytest.raises(InputError, match="holds no channels and no messages"):
        READER.open(path, ReadReport())
    with pytest.raises(InputError, match="cannot open"):
        READER.open(tmp_path / "missing.mcap", ReadReport())


def test_reading_leaves_the_input_untouched(tmp_path):
    path = tmp_path / "ro.mcap"
    write_mcap(path, [McapImage(c, i, rgb=_smooth(i)) for i, c in enumerate(["upper", "lower"] * 3, 1)])
    path.chmod(0o444)
    before, stat = _sha(path), path.stat()
    images, _, _ = _read(path)
    for image in images:
        _rgb(image)
    assert _sha(path) == before and path.stat().st_mtime_ns == stat.st_mtime_ns
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ro.mcap"]


# --- the real files in ../shared ------------------------------------------------------------

_NO_IMAGE = "no image channel: found {}; expected " + mcap._EXPECTED
REAL_ERRORS = {
    "other/coscene_example_protobuf_log.mcap": _NO_IMAGE.format("/log (foxglove.Log)"),
    "other/depthai_recording.mcap": _NO_IMAGE.format("video (video)"),
    "other/foxglove_tutorials_rosconesp24_tutorial.mcap": _NO_IMAGE.format(
        "battery (foxglove.Battery), speed (foxglove.Vector3), location (foxglove.LocationFix)"),
    "other/keelson_klog_2024-05-15_bad_magic.mcap": "corrupt MCAP file: it starts with b'\\x89MCAP0\\n\\x01' "
                                                    "instead of the MCAP magic b'\\x89MCAP0\\r\\n'; its \\r\\n became \\n",
    "other/keelson_test_empty.mcap": "the MCAP file holds no channels and no messages: an empty recording",
    "other/lichtblick_example.mcap": _NO_IMAGE.format("mouse (MouseEvent)"),
    "rosbag2/bag_with_topics_and_service_events/bag_with_topics_and_service_events.mcap": _NO_IMAGE.format(
        "/test_topic2 (test_msgs/msg/Strings), /test_topic1 (test_msgs/msg/Strings), "
        "/test_service2/_service_event (test_msgs/srv/BasicTypes_Event), "
        "/test_service1/_service_event (test_msgs/srv/BasicTypes_Event)")
    + "; channels without messages: /events/write_split (rosbag2_interfaces/msg/WriteSplitEvent)",
    "rosbag2/cdr_test/cdr_test_0.mcap": _NO_IMAGE.format(
        "/test_topic (test_msgs/msg/BasicTypes), /array_topic (test_msgs/msg/Arrays)"),
    "rosbag2/cpp_bags/only_topics.mcap": _NO_IMAGE.format("/parameter_events (rcl_interfaces/msg/ParameterEvent)")
    + "; channels without messages: /rosout (rcl_interfaces/msg/Log), "
      "/events/write_split (rosbag2_interfaces/msg/WriteSplitEvent)",
    "rosbag2/reindex_multiple_files/multiple_files_0.mcap": _NO_IMAGE.format("/chatter (std_msgs/msg/String)"),
    "rosbag2/reindex_multiple_files/multiple_files_1.mcap": _NO_IMAGE.format("/chatter (std_msgs/msg/String)"),
    "rosbag2/reindex_multiple_files/multiple_files_2.mcap": _NO_IMAGE.format("/chatter (std_msgs/msg/String)"),
    "rosbag2/talker/talker.mcap": _NO_IMAGE.format("/rosout (rcl_interfaces/msg/Log), /topic (std_msgs/msg/String)")
    + "; channels without messages: /parameter_events (rcl_interfaces/msg/ParameterEvent)",
    "rosbag2/test_bag_for_seek/test_bag_for_seek_0.mcap": _NO_IMAGE.format("topic1 (test_msgs/BasicTypes)"),
    "rosbag2/wrong_rmw_test/wrong_rmw_test_0.mcap": _NO_IMAGE.format(
        "/test_topic (test_msgs/msg/BasicTypes), /array_topic (test_msgs/msg/Arrays)"),
}
needs_shared = pytest.mark.skipif(not REAL.is_dir(), reason=f"real MCAP files not found at {REAL} (../shared)")


@needs_shared
def test_every_real_file_is_covered():
    assert sorted(str(p.relative_to(REAL)) for p in REAL.rglob("*.mcap")) == sorted(REAL_ERRORS)


@needs_shared
@pytest.mark.parametrize("name", sorted(REAL_ERRORS))
def test_real_file_gives_its_precise_error(name):
    path = REAL / name
    assert READER.sniff(path, path.read_bytes()[:64])
    before = _sha(path)
    with pytest.raises(InputError) as err:
        READER.open(path, ReadReport())
    assert err.value.path == path
    assert err.value.problem.startswith(REAL_ERRORS[name])
    if "magic" in name:
        assert "line-ending conversion" in err.value.problem and "*.mcap binary" in err.value.problem
    assert _sha(path) == before


@needs_shared
@pytest.mark.parametrize("name", sorted(REAL_ERRORS))
def test_real_file_scanned_without_its_summary_gives_the_same_channels(tmp_path, name):
    """Drop the last byte: the summary is unusable, so the data section is scanned record by
    record. Channels that never had a message live only in the summary and are not found then."""
    damaged = _cut(REAL / name, (REAL / name).stat().st_size - 1, tmp_path / "scan.mcap")
    with pytest.raises(InputError) as err:
        READER.open(damaged, ReadReport())
    assert err.value.problem.startswith(REAL_ERRORS[name].split("; channels without messages")[0])
