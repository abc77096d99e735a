"""Full-frame detection: candidate generators, window geometry, detect on frames with a ball at a
known place, NMS, the command's outputs, bad input."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pandas as pd
import pytest
import torch
from test_frame_eval import labels_table

from pipeline import schema, store
from pipeline.checkpoints import save_checkpoint
from pipeline.detect import detect_frames, run_detect
from pipeline.inference import (
    TorchScorer,
    circle_nms,
    crop_windows,
    detect_frame,
    load_scorer,
    predict_windows,
    recentred_windows,
    score_windows,
)
from pipeline.errors import InputError
from pipeline.frame_eval import frame_ap
from pipeline.frames import iter_frames
from pipeline.metrics import circle_iou
from pipeline.models import BallDetector, BallProposer, ModelConfig, ProposalTask, ProposerConfig, split_state
from pipeline.models.task import DetectionTask
from pipeline.params import build
from pipeline.proposals import ClassicalProposals, DetectConfig, SlidingProposals, make_generator
from pipeline.windows import ball_window, crop

BALL = (212.0, 141.0, 11.0)  # cx, cy, r of the ball in the synthetic frame



def _draw_ball(img: np.ndarray, cx: float, cy: float, r: float) -> None:
    h, w = img.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    d2 = (xx - cx) ** 2 + (yy - cy) ** 2
    img[d2 < r * r] = 235
    img[d2 < (r / 3) ** 2] = 25  # the black patch in the middle


def make_frame(seed: int = 0, ball=BALL, size=(320, 240)) -> np.ndarray:
    """A field frame: noisy green carpet, a white line, and the ball (white disc, dark centre)."""
    rng = np.random.default_rng(seed)
    w, h = size
    img = np.zeros((h, w, 3), np.float32) + np.array([40, 140, 50])
    img[:, 60:64] = 230  # a field line
    if ball is not None:
        _draw_ball(img, *ball)
    img += rng.normal(0, 5, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def _training_patches(n: int, rng: np.random.Generator, size: int = 32):
    """Balls (at patches' share and offset jitter) and no-balls (plain, a line, a half line)."""
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    images, labels, xyr = [], [], []
    for i in range(n):
        img = np.zeros((size, size, 3), np.float32) + np.array([40, 140, 50]) * rng.uniform(0.8, 1.2)
        if i % 2:
            rr = size * 0.25 * rng.uniform(0.7, 1.3)
            cx, cy = size / 2 + rng.uniform(-0.2, 0.2, 2) * size
            d2 = (xx - cx) ** 2 + (yy - cy) ** 2
            img[d2 < rr * rr] = 235
            img[d2 < (rr / 3) ** 2] = 25
            labels.append(1)
            xyr.append((cx / size, cy / size, rr / size))
        else:
            if i % 4 == 0:
                col = int(rng.integers(0, size - 4))
                img[:, col:col + int(rng.integers(2, 8))] = 230
            labels.append(0)
            xyr.append((np.nan, np.nan, np.nan))
        img += rng.normal(0, 5, img.shape)
        images.append(np.clip(img, 0, 255).astype(np.uint8))
    x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float()
    return x, {"label": torch.tensor(labels), "xyr": torch.tensor(np.array(xyr), dtype=torch.float32)}


@pytest.fixture(scope="module")
def trained():
    """A detector trained for a few hundred steps on synthetic patches (a few seconds)."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    detector = BallDetector(ModelConfig())
    task = DetectionTask()
    images, labels = _training_patches(512, rng)
    opt = torch.optim.Adam(detector.parameters(), lr=1e-3)
    generator = torch.Generator().manual_seed(0)
    detector.train()
    for _ in range(150):
        idx = torch.randint(0, len(images), (32,), generator=generator)
        batch = {k: v[idx] for k, v in labels.items()}
        loss, _ = task.loss(detector(images[idx]), task.targets(images[idx], batch))
        opt.zero_grad()
        loss.backward()
        opt.step()
    torch.set_num_threads(threads)
    return detector.eval()


def _windows_around(windows: np.ndarray, ball) -> np.ndarray:
    """Windows holding the ball's centre in their inner part at about the trained scale."""
    cx, cy, r = ball
    side = windows[:, 2]
    x, y = (cx - windows[:, 0]) / side, (cy - windows[:, 1]) / side
    share = 2 * r / side
    return windows[(x > 0.2) & (x < 0.8) & (y > 0.2) & (y < 0.8) & (share > 0.3) & (share < 0.75)]


def test_both_generators_put_a_window_around_the_ball_and_count_candidates():
    rgb = make_frame()
    classical = ClassicalProposals(max_candidates=24)
    windows = classical(rgb)
    assert 0 < len(windows) <= 24 and windows.shape[1] == 3
    assert len(_windows_around(windows, BALL)) >= 1
    blobs = classical.blobs(rgb)
    assert math.hypot(blobs[0, 0] - BALL[0], blobs[0, 1] - BALL[1]) < BALL[2]  # the ball is the strongest blob
    sliding = SlidingProposals([0.1, 0.2], 0.5)
    grid = sliding(rgb)
    assert len(_windows_around(grid, BALL)) >= 1
    # 24 px windows at a 12 px step, 48 at 24; the last row / column aligned to the frame edge.
    assert len(grid) == 26 * 19 + 13 * 9
    assert grid[:, 0].max() + grid[grid[:, 0].argmax(), 2] == 320
    assert ((grid[:, 0] >= 0) & (grid[:, 1] >= 0) & (grid[:, 0] + grid[:, 2] <= 320)
            & (grid[:, 1] + grid[:, 2] <= 240)).all()
    assert make_generator(DetectConfig(proposals="sliding")).name == "sliding"
    assert make_generator(DetectConfig(proposals="classical")).name == "classical"


def test_learned_proposals_come_from_a_trained_proposer_checkpoint(tmp_path):
    """A proposer trained (briefly) on frames like make_frame's finds their ball; detect loads it
    from its checkpoint, and a missing or wrong checkpoint is a clear error."""
    torch.manual_seed(0)
    frames = [make_frame(seed) for seed in range(8)]
    images = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2)
    balls = torch.tensor([[list(BALL)]] * len(frames), dtype=torch.float32)
    proposer = BallProposer(ProposerConfig(input_size=(320, 240)))
    task = ProposalTask(zoom_min=1.0, zoom_max=1.0)
    opt = torch.optim.Adam(proposer.parameters(), 1e-2)
    for _ in range(40):
        loss, _ = task.loss(proposer(images), task.targets(images, {"balls": balls}))
        opt.zero_grad()
        loss.backward()
        opt.step()
    path = tmp_path / "proposer.pt"
    save_checkpoint(path, kind="proposer", extractor_state=proposer.state_dict(), config=proposer.config)
    generator = make_generator(DetectConfig(proposals="learned", proposer=str(path), max_candidates=8), 0.625)
    assert generator.name == "learned"
    windows = generator(make_frame(99))
    assert 0 < len(windows) <= 8 and len(_windows_around(windows, BALL)) >= 1
    circles, prob = generator.circles(make_frame(99))
    assert math.hypot(circles[0, 0] - BALL[0], circles[0, 1] - BALL[1]) < BALL[2]  # the best peak is the ball
    assert (np.diff(prob) <= 0).all()
    with pytest.raises(InputError, match=r"nowhere\.pt: no proposer checkpoint .*dvc repro proposer"):
        make_generator(DetectConfig(proposals="learned", proposer=str(tmp_path / "nowhere.pt")))
    detector = BallDetector(ModelConfig())
    extractor, heads = split_state(detector)
    save_checkpoint(tmp_path / "detector.pt", kind="detector", extractor_state=extractor, heads_state=heads,
                    config=detector.config)
    with pytest.raises(InputError, match=r"detector\.pt: a 'detector' checkpoint, not a proposer's"):
        make_generator(DetectConfig(proposals="learned", proposer=str(tmp_path / "detector.pt")))
    with pytest.raises(InputError, match=r"proposer\.pt: a 'proposer' checkpoint, not a detector's"):
        load_scorer(path)


