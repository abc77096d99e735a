"""Stage ``extract``: the every-Nth rule, the frames store it writes, and bad input."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import imaging, schema
from pipeline.errors import InputError, ParamsError
from pipeline.extract import extract
from pipeline.frames import EveryNth, ExtractConfig
from pipeline.logs import bhuman as bh
from pipeline.params import build
from pipeline.store import FramesStore


def rgb_for(step: int, camera: str) -> np.ndarray:
    """A small image whose pixels encode (step, camera), so kept frames can be identified."""
    h, w = (48, 64) if camera == "upper" else (24, 32)
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = step % 256
    img[..., 1] = 200 if camera == "upper" else 50
    img[..., 2] = np.arange(w, dtype=np.uint8)[None, :] * 2
    return img


def write_camera_log(path, steps: int, cameras=("upper", "lower"), raw: bool = True, lower_first: bool = False):
    """Interleaved Upper / Motion / Lower / Cognition frames, as a robot logs them."""
    frames = []
    order = list(cameras)
    for t in range(steps):
        cams = order[::-1] if (lower_first and t == 0) else order
        for camera in cams:
            rgb = rgb_for(t, camera)
            stamp = 1000 + 33 * t + (8 if camera == "lower" else 0)
            payload = (bh.camera_image_payload(imaging.rgb_to_yuyv(rgb), stamp) if raw
                       else bh.jpeg_image_payload(rgb, stamp))
            frames.append(bh.ThreadFrame(camera.capitalize(), [
                ("idCameraInfo", bh.camera_info_payload(camera, rgb.shape[1], rgb.shape[0])),
                ("idCameraImage" if raw else "idJPEGImage", payload)]))
            frames.append(bh.ThreadFrame("Motion", [("idJointSensorData", bytes(30))]))
        frames.append(bh.ThreadFrame("Cognition", [("idGameControllerData", bytes(12))]))
    bh.write_log(path, frames, settings=bh.Settings(scenario="indoor"))


def test_every_nth_counts_upper_images_and_keeps_the_lower_ones_after():
    sel = EveryNth(3)
    seq = ["lower", "upper", "lower", "upper", "lower", "upper", "lower", "lower", "upper", "lower"]
    kept = [sel.keep(c) for c in seq]
    # lower before any upper: kept; 3rd upper kept with the two lowers after it.
    assert kept == [True, False, False, False, False, True, True, True, False, False]


def test_every_nth_other_cameras_count_on_their_own():
    sel = EveryNth(2)
    assert [sel.keep(c) for c in ["video", "front", "video", "front", "video"]] == [False, False, True, True, False]


def test_extract_keeps_every_20th_upper_with_its_lower(tmp_path):
    log = tmp_path / "logs" / "game.log"
    log.parent.mkdir()
    write_camera_log(log, 45)
    result = extract([log.parent], tmp_path / "frames", ExtractConfig(), progress=False)
    store = FramesStore(tmp_path / "frames")
    idx = store.index
    # upper images #20 and #40 (1-based) = steps 19 and 39, each with its lower image.
    assert idx["camera"].tolist() == ["upper", "lower", "upper", "lower"]
    assert idx["timestamp_ns"].tolist() == [s * 1_000_000 for s in (1000 + 33 * 19, 1008 + 33 * 19, 1000 + 33 * 39, 1008 + 33 * 39)]
    assert idx["frame_number"].tolist() == [38, 39, 78, 79]
    assert idx["frame_id"].tolist() == [schema.frame_id("game", c, n) for c, n in zip(idx["camera"], idx["frame_number"])]
    assert set(idx["condition"]) == {"indoor"} and set(idx["source_format"]) == {"bhuman"}
    for meta, rgb in store.frames():
        step = (meta["frame_number"] // 2)
        expected = imaging.yuyv_to_rgb(imaging.rgb_to_yuyv(rgb_for(step, meta["camera"])))
        np.testing.assert_array_equal(rgb, expected)  # raw YUYV: lossless end to end
    [report] = result.reports
    assert report.seen == {"upper": 45, "lower": 45} and report.kept == {"upper": 2, "lower": 2}
    assert report.not_selected == 86 and report.corrupt == 0 and not report.truncated


def test_lower_images_before_the_first_upper_are_kept(tmp_path):
    log = tmp_path / "a.log"
    write_camera_log(log, 5, lower_first=True)
    extract([log], tmp_path / "frames", ExtractConfig(every_nth=2), progress=False)
    idx = FramesStore(tmp_path / "frames").index
    # images: lower 0, upper 1 | upper 2, lower 3 | upper 4, lower 5 | upper 6, lower 7 | upper 8, lower 9
    assert list(zip(idx["camera"], idx["frame_number"])) == [("lower", 0), ("upper", 2), ("lower", 3), ("upper", 6), ("lower", 7)]


def test_store_schema_index_and_sharding(tmp_path):
    log = tmp_path / "b.log"
    write_camera_log(log, 30, raw=False)
    extract([log], tmp_path / "frames", ExtractConfig(every_nth=1, shard_mb=1), progress=False)
    store = FramesStore(tmp_path / "frames")
    assert len(store) == 60
    import pyarrow.parquet as pq

    assert pq.read_schema(tmp_path / "frames" / "index.parquet").names == schema.FRAME_INDEX.names
    shards = sorted((tmp_path / "frames" / "shards").glob("*.parquet"))
    assert shards and all(pq.read_schema(s).equals(schema.FRAMES) for s in shards)
    some = store.index["frame_id"].iloc[[3, 17, 42]].tolist()
    got = [m["frame_id"] for m, _ in store.frames(some)]
    assert got == some
    with pytest.raises(KeyError, match="not-a-frame"):
        list(store.frames(["not-a-frame"]))


@pytest.mark.parametrize("codec", imaging.STORE_CODECS)
def test_every_store_codec_is_lossless(tmp_path, codec):
    log = tmp_path / "c.log"
    write_camera_log(log, 4)
    extract([log], tmp_path / "frames", ExtractConfig(every_nth=1, codec=codec), progress=False)
    for meta, rgb in FramesStore(tmp_path / "frames").frames():
        expected = imaging.yuyv_to_rgb(imaging.rgb_to_yuyv(rgb_for(meta["frame_number"] // 2, meta["camera"])))
        np.testing.assert_array_equal(rgb, expected)


def test_extraction_is_deterministic(tmp_path):
    log = tmp_path / "d.log"
    write_camera_log(log, 25, raw=False)
    digests = []
    for run in range(2):
        out = tmp_path / f"frames{run}"
        extract([log], out, ExtractConfig(every_nth=5, workers=run + 1), progress=False)
        digests.append({p.relative_to(out).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                        for p in sorted(out.rglob("*")) if p.is_file()})
    assert digests[0] == digests[1]


def test_png_export_uses_simrobot_names(tmp_path):
    log = tmp_path / "e.log"
    write_camera_log(log, 6)
    extract([log], tmp_path / "frames", ExtractConfig(every_nth=3), png_dir=tmp_path / "png", progress=False)
    names = sorted(p.name for p in (tmp_path / "png" / "e").iterdir())
    assert names == ["lower_001074.png", "lower_001173.png", "upper_001066.png", "upper_001165.png"]


def test_truncated_log_keeps_complete_frames_and_reports_it(tmp_path):
    log = tmp_path / "f.log"
    write_camera_log(log, 10)
    log.write_bytes(log.read_bytes()[:-2500])
    result = extract([log], tmp_path / "frames", ExtractConfig(every_nth=1), progress=False)
    [report] = result.reports
    assert report.truncated and report.problems
    assert 0 < len(FramesStore(tmp_path / "frames")) < 20
    data = (tmp_path / "frames" / "report.json").read_text()
    assert '"truncated": true' in data


def test_corrupt_jpeg_is_skipped_and_counted_with_its_offset(tmp_path):
    log = tmp_path / "g.log"
    frames = []
    for t in range(3):
        payload = bh.jpeg_image_payload(rgb_for(t, "upper"), 100 + t)
        if t == 1:
            payload = payload[:16] + bytes(len(payload) - 16)
        frames.append(bh.ThreadFrame("Upper", [("idJPEGImage", payload)]))
    bh.write_log(log, frames)
    result = extract([log], tmp_path / "frames", ExtractConfig(every_nth=1), progress=False)
    [report] = result.reports
    assert report.corrupt == 1 and "byte" in report.corrupt_frames[0] and "JPEG" in report.corrupt_frames[0]
    assert FramesStore(tmp_path / "frames").index["frame_number"].tolist() == [0, 2]


def test_bad_input_fails_before_anything_is_written(tmp_path):
    out = tmp_path / "frames"
    good = tmp_path / "in" / "good.log"
    good.parent.mkdir()
    write_camera_log(good, 3)
    extract([good], out, ExtractConfig(every_nth=1), progress=False)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    bad = tmp_path / "bad.log"
    bad.write_bytes(b"\x07garbage that is no log")
    for inputs, message in [
        ([good, bad], r"bad\.log: unknown log format"),
        ([tmp_path / "missing"], "no such file or folder"),
        ([_empty_dir(tmp_path)], "no logs, videos or images found"),
        ([good, _copy(good, tmp_path / "other" / "good.log")], "source name 'good' is also used by"),
    ]:
        with pytest.raises(InputError, match=message):
            extract(inputs, out, ExtractConfig(), progress=False)
        assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".frames")]  # no temp dirs left


def test_folder_of_logs_skips_sidecar_files(tmp_path):
    folder = tmp_path / "robot"
    folder.mkdir()
    write_camera_log(folder / "one.log", 2)
    (folder / "notes.txt").write_text("not a log")
    (folder / ".dvc" / "cache").mkdir(parents=True)  # a cached copy of a log is no second source
    _copy(folder / "one.log", folder / ".dvc" / "cache" / "3f2a.log")
    result = extract([folder], tmp_path / "frames", ExtractConfig(every_nth=1), progress=False)
    assert [r.source for r in result.reports] == ["one"]


def test_image_folder_keeps_every_image(tmp_path):
    folder = tmp_path / "shots"
    folder.mkdir()
    for i in range(5):
        (folder / f"img{i}.png").write_bytes(imaging.encode_compressed(rgb_for(i, "upper"), "png"))
    extract([folder], tmp_path / "frames", ExtractConfig(every_nth=20), progress=False)
    idx = FramesStore(tmp_path / "frames").index
    assert idx["original_name"].tolist() == [f"img{i}.png" for i in range(5)]
    assert set(idx["source_format"]) == {"images"}


def test_config_validation_lists_every_problem():
    with pytest.raises(ParamsError) as err:
        build(ExtractConfig, {"every_nth": 0, "codec": "gif", "colour": 1, "workers": "two"}, "extract")
    text = str(err.value)
    for part in ["extract.every_nth", "extract.codec", "extract.colour: unknown setting", "extract.workers: expected int"]:
        assert part in text


def _empty_dir(tmp_path):
    d = tmp_path / "empty"
    d.mkdir(exist_ok=True)
    return d


def _copy(src, dst):
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(src.read_bytes())
    return dst


def test_index_dtypes_match_the_schema(tmp_path):
    log = tmp_path / "h.log"
    write_camera_log(log, 2)
    extract([log], tmp_path / "frames", ExtractConfig(every_nth=1), progress=False)
    idx = pd.read_parquet(tmp_path / "frames" / "index.parquet")
    assert idx["timestamp_ns"].dtype == np.int64 and idx["width"].dtype == np.int32


SHARED = Path(__file__).resolve().parents[1].parent / "shared"
needs_shared = pytest.mark.skipif(not (SHARED / "data").is_dir(), reason="../shared/data (real fixture files) is not here")


@needs_shared
def test_real_mcap_files_fail_extraction_with_the_file_named(tmp_path):
    files = sorted((SHARED / "data" / "formats" / "mcap").rglob("*.mcap"))
    assert len(files) >= 14
    for f in files:
        with pytest.raises(InputError, match=re.escape(str(f)) + ": (no image channel|.*no channels|corrupt MCAP)"):
            extract([f], tmp_path / "frames", ExtractConfig(), progress=False)
        assert not (tmp_path / "frames").exists()


@needs_shared
def test_real_nao_frames_from_an_image_folder(tmp_path):
    folder = SHARED / "data" / "spl-roboeireann"
    result = extract([folder], tmp_path / "frames", ExtractConfig(), progress=False)
    store = FramesStore(tmp_path / "frames")
    assert result.frames == len(store) == 291
    assert set(zip(store.index["width"], store.index["height"])) == {(640, 480)}
    meta, rgb = next(store.frames())
    original = imaging.decode_compressed((folder / meta["original_name"]).read_bytes())
    np.testing.assert_array_equal(rgb, original)  # the store is lossless
