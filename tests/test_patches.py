"""Stage ``patches``: geometry of positives, negatives away from balls, bad label tables."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import imaging, schema
from pipeline.errors import InputError
from pipeline.extract import extract
from pipeline.frames import ExtractConfig
from pipeline.patches import patches_stage
from pipeline.patchset import (
    PatchesConfig,
    check_labels,
    cut_frame,
    frame_balls,
    frame_robots,
    patch_pixels,
    read_patches,
)
from pipeline.store import FramesStore, write_table
from pipeline.windows import hard_candidates

META = {"frame_id": "f_upper_000001", "source": "f", "camera": "upper", "condition": "indoor"}


def ball_frame(cx: float, cy: float, r: float, size=(480, 640)) -> np.ndarray:
    """Green frame with a white disc whose left half is black: position and radius are visible."""
    img = np.zeros((*size, 3), np.uint8)
    img[:] = (40, 140, 40)
    yy, xx = np.mgrid[0:size[0], 0:size[1]]
    inside = (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 <= r * r
    img[inside] = 255
    img[inside & (xx + 0.5 < cx)] = 0
    return img


def frame_cut(rgb, labels, config, rng):
    balls, origins = frame_balls(labels).get(META["frame_id"], (np.zeros((0, 7)), []))
    return cut_frame(META, rgb, balls, origins, config, rng, robots=frame_robots(labels).get(META["frame_id"]))


def label_rows(balls, origin="pseudo"):
    rows = [{"frame_id": META["frame_id"], "cls": "ball", "x1": cx - r, "y1": cy - r, "x2": cx + r, "y2": cy + r,
             "cx": cx, "cy": cy, "r": r, "score": 1.0, "backend": "test", "backend_version": "0", "origin": origin}
            for cx, cy, r in balls]
    return pd.DataFrame(rows, columns=schema.LABELS.names)


def test_positive_geometry_matches_the_ball(tmp_path):
    cx, cy, r = 300.0, 200.0, 20.0
    rgb = ball_frame(cx, cy, r)
    config = PatchesConfig(positives_per_ball=1, negatives_per_frame=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        [row] = frame_cut(rgb, label_rows([(cx, cy, r)]), config, rng)
        side = row["window_size"]
        assert row["label"] == 1 and not row["cut_by_border"]
        assert row["x"] == pytest.approx((cx - row["window_x"]) / side)
        assert row["r"] == pytest.approx(r / side)
        share = 2 * row["r"]
        assert config.ball_share * 0.7 - 1e-9 <= share <= config.ball_share * 1.3 + 1e-9
        # The pixels agree: the disc is bright/dark where (x, y, r) says, carpet outside.
        patch = patch_pixels(row).astype(int)
        s = row["size"]
        px, py, pr = row["x"] * s, row["y"] * s, row["r"] * s
        assert patch[int(py), min(s - 1, int(px + pr * 0.5))].min() > 200  # right half: white
        assert patch[int(py), max(0, int(px - pr * 0.5))].max() < 60  # left half: black
        corner = (0 if px > s / 2 else s - 1, 0 if py > s / 2 else s - 1)
        if math.hypot(corner[0] - px, corner[1] - py) > pr + 2:
            assert tuple(patch[corner[1], corner[0]]) == (40, 140, 40)


def test_every_ball_gives_positives_per_ball_jittered_windows():
    balls = [(300.0, 200.0, 20.0), (100.0, 400.0, 10.0)]
    rgb = ball_frame(*balls[0])
    rows = frame_cut(rgb, label_rows(balls), PatchesConfig(positives_per_ball=5, negatives_per_frame=0),
                     np.random.default_rng(4))
    assert len(rows) == 10 and len({r["patch_id"] for r in rows}) == 10
    for k, (cx, cy, r) in enumerate(balls):
        mine = rows[5 * k:5 * k + 5]
        assert len({(m["window_x"], m["window_y"], m["window_size"]) for m in mine}) == 5
        for m in mine:  # each window holds its ball where (x, y, r) says
            side = m["window_size"]
            assert m["window_x"] + m["x"] * side == pytest.approx(cx) and m["r"] * side == pytest.approx(r)


def test_edge_windows_hold_the_ball_centre_near_one_edge_and_off_they_change_nothing():
    ball = (300.0, 200.0, 20.0)
    rgb = ball_frame(*ball)
    rows = frame_cut(rgb, label_rows([ball]), PatchesConfig(positives_per_ball=32, negatives_per_frame=0,
                                                            edge_share=1.0), np.random.default_rng(2))
    edges = []
    for m in rows:
        assert m["window_x"] + m["x"] * m["window_size"] == pytest.approx(ball[0])  # (x, y, r) still true
        distance = {"left": m["x"], "right": 1 - m["x"], "top": m["y"], "bottom": 1 - m["y"]}
        edge = min(distance, key=distance.get)
        assert 0.05 - 1e-9 <= distance[edge] <= 0.3 + 1e-9, m
        edges.append(edge)
    assert set(edges) == {"left", "right", "top", "bottom"}
    # edge_share 0 draws no extra random numbers (one share, two offsets per window), so the
    # patches of a study without it stay exactly what they were; the centres stay within +-0.2.
    rng = np.random.default_rng(3)
    off = frame_cut(rgb, label_rows([ball]), PatchesConfig(positives_per_ball=4, negatives_per_frame=0), rng)
    reference = np.random.default_rng(3)
    reference.uniform(size=3 * 4)
    assert rng.uniform() == reference.uniform()
    assert all(0.3 - 1e-9 <= r["x"] <= 0.7 + 1e-9 and 0.3 - 1e-9 <= r["y"] <= 0.7 + 1e-9 for r in off)


def test_hard_negatives_start_at_robots_feet_and_keep_off_the_ball():
    rgb = ball_frame(500.0, 300.0, 12.0)
    labels = label_rows([(500.0, 300.0, 12.0)])
    robot = {**labels.iloc[0].to_dict(), "cls": "robot", "x1": 100.0, "y1": 100.0, "x2": 180.0, "y2": 400.0,
             "cx": math.nan, "cy": math.nan, "r": math.nan}
    labels = pd.concat([labels, pd.DataFrame([robot])], ignore_index=True)
    config = PatchesConfig(positives_per_ball=1, negatives_per_frame=4, hard_fraction=0.5, max_overlap=0.0)
    rows = frame_cut(rgb, labels, config, np.random.default_rng(5))
    hard = [r for r in rows if r["kind"] == "hard"]
    feet = hard[0]  # one robot: its feet come first, then the blobs
    centre = (feet["window_x"] + feet["window_size"] / 2, feet["window_y"] + feet["window_size"] / 2)
    assert 100 - 30 <= centre[0] <= 180 + 30 and 300 <= centre[1] <= 400 + 40
    assert feet["window_size"] <= 2 * 0.25 * 80 / (config.ball_share * (1 - config.share_jitter)) + 1e-6
    for r in rows[1:]:
        x0, y0, s = r["window_x"], r["window_y"], r["window_size"]
        assert x0 + s <= 488 or x0 >= 512 or y0 + s <= 288 or y0 >= 312


def test_ball_cut_by_the_border_is_flagged_and_the_window_stays_inside():
    rgb = ball_frame(5.0, 100.0, 15.0)
    one = PatchesConfig(positives_per_ball=1, negatives_per_frame=0)
    [row] = frame_cut(rgb, label_rows([(5.0, 100.0, 15.0)]), one, np.random.default_rng(1))
    assert row["cut_by_border"] and row["window_x"] == 0.0
    assert 0 < row["x"] < 0.5


def test_ball_centre_outside_the_frame_stays_inside_its_patch():
    rgb = ball_frame(-6.0, 100.0, 15.0)  # a third of the ball visible at the left border
    one = PatchesConfig(positives_per_ball=1, negatives_per_frame=0)
    for seed in range(20):
        [row] = frame_cut(rgb, label_rows([(-6.0, 100.0, 15.0)]), one, np.random.default_rng(seed))
        assert row["cut_by_border"] and row["window_x"] < -6.0
        assert 0.05 - 1e-9 <= row["x"] <= 0.95 and 0 < row["y"] < 1
        beyond = int(-row["window_x"] / row["window_size"] * 32) - 1  # patch columns left of the frame
        outside = patch_pixels(row)[:, :beyond].astype(int)
        assert beyond >= 2 and np.abs(np.diff(outside, axis=1)).max() <= 1  # the frame's edge, replicated


def test_negatives_never_cover_a_ball():
    balls = [(100.0, 100.0, 12.0), (400.0, 300.0, 30.0), (600.0, 50.0, 8.0)]
    rgb = ball_frame(*balls[0])
    for x in (50, 250, 500):  # field lines and their crossings: where hard negatives come from
        rgb[:, x:x + 5] = 255
    for y in (150, 420):
        rgb[y:y + 5, :] = 255
    rows = frame_cut(rgb, label_rows(balls), PatchesConfig(negatives_per_frame=40, max_overlap=0.0),
                     np.random.default_rng(2))
    negatives = [r for r in rows if r["label"] == 0]
    kinds = [r["kind"] for r in negatives]
    assert len(negatives) == 40 and kinds.count("hard") >= 5 and kinds.count("random") >= 20
    for n in negatives:
        x0, y0, s = n["window_x"], n["window_y"], n["window_size"]
        for cx, cy, r in balls:
            assert x0 + s <= cx - r or x0 >= cx + r or y0 + s <= cy - r or y0 >= cy + r


def test_hard_negatives_sit_on_blobs_and_line_crossings_never_on_the_ball():
    rgb = ball_frame(320.0, 240.0, 15.0)  # the labelled ball: high contrast, so blobs lie on it too
    yy, xx = np.mgrid[0:480, 0:640]
    rgb[(xx - 150) ** 2 + (yy - 120) ** 2 <= 10 ** 2] = (20, 20, 20)  # a dark spot (a robot's foot)
    rgb[:, 500:505] = 255  # two field lines crossing at (502, 402)
    rgb[400:405, :] = 255
    candidates = hard_candidates(rgb)
    assert len(candidates) == 40 and (np.diff(candidates[:, 2]) != 0).any()  # several scales
    near = lambda x, y: candidates[np.hypot(candidates[:, 0] - x, candidates[:, 1] - y) <= 4]  # noqa: E731
    assert len(near(150, 120)) and len(near(502, 402))
    assert (np.hypot(candidates[:, 0] - 320, candidates[:, 1] - 240) <= 15).any()
    assert near(150, 120)[:, 2].max() > 8  # the spot at its own size, not only at its rim
    config = PatchesConfig(negatives_per_frame=40, hard_fraction=1.0, max_overlap=0.0)
    rows = frame_cut(rgb, label_rows([(320.0, 240.0, 15.0)]), config, np.random.default_rng(3))
    hard = [r for r in rows if r["kind"] == "hard"]
    assert len(hard) >= 20
    covers = lambda r, x, y: (r["window_x"] <= x <= r["window_x"] + r["window_size"]  # noqa: E731
                              and r["window_y"] <= y <= r["window_y"] + r["window_size"])
    assert any(covers(r, 150, 120) for r in hard) and any(covers(r, 502, 402) for r in hard)
    for r in hard:  # blobs lie on the ball, but no window may cover any of it
        x0, y0, side = r["window_x"], r["window_y"], r["window_size"]
        assert x0 + side <= 305 or x0 >= 335 or y0 + side <= 225 or y0 >= 255
    again = frame_cut(rgb, label_rows([(320.0, 240.0, 15.0)]), config, np.random.default_rng(3))
    assert [r["pixels"] for r in again] == [r["pixels"] for r in rows]  # deterministic for a seed


def test_cut_patches_end_to_end_and_deterministic(tmp_path):
    folder = tmp_path / "shots"
    folder.mkdir()
    balls = [(320.0, 240.0, 25.0), (100.0, 400.0, 10.0)]
    for i, ball in enumerate(balls):
        (folder / f"img{i}.png").write_bytes(imaging.encode_compressed(ball_frame(*ball), "png"))
    extract([folder], tmp_path / "frames", ExtractConfig(), progress=False)
    ids = FramesStore(tmp_path / "frames").index["frame_id"].tolist()
    labels = pd.concat([label_rows([b]).assign(frame_id=f) for f, b in zip(ids, balls)], ignore_index=True)
    write_table(tmp_path / "labels.parquet", labels, schema.LABELS)
    outs = []
    for run in range(2):
        out = tmp_path / f"patches{run}"
        result = patches_stage(tmp_path / "frames", tmp_path / "labels.parquet", out, PatchesConfig(), progress=False)
        outs.append((out / "patches.parquet").read_bytes())
    assert outs[0] == outs[1]
    table = read_patches(tmp_path / "patches0")
    config = PatchesConfig()
    assert result.counts["positive"] == 2 * config.positives_per_ball
    assert (table["label"] == 0).sum() == 2 * config.negatives_per_frame
    assert set(table["origin"]) == {"pseudo"} and (tmp_path / "patches0" / "contact_sheet.png").is_file()


def test_bad_label_tables_name_the_row():
    index = pd.DataFrame({"frame_id": [META["frame_id"]], "width": [640], "height": [480]})
    good = label_rows([(100.0, 100.0, 10.0)])
    check_labels(good, index, "labels.parquet")
    with pytest.raises(InputError, match=r"labels\.parquet: row 0: frame id 'nope' is not in the frames store"):
        check_labels(good.assign(frame_id="nope"), index, "labels.parquet")
    with pytest.raises(InputError, match="row 0: box has non-positive size"):
        check_labels(good.assign(x2=50.0), index, "labels.parquet")
    with pytest.raises(InputError, match=r"row 0: box .* lies outside its 640x480 image"):
        check_labels(good.assign(x2=700.0), index, "labels.parquet")


SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.mark.skipif(not (SHARED / "data").is_dir(), reason="../shared/data (real NAO frames) is not here")
def test_real_frames_labels_to_patches_every_positive_holds_its_ball(tmp_path):
    from pipeline.prelabel import PrelabelConfig, prelabel

    root = SHARED / "data" / "spl-roboeireann"
    extract([root / "images"], tmp_path / "frames", ExtractConfig(), progress=False)
    config = PrelabelConfig(backend="labels", labels_path=str(root / "labels"), score_threshold=0.0)
    prelabel(tmp_path / "frames", tmp_path / "labels.parquet", config, progress=False)
    config = PatchesConfig()
    patches_stage(tmp_path / "frames", tmp_path / "labels.parquet", tmp_path / "patches", config, progress=False)
    patches = read_patches(tmp_path / "patches")
    positives = patches[patches["label"] == 1]
    # every labelled ball of the dataset (none smaller than 2 px), positives_per_ball windows each
    assert len(positives) == 261 * config.positives_per_ball
    # The ball's centre lies inside its window, and the ball takes the configured share of it.
    assert positives["x"].between(0.05 - 1e-6, 0.95 + 1e-6).all() and positives["y"].between(0, 1).all()
    share = 2 * positives["r"]
    assert share.between(config.ball_share * (1 - config.share_jitter) - 1e-6,
                         config.ball_share * (1 + config.share_jitter) + 1e-6).all()
    # negatives_per_frame a frame, but a frame filled by a close ball may have no room left for one.
    n = config.negatives_per_frame
    assert 0.98 * n * 291 <= (patches["label"] == 0).sum() <= n * 291