def test_classical_proposals_rank_a_ball_on_a_line_above_field_speckles():
    # The real-frame failure: a ball with a white centre (patches off-centre) lying on a line,
    # and dozens of small dark speckles on the carpet. Ranked by dark pixels at the blob's centre,
    # the speckles came first and the ball fell out of the candidate budget; the ball evidence
    # of the classical labeller (refined circle, pentagon pattern) puts it first.
    rng = np.random.default_rng(3)
    h, w = 480, 640
    img = np.zeros((h, w, 3), np.float32) + np.array([40, 140, 50])
    img[300:312, :] = 230  # a line under the ball
    cx, cy, r = 320.0, 290.0, 30.0
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    img[(xx - cx) ** 2 + (yy - cy) ** 2 < r * r] = 235
    for k in range(5):  # pentagons on a ring at 0.6 r
        a = 2 * np.pi * k / 5
        img[(xx - cx - 0.6 * r * np.cos(a)) ** 2 + (yy - cy - 0.6 * r * np.sin(a)) ** 2 < (0.22 * r) ** 2] = 20
    for x, y in rng.uniform([20, 20], [w - 20, h - 20], (60, 2)):
        if math.hypot(x - cx, y - cy) > 3 * r:
            img[int(y) - 3:int(y) + 3, int(x) - 3:int(x) + 3] = (90, 30, 30)
    rgb = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
    blobs = ClassicalProposals(max_candidates=48).blobs(rgb)
    assert math.hypot(blobs[0, 0] - cx, blobs[0, 1] - cy) < 0.3 * r and abs(blobs[0, 2] - r) < 0.3 * r


