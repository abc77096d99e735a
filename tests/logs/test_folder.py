"""Folder-of-images reader: recognition by content, deterministic order, SimRobot names, errors."""

from __future__ import annotations

import io
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from pipeline.errors import InputError
from pipeline.imaging import FrameError
from pipeline.logs import folder
from pipeline.logs.base import ReadReport, decode

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
ROBOEIREANN = SHARED / "data" / "spl-roboeireann"
CVAT_IMAGES = SHARED / "data" / "formats" / "cvat" / "datumaro_export_project" / "images"


def _bgr(level: int, shape=(12, 16)) -> np.ndarray:
    """A flat colour whose red channel is ``level``, so each file's pixels say which file it is."""
    img = np.zeros((*shape, 3), np.uint8)
    img[..., 2] = level  # BGR: red last
    img[..., 1] = 40
    return img


def _jpeg_bytes(level: int) -> bytes:
    ok, buf = cv2.imencode(".jpg", _bgr(level), [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    return buf.tobytes()


def _open(path: Path):
    report = ReadReport()
    info, images = folder.READER.open(path, report)
    return info, list(images), report


def _red(payload: bytes) -> int:
    return int(round(decode("compressed", payload, 0, 0)[..., 0].mean()))


@pytest.fixture
def mixed(tmp_path: Path) -> Path:
    """PNG, JPEG, BMP, WebP, TIFF, a nested folder, a PNG named .txt, label and hidden files."""
    root = tmp_path / "export"
    (root / "sub" / "deeper").mkdir(parents=True)
    cv2.imwrite(str(root / "b.png"), _bgr(10))
    cv2.imwrite(str(root / "a.jpg"), _bgr(50), [cv2.IMWRITE_JPEG_QUALITY, 95])
    cv2.imwrite(str(root / "sub" / "c.bmp"), _bgr(90))
    Image.fromarray(_bgr(130)[..., ::-1].copy()).save(root / "sub" / "deeper" / "d.webp", lossless=True)
    Image.fromarray(_bgr(170)[..., ::-1].copy()).save(root / "sub" / "e.tif")
    ok, png = cv2.imencode(".png", _bgr(210))
    (root / "sub" / "disguised.txt").write_bytes(png.tobytes())  # image content, wrong extension
    (root / "a.txt").write_text("0 0.5 0.5 0.1 0.1\n")  # YOLO label
    (root / "data.yaml").write_text("names: [ball]\n")
    (root / "sub" / "annotations.xml").write_text("<annotations/>")
    (root / "sub" / "meta.json").write_text("{}")
    (root / ".DS_Store").write_bytes(b"\x00\x00\x00\x01Bud1")
    (root / "._a.jpg").write_bytes(b"\x00\x05\x16\x07")  # macOS resource fork beside a.jpg
    return root


def test_sniff_claims_directories_only(tmp_path: Path, mixed: Path):
    assert folder.READER.sniff(mixed, b"")
    assert not folder.READER.sniff(mixed / "a.jpg", (mixed / "a.jpg").read_bytes()[:64])
    assert not folder.READER.sniff(tmp_path / "missing", b"")


def test_images_found_by_content_sorted_and_others_counted(mixed: Path):
    info, images, report = _open(mixed)
    names = [img.name for img in images]
    assert names == ["a.jpg", "b.png", "sub/c.bmp", "sub/deeper/d.webp", "sub/disguised.txt", "sub/e.tif"]
    assert info.format == "images" and info.every_nth_applies is False and info.condition is None
    assert info.extra["ignored_files"] == 6
    assert report.problems == [] and not report.truncated
    for img in images:
        assert (img.camera, img.timestamp_ns, img.encoding) == ("image", 0, "compressed")
        assert (img.width, img.height) == (0, 0)


def test_fetch_returns_the_files_bytes_and_they_decode_to_its_pixels(mixed: Path):
    _, images, _ = _open(mixed)
    by_name = {img.name: img for img in images}
    assert by_name["b.png"].fetch() == (mixed / "b.png").read_bytes()
    levels = {name: _red(img.fetch()) for name, img in by_name.items()}
    expected = {"a.jpg": 50, "b.png": 10, "sub/c.bmp": 90, "sub/deeper/d.webp": 130}
    expected |= {"sub/e.tif": 170, "sub/disguised.txt": 210}
    for name, level in expected.items():
        assert abs(levels[name] - level) <= 2, name
    rgb = decode("compressed", by_name["b.png"].fetch(), 0, 0)
    assert rgb.shape == (12, 16, 3) and rgb.dtype == np.uint8


def test_order_is_by_relative_posix_path_not_creation_order(tmp_path: Path):
    for name in ["z.png", "m/a.png", "a/z.png", "img10.png", "img2.png"]:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / name), _bgr(1))
    _, images, _ = _open(tmp_path)
    assert [i.name for i in images] == ["a/z.png", "img10.png", "img2.png", "m/a.png", "z.png"]


