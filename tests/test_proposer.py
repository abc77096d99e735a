"""Stage proposer: frames, labels and a split manifest in; a proposer checkpoint and the
candidates' coverage out. Plus the coverage metric and the frame data it trains on."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
import yaml

from pipeline import imaging, metrics, schema
from pipeline.errors import InputError, ParamsError
from pipeline.extract import extract
from pipeline.frames import ExtractConfig
from pipeline.limits import problems_of
from pipeline.models import load_proposer
from pipeline.proposer import ProposerParams, load_config, proposer_stage
from pipeline.store import FramesStore, write_table
from pipeline.training import FrameData


def test_window_coverage_names_the_cause_of_each_miss():
    balls = np.array([[50.0, 50.0, 10.0], [200.0, 50.0, 10.0], [400.0, 300.0, 5.0]])
    windows = np.array([[25.0, 25.0, 32.0],   # holds ball 0's centre; diameter / side 20 / 32 = 0.625
                        [150.0, 0.0, 100.0],  # holds ball 1's centre at 0.2: too small a ball for it
                        [0.0, 0.0, 640.0]])   # holds everything, at a useless scale
    assert metrics.window_coverage(windows, balls, (0.44, 0.81)) == ["covered", "wrong_scale", "wrong_scale"]
    assert metrics.window_coverage(windows[:2], balls, (0.44, 0.81))[2] == "no_window"
    assert metrics.window_coverage(np.zeros((0, 3)), balls[:1], (0.44, 0.81)) == ["no_window"]
    summary = metrics.coverage_summary(balls[:, 2], ["covered", "wrong_scale", "no_window"])
    assert summary["balls"] == 3 and summary["coverage"] == pytest.approx(1 / 3)
    assert summary["by_radius"]["0-8"] == {"balls": 1, "coverage": 0.0, "covered": 0, "wrong_scale": 0,
                                           "no_window": 1}
    assert summary["by_radius"]["8-16"]["coverage"] == 0.5
    assert math.isnan(summary["by_radius"][">32"]["coverage"])


def test_frame_data_resizes_frames_and_scales_their_balls():
    frames = [("a", np.zeros((480, 640, 3), np.uint8)), ("b", np.full((240, 320, 3), (7, 8, 9), np.uint8)),
              ("c", np.zeros((480, 640, 3), np.uint8))]
    circles = {"a": np.array([[320.0, 240.0, 20.0], [10.0, 20.0, 4.0]]), "b": np.array([[100.0, 50.0, 8.0]])}
    data = FrameData.from_frames(frames, circles, (320, 240))
    assert data.images.shape == (3, 3, 240, 320) and data.images.dtype == torch.uint8
    assert data.images.is_contiguous(memory_format=torch.channels_last)  # the layout fit trains in
    assert torch.allclose(data.balls[0], torch.tensor([[160.0, 120.0, 10.0], [5.0, 10.0, 2.0]]))
    assert torch.allclose(data.balls[1, 0], torch.tensor([100.0, 50.0, 8.0])) and data.balls[1, 1].isnan().all()
    assert data.balls[2].isnan().all()  # a frame without balls: padding only
    assert data.labels_np.tolist() == [1, 1, 0]
    images, labels = data.subset([2, 1]).batch(np.array([1]))
    assert images[0, :, 0, 0].tolist() == [7, 8, 9]  # R, G, B: the NHWC stack read as NCHW
    assert torch.allclose(labels["balls"][0, 0], torch.tensor([100.0, 50.0, 8.0]))


def test_params_are_checked():
    with pytest.raises(ParamsError, match=r"proposer\.input_size: .*multiples of 16"):
        from pipeline.params import build

        build(ProposerParams, {"input_size": [300, 240]}, "proposer")
    problems = problems_of(ProposerParams(splits=["train", "dev"], zoom=[2.0, 1.0], reg_weight=-1))
    assert [p.split(":")[0] for p in problems] == ["splits", "reg_weight", "zoom"]  # field limits, then validate()


def _ball_frame(cx, cy, r, h=240, w=320, seed=0):
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32) + np.array([40, 140, 50])
    yy, xx = np.mgrid[0:h, 0:w] + 0.5
    d2 = (xx - cx) ** 2 + (yy - cy) ** 2
    img[d2 < r * r] = 235
    img[d2 < (r / 3) ** 2] = 25
    img += rng.normal(0, 5, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture
def project(tmp_path):
    """A frames store of 12 frames with one ball each, their labels and a split manifest."""
    rng = np.random.default_rng(0)
    folder = tmp_path / "shots"
    folder.mkdir()
    balls = []
    for i in range(12):
        ball = (float(rng.uniform(40, 280)), float(rng.uniform(40, 200)), float(rng.uniform(6, 14)))
        balls.append(ball)
        (folder / f"img{i:02d}.png").write_bytes(imaging.encode_compressed(_ball_frame(*ball, seed=i), "png"))
    extract([folder], tmp_path / "frames", ExtractConfig(), progress=False)
    ids = sorted(FramesStore(tmp_path / "frames").index["frame_id"])
    labels = pd.DataFrame([{"frame_id": f, "cls": "ball", "x1": cx - r, "y1": cy - r, "x2": cx + r, "y2": cy + r,
                            "cx": cx, "cy": cy, "r": r, "score": 1.0, "backend": "test", "backend_version": "0",
                            "origin": "refined"} for f, (cx, cy, r) in zip(ids, balls)], columns=schema.LABELS.names)
    write_table(tmp_path / "labels.parquet", labels, schema.LABELS)
    split = ["train"] * 8 + ["val"] * 2 + ["test"] * 2
    pd.DataFrame({"patch_id": [f"{f}_0" for f in ids], "frame_id": ids, "group": ids, "condition": "indoor",
                  "label": 1, "split": split}).to_csv(tmp_path / "manifest.csv", index=False)
    params = yaml.safe_load((Path(__file__).resolve().parents[1] / "params.yaml").read_text())
    params["proposer"]["train"] = {"steps": 6, "batch_size": 4, "early_stopping": 0, "keep": "last",
                                   "fused_kernels": False}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    return tmp_path


def test_the_stage_writes_a_loadable_proposer_and_the_coverage_of_both_generators(project):
    out = project / "models" / "proposer.pt"
    run = [project / "frames", project / "labels.parquet", project / "manifest.csv", out, project / "curves.csv",
           project / "coverage.json", project / "params.yaml"]
    result = proposer_stage(*run, progress=False)
    proposer, checkpoint = load_proposer(out)
    assert checkpoint.kind == "proposer" and checkpoint.extra["train_frames"] == 8
    assert proposer.config.input_size == (320, 240)
    report = json.loads((project / "coverage.json").read_text())
    assert report == json.loads(json.dumps(result))
    for split in ("val", "test"):
        for generator in ("learned", "classical"):
            c = report["splits"][split][generator]
            assert c["balls"] == 2 and c["frames"] == 2 and c["max_windows"] <= report["max_candidates"]
    assert len(pd.read_csv(project / "curves.csv")) >= 1
    assert not list(out.parent.glob(".*state*"))  # the training state is removed once the model is saved
    # Deterministic for a fixed seed: the same weights again.
    again = project / "again.pt"
    proposer_stage(*run[:3], again, *run[4:], progress=False)
    first, second = torch.load(out, weights_only=True), torch.load(again, weights_only=True)
    assert all(torch.equal(first["extractor"][k], second["extractor"][k]) for k in first["extractor"])


def test_a_manifest_of_another_frames_store_is_a_clear_error(project):
    manifest = pd.read_csv(project / "manifest.csv")
    manifest.loc[0, "frame_id"] = "elsewhere_upper_000001"
    manifest.to_csv(project / "manifest.csv", index=False)
    with pytest.raises(InputError, match=r"manifest\.csv: 1 frames are not in .*frames .*elsewhere_upper_000001"):
        proposer_stage(project / "frames", project / "labels.parquet", project / "manifest.csv",
                       project / "p.pt", project / "c.csv", project / "cov.json", project / "params.yaml",
                       progress=False)
    assert not (project / "p.pt").exists()


def test_load_config_applies_the_sections_train_overrides(project):
    params, train = load_config(project / "params.yaml")
    assert params.input_size == [320, 240] and train.steps == 6 and train.batch_size == 4


def test_the_proposer_learns_from_the_pseudo_labelled_pool_unless_told_not_to(project):
    manifest = pd.read_csv(project / "manifest.csv")
    manifest.loc[:2, "split"] = schema.UNLABELLED  # three of the eight training frames: pseudo-labels only
    manifest.to_csv(project / "manifest.csv", index=False)
    params = yaml.safe_load((project / "params.yaml").read_text())
    for splits, frames in ((params["proposer"]["splits"], 8), (["train"], 5)):
        params["proposer"]["splits"] = splits
        (project / "params.yaml").write_text(yaml.safe_dump(params))
        out = project / f"proposer-{frames}.pt"
        result = proposer_stage(project / "frames", project / "labels.parquet", project / "manifest.csv", out,
                                project / "curves.csv", project / "coverage.json", project / "params.yaml",
                                progress=False)
        assert load_proposer(out)[1].extra["train_frames"] == frames
        assert set(result["splits"]) == {"val", "test"}  # the pool is never scored as if it were truth