def test_windows_are_placed_and_cut_as_the_patches_stage_does():
    rgb = make_frame()
    # Inside the frame: centred. At the border: moved inside, the centre kept off the window's edge.
    assert ball_window(100, 100, 40, 320, 240) == (80, 80)
    assert ball_window(3, 120, 40, 320, 240) == (0, 100)  # moved inside: the ball sits at 3 / 40 of it
    assert ball_window(1, 120, 40, 320, 240) == (pytest.approx(1 - 0.05 * 40), 100)  # not past 0.05 of the side
    windows = np.array([[10.5, 20.25, 40.0], [-5.0, 200.0, 64.0], [100.0, 100.0, 16.0]])
    patches = crop_windows(rgb, windows, 32)
    for p, (x, y, s) in zip(patches, windows):
        assert np.array_equal(p, crop(rgb, x, y, s, 32))


def test_detections_map_window_coordinates_back_to_the_frame():
    """A real (untrained) detector: every candidate's circle is window + xyr x side."""
    torch.manual_seed(3)
    scorer = TorchScorer(BallDetector(ModelConfig()))
    rgb = make_frame()
    windows = np.array([[10.0, 20.0, 40.0], [150.0, 90.0, 80.0], [300.0, 200.0, 30.0]])
    found = score_windows(scorer, rgb, windows, DetectConfig(score_threshold=0.0, nms_iou=1.0, batch_size=2))
    prob, xyr = scorer(crop_windows(rgb, windows, 32))
    order = np.argsort(-prob, kind="stable")
    assert np.allclose(found["score"], prob[order])
    expect = windows[order, :2] + xyr[order, :2] * windows[order, 2:]
    assert np.allclose(np.stack([found["cx"], found["cy"]], 1), expect, atol=1e-4)
    assert np.allclose(found["r"], xyr[order, 2] * windows[order, 2], atol=1e-4)
    assert np.allclose(found["window_size"], windows[order, 2])