def test_each_image_is_keyed_by_its_own_path_and_keys_stay_unique(tmp_path: Path):
    names = ["alfie_ball_line0001.jpg", "a.jpg", "a.png", "sub/x y.png", "sub/x-y.png", "upper_000040.png"]
    for name in names:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / name), _bgr(1))
    _, images, _ = _open(tmp_path)
    keys = {i.name: i.key for i in images}
    assert keys == {"a.jpg": "a.jpg", "a.png": "a.png",  # differ only in the extension: keep it
                    "alfie_ball_line0001.jpg": "alfie_ball_line0001",
                    "sub/x y.png": "sub-x-y.png_000003", "sub/x-y.png": "sub-x-y.png_000004",  # one safe name
                    "upper_000040.png": "upper_000040"}
    from pipeline import schema

    ids = [schema.frame_id("imgs", i.camera, n, i.key) for n, i in enumerate(images)]
    assert len(set(ids)) == len(ids) and "imgs_alfie_ball_line0001" in ids


def test_simrobot_names_give_camera_and_time(tmp_path: Path):
    names = ["upper_000040.png", "lower_001234.png", "upper_12345678.png", "upper_12.png", "front_000001.png"]
    for name in names:
        cv2.imwrite(str(tmp_path / name), _bgr(1))
    _, images, _ = _open(tmp_path)
    got = {i.name: (i.camera, i.timestamp_ns) for i in images}
    assert got == {
        "upper_000040.png": ("upper", 40_000_000),
        "lower_001234.png": ("lower", 1_234_000_000),
        "upper_12345678.png": ("upper", 12_345_678_000_000),
        "upper_12.png": ("image", 0),  # not %06d
        "front_000001.png": ("image", 0),
    }


def test_corrupt_jpeg_is_listed_and_fails_at_decode(tmp_path: Path):
    cv2.imwrite(str(tmp_path / "good.png"), _bgr(1))
    (tmp_path / "cut.jpg").write_bytes(_jpeg_bytes(100)[:40])  # JPEG signature, body cut off
    (tmp_path / "html.jpg").write_bytes(b"<html>404 Not Found</html>")  # failed download
    _, images, _ = _open(tmp_path)
    by_name = {img.name: img for img in images}
    assert sorted(by_name) == ["cut.jpg", "good.png", "html.jpg"]
    for name in ["cut.jpg", "html.jpg"]:
        with pytest.raises(FrameError):
            decode("compressed", by_name[name].fetch(), 0, 0)


def test_file_gone_at_fetch_time_raises_frame_error_naming_it(tmp_path: Path):
    cv2.imwrite(str(tmp_path / "keep.png"), _bgr(1))
    cv2.imwrite(str(tmp_path / "gone.png"), _bgr(1))
    _, images, _ = _open(tmp_path)
    (tmp_path / "gone.png").unlink()
    with pytest.raises(FrameError, match="gone.png"):
        images[0].fetch()
    assert images[1].fetch() == (tmp_path / "keep.png").read_bytes()


