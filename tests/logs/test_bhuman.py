"""B-Human / SimRobot log reader, against logs written by the project's own writer."""

from __future__ import annotations

import hashlib
import struct

import numpy as np
import pytest

from pipeline import imaging, logs
from pipeline.errors import InputError
from pipeline.logs import bhuman as bh
from pipeline.logs.base import ReadReport, decode


def smooth_rgb(h: int, w: int, seed: int) -> np.ndarray:
    """A natural-ish image (JPEG-friendly): smooth gradients plus a few blobs."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([np.sin(xx / (20 + 10 * c) + c + seed) * np.cos(yy / 30) for c in range(3)], -1)
    img = (img * 80 + 128 + rng.normal(0, 2, (h, w, 3))).clip(0, 255)
    return img.astype(np.uint8)


def camera_frames(steps: int, raw: bool = False, with_info: bool = True, other_threads: bool = True, seed: int = 0):
    """Interleaved Upper / Motion / Lower / Cognition thread frames; returns (frames, expected images)."""
    frames, expected = [], []
    for t in range(steps):
        for camera, (h, w) in (("upper", (48, 64)), ("lower", (24, 32))):
            rgb = smooth_rgb(h, w, seed + 2 * t + (camera == "lower"))
            stamp = 1000 + 33 * t + (8 if camera == "lower" else 0)
            msgs = [("idCameraInfo", bh.camera_info_payload(camera, w, h))] if with_info else []
            if raw:
                yuyv = imaging.rgb_to_yuyv(rgb)
                msgs.append(("idCameraImage", bh.camera_image_payload(yuyv, stamp)))
                expected.append((camera, stamp, yuyv))
            else:
                msgs.append(("idJPEGImage", bh.jpeg_image_payload(rgb, stamp)))
                expected.append((camera, stamp, rgb))
            msgs.append(("idAnnotation", b"\x00" * 7))
            frames.append(bh.ThreadFrame(camera.capitalize(), msgs))
            if other_threads:
                frames.append(bh.ThreadFrame("Motion", [("idJointSensorData", bytes(40))]))
        if other_threads:
            frames.append(bh.ThreadFrame("Cognition", [("idGameControllerData", bytes(20))]))
    return frames, expected


def read_all(path):
    report = ReadReport()
    info, images = bh.READER.open(path, report)
    out = [(im.camera, im.timestamp_ns, im, im.fetch()) for im in images]
    return info, out, report


@pytest.mark.parametrize("queue", ["robot", "simrobot", "snappy"])
@pytest.mark.parametrize("with_settings", [True, False])
def test_raw_yuyv_round_trips_exactly(tmp_path, queue, with_settings):
    frames, expected = camera_frames(3, raw=True)
    path = tmp_path / "raw.log"
    settings = bh.Settings(location="RoboCup", scenario="outdoor") if with_settings else None
    bh.write_log(path, frames, settings=settings, queue=queue, frames_per_block=4)
    info, images, report = read_all(path)
    assert not report.truncated and not report.problems and not report.skipped
    assert info.condition == ("RoboCup/outdoor" if with_settings else None)
    assert [(c, t) for c, t, _, _ in images] == [(c, s * 1_000_000) for c, s, _ in expected]
    for (_, _, im, payload), (_, _, yuyv) in zip(images, expected):
        assert payload == yuyv.tobytes()
        assert (im.width, im.height) == (yuyv.shape[1] * 2, yuyv.shape[0])
        np.testing.assert_array_equal(decode(im.encoding, payload, im.width, im.height), imaging.yuyv_to_rgb(yuyv))


@pytest.mark.parametrize("queue", ["robot", "simrobot", "snappy"])
def test_jpeg_images_decode_within_tolerance(tmp_path, queue):
    frames, expected = camera_frames(2)
    path = tmp_path / "jpeg.log"
    bh.write_log(path, frames, queue=queue)
    _, images, _ = read_all(path)
    assert len(images) == len(expected)
    for (camera, _, im, payload), (cam, _, rgb) in zip(images, expected):
        out = decode(im.encoding, payload, im.width, im.height)
        assert camera == cam and out.shape == rgb.shape
        # JPEG q75 of 4:2:2 YUYV: a few grey levels off on average, never wildly.
        assert np.abs(out.astype(int) - rgb).mean() < 4


def test_camera_comes_from_camera_info_not_only_the_thread(tmp_path):
    """Pre-thread logs (idProcessBegin, one Cognition process for both cameras) name the
    camera only in CameraInfo."""
    rgb = smooth_rgb(24, 32, 1)
    frames = [bh.ThreadFrame("Cognition", [("idCameraInfo", bh.camera_info_payload(cam, 32, 24)),
                                           ("idJPEGImage", bh.jpeg_image_payload(rgb, 10 + i))])
              for i, cam in enumerate(["lower", "upper", "lower"])]
    names = ["undefined", "idProcessBegin", "idProcessFinished", "idCameraInfo", "idJPEGImage"]
    path = tmp_path / "old.log"
    bh.write_log(path, frames, message_names=names)
    _, images, _ = read_all(path)
    assert [c for c, *_ in images] == ["lower", "upper", "lower"]


def test_thread_name_gives_the_camera_without_camera_info(tmp_path):
    frames, expected = camera_frames(2, with_info=False)
    path = tmp_path / "noinfo.log"
    bh.write_log(path, frames)
    _, images, _ = read_all(path)
    assert [c for c, *_ in images] == [c for c, *_ in expected]


def test_message_ids_are_mapped_through_the_files_own_table(tmp_path):
    frames, expected = camera_frames(2)
    names = ["undefined", "idJPEGImage", "idFrameFinished", "idJointSensorData", "idAnnotation",
             "idGameControllerData", "idCameraInfo", "idFrameBegin"]
    a, b = tmp_path / "a.log", tmp_path / "b.log"
    bh.write_log(a, frames)
    bh.write_log(b, frames, message_names=names)
    assert a.read_bytes() != b.read_bytes()
    assert [x[3] for x in read_all(a)[1]] == [x[3] for x in read_all(b)[1]]


def test_legacy_half_height_camera_image(tmp_path):
    yuyv = imaging.rgb_to_yuyv(smooth_rgb(24, 32, 3))
    frames = [bh.ThreadFrame("Upper", [("idCameraImage", bh.camera_image_payload(yuyv, 77, legacy_half_height=True))])]
    path = tmp_path / "legacy.log"
    bh.write_log(path, frames)
    _, [(camera, stamp, im, payload)], _ = read_all(path)
    assert (camera, stamp, im.height, im.width) == ("upper", 77_000_000, 24, 32)
    assert payload == yuyv.tobytes()


def test_truncated_log_keeps_every_complete_frame(tmp_path):
    frames, expected = camera_frames(4, raw=True)
    path = tmp_path / "full.log"
    bh.write_log(path, frames)
    data = path.read_bytes()
    full = read_all(path)[1]
    cut = tmp_path / "cut.log"
    # Cut at many offsets: never an exception, always a prefix, shorter files never give more.
    counts = []
    for end in range(len(data) - 1, len(data) - 20000, -397):
        cut.write_bytes(data[:end])
        _, images, report = read_all(cut)
        assert report.truncated and report.dropped_bytes > 0
        assert any("incomplete last frame" in p for p in report.problems)
        assert [x[3] for x in images] == [x[3] for x in full[: len(images)]]
        counts.append(len(images))
    # The last thread frame is a Cognition frame without images: losing it loses no image.
    assert counts[0] == len(full)
    assert counts == sorted(counts, reverse=True) and counts[-1] < len(full)


def test_truncated_snappy_log_keeps_complete_blocks(tmp_path):
    frames, _ = camera_frames(4, raw=True)
    path = tmp_path / "snappy.log"
    bh.write_log(path, frames, queue="snappy", frames_per_block=3)
    full = read_all(path)[1]
    data = path.read_bytes()
    path.write_bytes(data[:-100])
    _, images, report = read_all(path)
    assert report.truncated and 0 < len(images) < len(full)
    assert [x[3] for x in images] == [x[3] for x in full[: len(images)]]


def test_impossible_size_field_skips_that_frame_and_names_the_offset(tmp_path):
    frames, expected = camera_frames(3)
    bad = bytearray(frames[2].messages[1][1])  # lower JPEGImage of step 0... the second camera frame
    struct.pack_into("<i", bad, 0, 100000)  # width in pairs: impossible
    frames[2].messages[1] = ("idJPEGImage", bytes(bad))
    path = tmp_path / "bad.log"
    bh.write_log(path, frames)
    _, images, report = read_all(path)
    assert len(images) == len(expected) - 1
    assert len(report.skipped) == 1 and report.skipped[0].startswith("byte ")
    assert "impossible" in report.skipped[0]


def test_corrupt_jpeg_payload_raises_frame_error(tmp_path):
    frames, _ = camera_frames(1, other_threads=False)
    name, payload = frames[0].messages[1]
    frames[0].messages[1] = (name, payload[:16] + b"\x00" * (len(payload) - 16))
    path = tmp_path / "corrupt.log"
    bh.write_log(path, frames)
    _, images, _ = read_all(path)
    im, payload = images[0][2], images[0][3]
    with pytest.raises(imaging.FrameError):
        decode(im.encoding, payload, im.width, im.height)


def test_unknown_chunk_tag_is_a_clear_error(tmp_path):
    path = tmp_path / "x.log"
    bh.write_log(path, camera_frames(1)[0])
    data = bytearray(path.read_bytes())
    # Replace the type-info tag (3) right after the message-id table by an unknown tag.
    n = data[1]
    pos = 2
    for _ in range(n):
        pos += 4 + struct.unpack_from("<I", data, pos)[0]
    assert data[pos] == bh.TAG_TYPE_INFO
    data[pos] = 9
    path.write_bytes(bytes(data))
    with pytest.raises(InputError, match=rf"x\.log at byte {pos}: unknown chunk tag 9"):
        bh.READER.open(path, ReadReport())


def test_header_only_and_empty_files(tmp_path):
    path = tmp_path / "header.log"
    bh.write_log(path, camera_frames(1)[0])
    data = path.read_bytes()
    queue_at = data.index(bytes([bh.TAG_QUEUE]) + b"\xff\xff\xff\xff")
    path.write_bytes(data[:queue_at])
    with pytest.raises(InputError, match="no message queue"):
        bh.READER.open(path, ReadReport())
    path.write_bytes(data[:queue_at - 3])
    with pytest.raises(InputError, match="ends inside the log header"):
        bh.READER.open(path, ReadReport())
    path.write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        bh.READER.open(path, ReadReport())


def test_unsupported_settings_version(tmp_path):
    path = tmp_path / "v.log"
    bh.write_log(path, camera_frames(1)[0], settings=bh.Settings())
    data = bytearray(path.read_bytes())
    struct.pack_into("<I", data, 1, 7)
    path.write_bytes(bytes(data))
    assert not bh.READER.sniff(path, bytes(data[:64]))  # version 7 is not claimed as a B-Human log
    with pytest.raises(InputError, match="settings chunk version 7"):
        bh.READER.open(path, ReadReport())


def test_detected_by_content_not_extension_and_input_unchanged(tmp_path):
    path = tmp_path / "recording.bin"
    bh.write_log(path, camera_frames(2)[0], settings=bh.Settings(scenario="dusk"))
    before = hashlib.sha256(path.read_bytes()).hexdigest()
    assert logs.detect(path).name == "bhuman"
    read_all(path)
    assert hashlib.sha256(path.read_bytes()).hexdigest() == before
    other = tmp_path / "notes.log"
    other.write_text("this is a text file called .log\n")
    with pytest.raises(InputError, match="unknown log format"):
        logs.detect(other)


def test_yuv_conversion_is_full_range_like_bhuman():
    yuyv = np.array([[[16, 128, 235, 128], [0, 0, 255, 255]]], np.uint8)
    rgb = imaging.yuyv_to_rgb(yuyv)
    assert rgb[0, 0].tolist() == [16, 16, 16] and rgb[0, 1].tolist() == [235, 235, 235]
    # U=0, V=255 (U'=-128, V'=127), fixed point: R = Y + (91881*127 >> 16) = Y + 178,
    # G = Y - ((22544*-128 + 46792*127) >> 16) = Y - 46, B = Y + (116129*-128 >> 16) = Y - 227.
    assert rgb[0, 2].tolist() == [178, 0, 0]
    assert rgb[0, 3].tolist() == [255, 209, 28]
    # Against the float formula on random data: never more than one level off (fixed point floors).
    rng = np.random.default_rng(0)
    q = rng.integers(0, 256, (7, 9, 4), dtype=np.uint8)
    out = imaging.yuyv_to_rgb(q).astype(float).reshape(7, 9, 2, 3)
    yy = q[:, :, [0, 2]].astype(float)
    uu, vv = q[:, :, 1:2] - 128.0, q[:, :, 3:4] - 128.0
    ref = np.stack([yy + 1.402 * vv, yy - 0.344 * uu - 0.714 * vv, yy + 1.772 * uu], -1).clip(0, 255)
    assert np.abs(out - ref).max() <= 1.0