def test_the_refine_pass_rescores_windows_recentred_at_the_trained_scale():
    torch.manual_seed(3)
    scorer = TorchScorer(BallDetector(ModelConfig()))
    rgb = make_frame()
    windows = np.array([[10.0, 20.0, 40.0], [150.0, 90.0, 80.0], [190.0, 120.0, 48.0]])
    config = DetectConfig(score_threshold=0.0, nms_iou=1.0)
    first = score_windows(scorer, rgb, windows, config)
    recentred = recentred_windows(first, 320, 240, 0.5)
    # Centred on each circle (inside the frame where it fits), side 2 r / ball_share.
    assert np.allclose(recentred[:, 2], np.clip(4 * np.maximum(first["r"], 1), 8, 320))
    corner, side = recentred[:, :2], recentred[:, 2:]
    inside = (corner > 0).all(1) & (corner + side < [320, 240]).all(1)
    centres = np.stack([first["cx"], first["cy"]], 1)
    assert inside.any() and np.allclose(corner[inside] + side[inside] / 2, centres[inside])
    refined = detect_frame(scorer, rgb, windows, DetectConfig(score_threshold=0.0, nms_iou=1.0, refine_passes=1),
                           0.5)
    # Each detection: the mean of its two views (first window, re-centred window).
    prob, circles = predict_windows(scorer, rgb, recentred, 64)
    mean_prob = (first["score"] + prob) / 2
    mean_circle = (np.stack([first["cx"], first["cy"], first["r"]], 1) + circles) / 2
    order = np.argsort(-mean_prob, kind="stable")
    assert np.allclose(refined["score"], mean_prob[order])
    assert np.allclose(np.stack([refined["cx"], refined["cy"], refined["r"]], 1), mean_circle[order])
    assert np.allclose(refined["window_size"], recentred[order, 2])
    none = detect_frame(scorer, rgb, windows, DetectConfig(score_threshold=0.0, nms_iou=1.0, refine_passes=0))
    assert np.allclose(none["score"], first["score"])


@pytest.mark.parametrize("generator", ["classical", "sliding"])
def test_detect_finds_the_ball(trained, generator):
    config = DetectConfig(proposals=generator, sliding_scales=[0.1, 0.2], score_threshold=0.3)
    frames = [({"frame_id": "f0", "source": "s", "camera": "upper"}, make_frame(1)),
              ({"frame_id": "f1", "source": "s", "camera": "upper"}, make_frame(2, ball=None))]
    result = detect_frames(trained, frames, config)
    assert list(result.frames["frame_id"]) == ["f0", "f1"]
    assert (result.frames["candidates"] > 0).all() and result.generator == generator
    det = result.detections
    assert list(det.columns) == schema.DETECTIONS.names
    best = det[det["frame_id"] == "f0"].iloc[0]
    assert best["score"] > 0.5
    iou = circle_iou([[best["cx"], best["cy"], best["r"]]], [BALL])[0, 0]
    assert math.hypot(best["cx"] - BALL[0], best["cy"] - BALL[1]) < 0.5 * BALL[2] and iou > 0.5, best
    # NMS left one confident detection per ball (a window seeing a sliver of the ball may add a weak
    # one beside it), and the frame without a ball has at most weak ones.
    near = det[(det["frame_id"] == "f0") & (np.hypot(det["cx"] - BALL[0], det["cy"] - BALL[1]) < 2 * BALL[2])]
    assert (near["score"] >= 0.5).sum() == 1
    assert (det.loc[det["frame_id"] == "f1", "score"] < best["score"]).all()
    m = frame_ap(det, labels_table([("f0", *BALL)]), result.frames["frame_id"])
    assert m["ap50"] > 0.5 and m["frames"] == 2 and m["balls"] == 1


def test_circle_nms_keeps_the_best_of_overlapping_circles():
    circles = np.array([[10, 10, 5], [11, 10, 5], [40, 40, 5], [10, 10, 5.2], [60, 60, 10], [65, 60, 3]], float)
    scores = np.array([0.5, 0.9, 0.3, 0.9, 0.8, 0.85])
    # 3 and 0 overlap the stronger 1; 4 holds the centre of the stronger 5 (IoU only 0.09): dropped too.
    assert list(circle_nms(circles, scores, 0.3)) == [1, 5, 2]
    far = np.array([[10, 10, 5], [20, 10, 5]], float)  # IoU 0, centres outside each other
    assert list(circle_nms(far, np.array([0.2, 0.4]), 0.3)) == [1, 0]
    assert len(circle_nms(np.zeros((0, 3)), np.zeros(0), 0.3)) == 0