def test_dangling_link_named_like_an_image_is_listed_and_fails_at_fetch(tmp_path: Path):
    (tmp_path / "dead.png").symlink_to(tmp_path / "missing.png")
    (tmp_path / "dead.txt").symlink_to(tmp_path / "missing.txt")
    info, images, _ = _open(tmp_path)
    assert [i.name for i in images] == ["dead.png"] and info.extra["ignored_files"] == 1
    with pytest.raises(FrameError, match="dead.png"):
        images[0].fetch()


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root reads files whatever their mode")
def test_unreadable_image_is_listed_and_fails_at_fetch(tmp_path: Path):
    cv2.imwrite(str(tmp_path / "locked.png"), _bgr(1))
    (tmp_path / "locked.png").chmod(0)
    try:
        _, images, _ = _open(tmp_path)
        assert [i.name for i in images] == ["locked.png"]
        with pytest.raises(FrameError, match="locked.png"):
            images[0].fetch()
    finally:
        (tmp_path / "locked.png").chmod(0o644)


def test_empty_folder_error(tmp_path: Path):
    with pytest.raises(InputError) as exc:
        _open(tmp_path)
    assert exc.value.path == tmp_path
    assert exc.value.problem == "no images found (looked for JPEG/PNG/WebP/BMP/TIFF files, 0 other files ignored)"


def test_folder_without_images_counts_what_it_ignored(tmp_path: Path):
    (tmp_path / "labels").mkdir()
    (tmp_path / "labels" / "a.txt").write_text("0 0.5 0.5 0.1 0.1\n")
    (tmp_path / "data.yaml").write_text("names: [ball]\n")
    (tmp_path / "._x.png").write_bytes(b"\x89PNG\r\n\x1a\n")  # hidden even with image content
    with pytest.raises(InputError, match=r"no images found .*3 other files ignored"):
        _open(tmp_path)


def test_hidden_folders_are_not_entered(tmp_path: Path):
    (tmp_path / ".thumbnails").mkdir()
    cv2.imwrite(str(tmp_path / ".thumbnails" / "t.png"), _bgr(1))
    cv2.imwrite(str(tmp_path / "x.png"), _bgr(1))
    _, images, _ = _open(tmp_path)
    assert [i.name for i in images] == ["x.png"]


def test_input_is_not_modified(mixed: Path):
    def snapshot() -> dict[str, tuple[bytes, int]]:
        files = [p for p in mixed.rglob("*") if p.is_file()]
        return {p.relative_to(mixed).as_posix(): (p.read_bytes(), p.stat().st_mtime_ns) for p in files}

    before = snapshot()
    _, images, _ = _open(mixed)
    for img in images:
        img.fetch()
    assert snapshot() == before


def test_image_without_extension_is_recognised(tmp_path: Path):
    buf = io.BytesIO()
    Image.new("RGB", (8, 6), (200, 10, 10)).save(buf, format="JPEG")
    (tmp_path / "photo").write_bytes(buf.getvalue())
    _, images, _ = _open(tmp_path)
    assert [i.name for i in images] == ["photo"]
    assert decode("compressed", images[0].fetch(), 0, 0).shape == (6, 8, 3)


@pytest.mark.skipif(not ROBOEIREANN.is_dir(), reason=f"shared data not present at {ROBOEIREANN}")
def test_real_roboeireann_dataset():
    info, images, report = _open(ROBOEIREANN)
    assert len(images) == 291
    label_stems = {p.stem for p in (ROBOEIREANN / "labels").glob("*.txt")}
    assert {Path(img.name).stem for img in images} == label_stems
    assert all(img.name.startswith("images/") for img in images)
    assert info.extra["ignored_files"] == len(label_stems) == 291
    assert report.problems == []
    for img in images[:: len(images) // 5]:
        rgb = decode(img.encoding, img.fetch(), img.width, img.height)
        assert rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.size > 0


@pytest.mark.skipif(not CVAT_IMAGES.is_dir(), reason=f"shared data not present at {CVAT_IMAGES}")
def test_real_cvat_export_keeps_subfolder_names():
    info, images, _ = _open(CVAT_IMAGES)
    assert [img.name for img in images] == [
        f"{split}/img{k}.jpg" for split in ("Test", "Train", "Validation") for k in (0, 1)
    ]
    assert info.extra["ignored_files"] == 0
    sizes = [decode(i.encoding, i.fetch(), 0, 0).shape[:2] for i in images]
    assert sizes == [(8, 8), (10, 10)] * 3
