"""Video reader: sniffing, frame i's pixels are frame i (also when most frames are never fetched),
timestamps, truncated files and clear errors. Videos are written with cv2.VideoWriter at test time."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.logs import video
from pipeline.logs.base import ReadReport, decode

FRAMES = 40
FPS = 25.0
SIZE = (64, 48)  # width, height: a 4 x 3 grid of 16-pixel cells
CELL = 16
BITS = 6  # cells 1..6 spell the frame index in black and white, which every codec keeps apart

# (container, fourcc) pairs; MJPG in AVI works with every opencv-python-headless build.
CODECS = [("avi", "MJPG"), ("mp4", "mp4v"), ("mov", "mp4v"), ("mkv", "MJPG"), ("webm", "VP80")]
CODECS += [("ts", "mp4v"), ("mpg", "MPG1")]  # MPEG transport and program streams


def _cell(img: np.ndarray, k: int) -> np.ndarray:
    row, col = divmod(k, SIZE[0] // CELL)
    return img[row * CELL : (row + 1) * CELL, col * CELL : (col + 1) * CELL]


def _frame(i: int) -> np.ndarray:
    """Frame ``i`` (BGR): cell 0 blue, so channel order is checked; cells 1..6 the bits of ``i``."""
    img = np.full((SIZE[1], SIZE[0], 3), 128, np.uint8)
    _cell(img, 0)[:] = (255, 0, 0)
    for bit in range(BITS):
        _cell(img, 1 + bit)[:] = 255 if i >> bit & 1 else 0
    return img


def _index(rgb: np.ndarray) -> int:
    """The frame index spelled by a decoded frame, read from the centre of each bit cell."""
    centre = slice(4, CELL - 4)
    return sum(1 << bit for bit in range(BITS) if _cell(rgb, 1 + bit)[centre, centre].mean() > 128)


def _write(path: Path, fourcc: str, frames: int = FRAMES) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), FPS, SIZE)
    if not writer.isOpened():
        if fourcc == "MJPG":
            pytest.fail("OpenCV cannot write MJPG/AVI, which every build should")
        pytest.skip(f"this OpenCV build cannot write {fourcc} in {path.suffix}")
    for i in range(frames):
        writer.write(_frame(i))
    writer.release()
    return path


def _open(path: Path):
    report = ReadReport()
    info, images = video.READER.open(path, report)
    return info, images, report


@pytest.fixture(params=CODECS, ids=lambda c: f"{c[1]}-{c[0]}")
def clip(request, tmp_path: Path) -> Path:
    ext, fourcc = request.param
    return _write(tmp_path / f"clip.{ext}", fourcc)


@pytest.fixture
def avi(tmp_path: Path) -> Path:
    return _write(tmp_path / "clip.avi", "MJPG")


def test_sniff_claims_written_videos(clip: Path):
    head = clip.read_bytes()[:64]
    assert video.READER.sniff(clip, head)


def test_sniff_rejects_images_folders_and_other_riff(tmp_path: Path):
    ok, jpeg = cv2.imencode(".jpg", _frame(1))
    webp = b"RIFF\x10\x00\x00\x00WEBPVP8 " + bytes(52)
    (tmp_path / "x.jpg").write_bytes(jpeg.tobytes())
    (tmp_path / "x.webp").write_bytes(webp)
    (tmp_path / "g.bin").write_bytes(b"\x47" + bytes(500))  # one 0x47 is not an MPEG-TS
    for name in ["x.jpg", "x.webp", "g.bin"]:
        assert not video.READER.sniff(tmp_path / name, (tmp_path / name).read_bytes()[:64]), name
    assert not video.READER.sniff(tmp_path, b"")


def test_every_frame_in_order_with_rgb_pixels(clip: Path):
    info, images, report = _open(clip)
    images = list(_fetch_all(images))
    assert [index for index, _ in images] == list(range(FRAMES))
    marker = _cell(images[0][1], 0)[4:-4, 4:-4].reshape(-1, 3).mean(axis=0)
    assert marker[2] > 200 and marker[0] < 60  # blue written as BGR comes back as RGB
    assert info.format == "video" and info.every_nth_applies is True
    assert info.extra["fps"] == pytest.approx(FPS)
    assert isinstance(info.extra["fourcc"], str) and info.extra["fourcc"]
    assert not report.truncated and report.problems == []


def _fetch_all(images):
    """(index, rgb) per frame; fetch is called before the iterator moves on, as the protocol says."""
    for img in images:
        assert (img.camera, img.encoding, img.width, img.height) == ("video", "rgb_array", *SIZE)
        rgb = decode(img.encoding, img.fetch(), img.width, img.height)
        assert rgb.shape == (SIZE[1], SIZE[0], 3) and rgb.dtype == np.uint8
        yield _index(rgb), rgb


def test_fetching_every_fifth_frame_gives_those_frames(clip: Path):
    _, images, report = _open(clip)
    seen = []
    for i, img in enumerate(images):
        if i % 5 == 0:
            seen.append((i, _index(img.fetch())))
    assert seen == [(i, i) for i in range(0, FRAMES, 5)]
    assert not report.truncated


def test_timestamps_follow_the_frame_rate(avi: Path):
    info, images, _ = _open(avi)
    stamps = [img.timestamp_ns for img in images]
    assert stamps == [round(i * 1e9 / FPS) for i in range(FRAMES)]
    assert info.extra["frame_count"] == FRAMES and info.extra["fourcc"] == "MJPG"


def test_late_fetch_is_refused_rather_than_returning_another_frame(avi: Path):
    _, images, _ = _open(avi)
    first = next(images)
    second = next(images)
    with pytest.raises(RuntimeError, match="frame 0"):
        first.fetch()
    assert _index(second.fetch()) == 1


@pytest.mark.parametrize("ext,fourcc", [("avi", "MJPG"), ("mkv", "MJPG")])
def test_truncated_video_keeps_what_decodes_and_says_so(tmp_path: Path, ext: str, fourcc: str):
    path = _write(tmp_path / f"clip.{ext}", fourcc)
    cut = tmp_path / f"cut.{ext}"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 3 // 4])
    info, images, report = _open(cut)
    indices = [index for index, _ in _fetch_all(images)]
    assert 0 < len(indices) < FRAMES
    assert indices == list(range(len(indices)))
    assert info.extra["frame_count"] == FRAMES
    assert report.truncated
    assert len(report.problems) == 1
    assert f"announces {FRAMES} frames but only {len(indices)} could be read" in report.problems[0]


def test_mp4_cut_before_its_index_is_an_input_error(tmp_path: Path):
    path = _write(tmp_path / "clip.mp4", "mp4v")
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # OpenCV writes the moov box last
    with pytest.raises(InputError) as exc:
        _open(cut)
    assert exc.value.path == cut and "OpenCV cannot open this video" in exc.value.problem


def test_garbage_with_a_video_signature_is_an_input_error(tmp_path: Path):
    path = tmp_path / "fake.mp4"
    path.write_bytes(b"\x00\x00\x00\x18ftypisom" + bytes(range(256)) * 4)
    assert video.READER.sniff(path, path.read_bytes()[:64])
    with pytest.raises(InputError, match="fake.mp4"):
        _open(path)


def test_input_is_not_modified(avi: Path):
    before = (hashlib.sha256(avi.read_bytes()).hexdigest(), avi.stat().st_mtime_ns)
    _, images, _ = _open(avi)
    for img in images:
        img.fetch()
    assert (hashlib.sha256(avi.read_bytes()).hexdigest(), avi.stat().st_mtime_ns) == before