def test_run_detect_on_an_image_folder_writes_tables_overlays_and_video(trained, tmp_path):
    folder = tmp_path / "images"
    folder.mkdir()
    names = ["upper_000000.png", "alfie_lm_ball_line0001.jpg", "near goal.png"]  # SimRobot's and others
    for i, name in enumerate(names):
        cv2.imwrite(str(folder / name), cv2.cvtColor(make_frame(i + 5), cv2.COLOR_RGB2BGR))
    frames = list(iter_frames([folder]))
    assert len(frames) == 3 and frames[0][1].shape == (240, 320, 3)
    ids = [m["frame_id"] for m, _ in frames]
    labels = labels_table([(i, *BALL) for i in ids])
    store.write_table(tmp_path / "labels.parquet", labels, schema.LABELS)
    extractor, heads = split_state(trained)
    save_checkpoint(tmp_path / "model.pt", kind="detector", extractor_state=extractor, heads_state=heads,
                    config=trained.config)
    out = tmp_path / "out"
    result = run_detect(tmp_path / "model.pt", [folder], out, DetectConfig(proposals="classical"), draw_overlays=True, video=True,
                        labels=tmp_path / "labels.parquet", metrics_path=tmp_path / "metrics.json", progress=False)
    det = store.read_table(out / "detections.parquet", schema.DETECTIONS)
    assert len(det) == len(result.detections) and set(det["frame_id"]) <= set(ids)
    assert sorted(p.stem for p in (out / "overlays").glob("*.png")) == sorted(ids)
    assert (out / "video").glob("*.mp4") and all(p.stat().st_size > 0 for p in (out / "video").glob("*.mp4"))
    per_frame = pd.read_csv(out / "frames.csv")
    assert list(per_frame["frame_id"]) == ids and (per_frame["candidates"] > 0).all()
    # An image folder's frames are named by their files (a person checking a miss opens that file).
    assert ids == ["images_alfie_lm_ball_line0001", "images_near-goal", "images_upper_000000"]
    assert list(per_frame["original_name"]) == ["alfie_lm_ball_line0001.jpg", "near goal.png", "upper_000000.png"]
    # No wall-clock time in what is written: a re-run writes the same files (dvc.lock stays put).
    assert "seconds" not in per_frame and "frames_per_second" not in (out / "summary.json").read_text()
    # With labels, each frame's outcome as drawn: one ball each.
    assert (per_frame["balls"] == 1).all() and (per_frame["hits"] + per_frame["misses"] == 1).all()
    assert result.metrics["ap50"] > 0.5 and result.metrics["balls"] == 3
    assert "full-frame ball AP@0.5" in result.summary().splitlines()[0]  # the headline comes first
    import json

    assert json.loads((tmp_path / "metrics.json").read_text())["full_frame"]["balls"] == 3
    # The same frames from a frames store, selected by frame id, give the same detections.
    from pipeline.extract import extract
    from pipeline.frames import ExtractConfig

    extract([folder], tmp_path / "frames", ExtractConfig(), progress=False)
    again = run_detect(tmp_path / "model.pt", [tmp_path / "frames"], tmp_path / "out2", DetectConfig(proposals="classical"),
                       frame_ids=ids[:2], progress=False)
    assert list(again.frames["frame_id"]) == ids[:2]
    # The store's frames keep their file names and capture times in frames.csv.
    stored = pd.read_csv(tmp_path / "out2" / "frames.csv")
    assert list(stored["original_name"]) == ["alfie_lm_ball_line0001.jpg", "near goal.png"]
    index = store.FramesStore(tmp_path / "frames").index.set_index("frame_id")
    assert list(stored["timestamp_ns"]) == [int(index.loc[i, "timestamp_ns"]) for i in ids[:2]]
    a = result.detections[result.detections["frame_id"].isin(ids[:2])].reset_index(drop=True)
    pd.testing.assert_frame_equal(a, again.detections.reset_index(drop=True))


