"""SPQR's robot-side contract: window side, B-Human's patch extraction without interpolation,
circles back to the image, and their published model run through it on real frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline import spqr
from pipeline.errors import InputError

SHARED = Path(__file__).resolve().parents[2] / "shared"
SPQR_MODEL = SHARED / "models" / "spqr-2024"
REAL = SHARED / "data" / "spl-roboeireann"


def ramp(height: int = 480, width: int = 640) -> np.ndarray:
    """A frame whose every pixel names its place: value (3 x + 7 y) mod 256."""
    y, x = np.mgrid[:height, :width]
    return ((3 * x + 7 * y) % 256).astype(np.uint8)


def test_window_side_is_three_and_a_half_radii_plus_four_rounded_down_to_four():
    assert [spqr.window_side(r) for r in (2, 10, 20.5, 3.9)] == [8, 36, 72, 16]


def test_a_window_twice_the_patch_takes_every_second_pixel():
    img = ramp()
    patch = spqr.extract_patch(img, (100, 50), 64)
    np.testing.assert_array_equal(patch, img[18:82:2, 68:132:2])
    assert patch.dtype == np.float32


def test_a_fractional_step_truncates_the_accumulated_position():
    # side 36: step 9/8, exact in float32, so source index k is floor(top + 9 k / 8).
    img = ramp()
    patch = spqr.extract_patch(img, (300, 200), 36)
    idx = np.floor(np.arange(32) * 9 / 8).astype(int)
    np.testing.assert_array_equal(patch, img[np.ix_(182 + idx, 282 + idx)])


def test_outside_the_image_is_filled_with_128():
    img = ramp()
    top_left = spqr.extract_patch(img, (5, 5), 32)  # window from -11: 11 rows and columns outside
    np.testing.assert_array_equal(top_left[11:, 11:], img[:21, :21])
    assert (top_left[:11] == 128).all() and (top_left[:, :11] == 128).all()
    bottom_right = spqr.extract_patch(img, (635, 475), 32)  # window from 619 / 459: 11 / 11 past the edge
    np.testing.assert_array_equal(bottom_right[:21, :21], img[459:480, 619:640])
    assert (bottom_right[21:] == 128).all() and (bottom_right[:, 21:] == 128).all()


def test_circles_in_patch_pixels_go_back_to_the_image():
    got = spqr.to_image(np.array([[16.0, 16.0, 8.0], [0.0, 32.0, 4.0]]), np.array([[100, 50], [10, 20]]),
                        np.array([64, 32]))
    np.testing.assert_allclose(got, [[100, 50, 16], [-6, 36, 4]])


def test_a_folder_without_the_three_files_is_refused_by_name(tmp_path):
    (tmp_path / spqr.FILES["features"]).write_bytes(b"")
    with pytest.raises(InputError, match=r"classification_spqr\.onnx, detection_spqr\.onnx missing"):
        spqr.SpqrModel(tmp_path)


def _balls(label: Path, width: int, height: int) -> list[tuple[float, float, float]]:
    """Ball circles (cx, cy, r in pixels) of a YOLO label file (class 0 = ball)."""
    out = []
    for line in label.read_text().split("\n"):
        parts = line.split()
        if len(parts) == 5 and parts[0] == "0":
            cx, cy, w, h = (float(v) for v in parts[1:])
            out.append((cx * width, cy * height, (w * width + h * height) / 4))
    return out


@pytest.mark.skipif(not (SPQR_MODEL / spqr.FILES["features"]).is_file() or not REAL.is_dir(),
                    reason="SPQR's published model or the RoboEireann frames are not in ../shared")
def test_spqr_published_model_through_the_contract_tells_balls_from_background_on_real_frames():
    model = spqr.SpqrModel(SPQR_MODEL)
    rng = np.random.default_rng(0)
    balls, background, truth = [], [], []
    for label in sorted((REAL / "labels").glob("*.txt"))[:60]:
        image = next((REAL / "images").glob(label.stem + ".*"), None)
        frame = spqr.grey(cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB))
        height, width = frame.shape
        for cx, cy, r in _balls(label, width, height):
            side = spqr.window_side(r)
            balls.append(spqr.extract_patch(frame, (int(cx), int(cy)), side))
            truth.append((cx, cy, r, int(cx), int(cy), side))
            x, y = rng.integers(0, width), rng.integers(height // 2, height)  # the field, mostly
            if (x - cx) ** 2 + (y - cy) ** 2 > (4 * r) ** 2:
                background.append(spqr.extract_patch(frame, (int(x), int(y)), side))
    prob, xyr = model(np.stack(balls + background)[:, None])
    assert prob.shape == (len(balls) + len(background),) and xyr.shape == (len(prob), 3)
    ball_prob, background_prob = prob[:len(balls)], prob[len(balls):]
    assert np.median(ball_prob) > spqr.THRESHOLDS["accept"] > np.median(background_prob)
    truth = np.array(truth)
    circles = spqr.to_image(xyr[:len(balls)], truth[:, 3:5], truth[:, 5])
    error = np.hypot(circles[:, 0] - truth[:, 0], circles[:, 1] - truth[:, 1]) / truth[:, 2]
    assert np.median(error) < 0.5  # centres within half a radius: the outputs are read as the robot reads them



def test_grey_is_the_bt601_luma_rounded():
    rgb = np.array([[[200, 0, 0], [0, 200, 0], [0, 0, 200], [10, 20, 30]]], np.uint8)
    np.testing.assert_array_equal(spqr.grey(rgb), [[round(0.299 * 200), round(0.587 * 200), round(0.114 * 200),
                                                    round(0.299 * 10 + 0.587 * 20 + 0.114 * 30)]])


@pytest.mark.skipif(not (SPQR_MODEL / spqr.FILES["features"]).is_file(), reason="SPQR's model is not in ../shared")
def test_the_scorer_feeds_the_model_grey_float_patches_and_returns_fractions_of_the_side():
    rgb = np.random.default_rng(0).integers(0, 256, (5, 32, 32, 3), dtype=np.uint8)
    model = spqr.SpqrModel(SPQR_MODEL)
    prob, xyr = spqr.SpqrScorer(model)(rgb)
    want_prob, want_xyr = model(np.stack([spqr.grey(p) for p in rgb])[:, None].astype(np.float32))
    np.testing.assert_array_equal(prob, want_prob)
    np.testing.assert_allclose(xyr, want_xyr / 32, rtol=1e-6)


@pytest.mark.skipif(not (SPQR_MODEL / spqr.FILES["features"]).is_file() or not REAL.is_dir(),
                    reason="SPQR's published model or the RoboEireann frames are not in ../shared")
def test_spqr_published_folder_is_a_prelabel_backend_that_needs_no_labels(tmp_path, monkeypatch):
    """`prelabel --backend detector --weights <folder of SPQR's three files>` over real frames: the
    balls found are the labelled ones, and the rows name the folder and its files' hash."""
    import shutil

    from pipeline import schema, store
    from pipeline.cli import main
    from pipeline.extract import extract
    from pipeline.frames import ExtractConfig
    from pipeline.labelers.base import file_hash

    folder, truth = tmp_path / "shots", {}
    folder.mkdir()
    for label in sorted((REAL / "labels").glob("*.txt"))[::25]:
        image = next((REAL / "images").glob(label.stem + ".*"))
        height, width = cv2.imread(str(image)).shape[:2]
        if _balls(label, width, height):
            shutil.copy(image, folder / image.name)
            truth[image.stem] = _balls(label, width, height)
    extract([folder], tmp_path / "frames", ExtractConfig(), progress=False)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "params.yaml").write_text("detect: {proposals: classical}\nprelabel: {score_threshold: 0.6}\n")
    assert main(["--quiet", "prelabel", "--frames", "frames", "--out", "pseudo.parquet", "--backend", "detector",
                 "--weights", str(SPQR_MODEL)]) == 0
    labels = store.read_table(tmp_path / "pseudo.parquet", schema.LABELS)
    assert set(labels["backend"]) == {"detector"}
    assert labels["backend_version"].str.startswith(f"spqr-2024 {file_hash(SPQR_MODEL)}").all()
    hits = 0
    for stem, balls in truth.items():
        mine = labels[labels["frame_id"].str.endswith(stem)]
        hits += any(np.hypot(mine["cx"] - cx, mine["cy"] - cy).min() < r for cx, cy, r in balls) if len(mine) else 0
    assert hits >= 0.6 * len(truth) and len(truth) >= 5


def test_a_model_folder_hash_follows_its_files_content_and_names(tmp_path):
    from pipeline.labelers.base import file_hash

    (tmp_path / "a.onnx").write_bytes(b"one")
    (tmp_path / "b.onnx").write_bytes(b"two")
    before = file_hash(tmp_path)
    (tmp_path / "b.onnx").write_bytes(b"twO")
    changed = file_hash(tmp_path)
    (tmp_path / "b.onnx").rename(tmp_path / "c.onnx")
    assert len({before, changed, file_hash(tmp_path)}) == 3
    assert file_hash(tmp_path / "a.onnx") != file_hash(tmp_path)