def test_labels_from_an_annotation_export_match_frames_by_file_name(trained, tmp_path):
    # A YOLO export of two of three images (the third is unlabelled: unknown, so not scored),
    # matched to the image folder's frames by file name as import-labels matches them.
    from pipeline.annotations import Box, ImageAnnotations, write
    from pipeline.frame_eval import FrameTruth
    from pipeline.fullframe import read_detect_metrics

    folder = tmp_path / "images"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"shot_{i}.png"), cv2.cvtColor(make_frame(i + 5), cv2.COLOR_RGB2BGR))
    cx, cy, r = BALL
    images = [ImageAnnotations(f"images/shot_{i}.png", [Box("ball", cx - r, cy - r, cx + r, cy + r),
                                                         Box("goalpost", 5, 5, 20, 100)], 320, 240)
              for i in range(2)]
    write("yolo", tmp_path / "export", images, ["ball", "goalpost"])
    extractor, heads = split_state(trained)
    save_checkpoint(tmp_path / "model.pt", kind="detector", extractor_state=extractor, heads_state=heads,
                    config=trained.config)
    result = run_detect(tmp_path / "model.pt", [folder], tmp_path / "out", DetectConfig(proposals="classical"), labels=tmp_path / "export",
                        metrics_path=tmp_path / "m.json", progress=False, name="made frames")
    assert len(result.frames) == 3
    assert result.metrics["frames"] == 2 and result.metrics["frames_processed"] == 3
    assert result.metrics["balls"] == 2 and result.metrics["ap50"] > 0.5  # goalposts are ignored (class map)
    (entry,) = read_detect_metrics([tmp_path / "m.json", tmp_path / "absent.json"])
    assert entry["name"] == "made frames" and entry["full_frame"]["balls"] == 2
    # The same through a LABELS table counts every processed frame.
    truth = FrameTruth(tmp_path / "export")
    list(truth.follow(iter_frames([folder])))
    assert len(truth.table()) == 2 and set(truth.table()["cls"]) == {"ball"}
    with pytest.raises(InputError, match="no such labels file"):
        FrameTruth(tmp_path / "nope")


def test_detect_cli_chosen_model_and_optional_sets(trained, tmp_path, monkeypatch):
    from pipeline.cli import main

    extractor, heads = split_state(trained)
    ckpt = tmp_path / "best.pt"
    save_checkpoint(ckpt, kind="detector", extractor_state=extractor, heads_state=heads, config=trained.config)
    (tmp_path / "results.json").write_text(json.dumps({"best": {"checkpoint": str(ckpt), "run": "r"}}))
    folder = tmp_path / "images"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), cv2.cvtColor(make_frame(1), cv2.COLOR_RGB2BGR))
    monkeypatch.chdir(tmp_path)
    (tmp_path / "params.yaml").write_text("detect: {proposals: classical}")
    assert main(["--quiet", "detect", "--chosen", "results.json", "--input", "images", "--out", "out"]) == 0
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["model"] == str(ckpt)
    # An optional evaluation set this machine lacks: a 'skipped' entry, not an error ...
    assert main(["--quiet", "detect", "--chosen", "results.json", "--input", "absent", "--labels", "absent2",
                 "--out", "skip", "--metrics", "skip.json", "--name", "real", "--skip-missing"]) == 0
    assert "absent" in json.loads((tmp_path / "skip.json").read_text())["skipped"]
    # ... and without --skip-missing, an error naming the path.
    assert main(["--quiet", "detect", "--chosen", "results.json", "--input", "absent", "--out", "x"]) == 1


def test_split_frame_ids(tmp_path):
    from pipeline.store import split_frame_ids

    path = tmp_path / "manifest.csv"
    pd.DataFrame({"patch_id": ["p0", "p1", "p2"], "frame_id": ["f0", "f0", "f1"], "group": "g",
                  "condition": "c", "label": [1, 0, 0], "split": ["test", "test", "val"]}).to_csv(path, index=False)
    assert split_frame_ids(path, "test") == {"f0"}
    with pytest.raises(InputError, match=r"manifest\.csv: no frames in split 'train'"):
        split_frame_ids(path, "train")


def test_bad_input_names_the_file(tmp_path):
    with pytest.raises(InputError, match=r"missing\.pt: no such model \(a checkpoint"):
        load_scorer(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"junk")
    with pytest.raises(InputError, match=r"junk\.pt: not a checkpoint"):
        load_scorer(junk)
    bad_onnx = tmp_path / "bad.onnx"
    bad_onnx.write_bytes(b"junk")
    with pytest.raises(InputError, match=r"bad\.onnx: not a loadable ONNX model"):
        load_scorer(bad_onnx)
    torch.manual_seed(0)
    d = BallDetector(ModelConfig())
    extractor, heads = split_state(d)
    save_checkpoint(tmp_path / "m.pt", kind="detector", extractor_state=extractor, heads_state=heads, config=d.config)
    with pytest.raises(InputError, match=r"nowhere: no such file or folder"):
        run_detect(tmp_path / "m.pt", [tmp_path / "nowhere"], tmp_path / "out", DetectConfig(), progress=False)
    assert not (tmp_path / "out").exists()


def test_detect_config_validates_through_params():
    assert build(DetectConfig, {"proposals": "sliding", "sliding_scales": [0.1, 1]}, "detect").proposals == "sliding"
    from pipeline.errors import ParamsError

    with pytest.raises(ParamsError, match=r"detect\.proposals: must be one of") as e:
        build(DetectConfig, {"proposals": "yolo", "nms_iou": 0, "batch_size": 0}, "detect")
    assert "detect.nms_iou" in str(e.value) and "detect.batch_size" in str(e.value)


def test_prelabel_backend_detector_labels_the_balls_a_trained_model_finds(trained, tmp_path, monkeypatch,
                                                                           capsys):
    """Model in the loop: `prelabel --backend detector --weights MODEL` over a frames store gives
    ball rows at the balls, with their circles, named by the weights' hash."""
    from pipeline.cli import main
    from pipeline.extract import extract
    from pipeline.frames import ExtractConfig

    extractor, heads = split_state(trained)
    save_checkpoint(tmp_path / "model.pt", kind="detector", extractor_state=extractor, heads_state=heads,
                    config=trained.config)
    folder = tmp_path / "shots"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"a{i}.png"), cv2.cvtColor(make_frame(i), cv2.COLOR_RGB2BGR))
    extract([folder], tmp_path / "frames", ExtractConfig(), progress=False)
    monkeypatch.chdir(tmp_path)
    # Detect's learned proposer is trained after prelabel, from its labels: prelabel's own candidates (classical).
    (tmp_path / "params.yaml").write_text("detect: {proposals: learned, proposer: later.pt}\n"
                                          "patches: {ball_share: 0.5}\nprelabel: {score_threshold: 0.5}\n")
    assert main(["--quiet", "prelabel", "--frames", "frames", "--out", "pseudo.parquet", "--backend", "detector",
                 "--weights", "model.pt"]) == 0
    labels = store.read_table(tmp_path / "pseudo.parquet", schema.LABELS)
    assert set(labels["cls"]) == {"ball"} and labels["frame_id"].nunique() == 3
    assert set(labels["backend"]) == {"detector"} and labels["backend_version"].str.startswith("model.pt ").all()
    assert labels["backend_version"].str.endswith("classical candidates").all()
    best = labels.sort_values("score").groupby("frame_id").tail(1)
    assert (np.hypot(best["cx"] - BALL[0], best["cy"] - BALL[1]) < BALL[2]).all()
    assert (labels["score"] >= 0.5).all()
    assert main(["--quiet", "prelabel", "--frames", "frames", "--out", "x.parquet", "--backend", "detector",
                 "--weights", "absent.onnx"]) == 1
    (tmp_path / "params.yaml").write_text("detect: {proposals: learned, proposer: later.pt}\n"
                                          "patches: {ball_share: 0.5}\nprelabel: {proposals: learned}\n")
    capsys.readouterr()
    assert main(["--quiet", "prelabel", "--frames", "frames", "--out", "x.parquet", "--backend", "detector",
                 "--weights", "model.pt"]) == 1
    assert "later.pt" in capsys.readouterr().err
    assert not (tmp_path / "x.parquet").exists()
