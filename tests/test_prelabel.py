"""Stage ``prelabel``: backends -> one labels table, thresholds, NMS, quality against truth."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from pipeline import imaging, schema
from pipeline.errors import InputError, ParamsError
from pipeline.extract import extract
from pipeline.frames import ExtractConfig
from pipeline.params import build
from pipeline.labelers.base import Detection
from pipeline.prelabel import PrelabelConfig, ball_quality, label_frames, prelabel, write_report
from pipeline.store import FramesStore, read_table


@pytest.fixture
def frames(tmp_path):
    folder = tmp_path / "shots"
    folder.mkdir()
    for i in range(3):
        (folder / f"img{i}.png").write_bytes(imaging.encode_compressed(np.full((48, 64, 3), 90 + i, np.uint8), "png"))
    extract([folder], tmp_path / "frames", ExtractConfig(), progress=False)
    return tmp_path / "frames"


def test_labels_backend_threshold_nms_and_schema(tmp_path, frames):
    labels = tmp_path / "dets"
    labels.mkdir()
    (labels / "classes.txt").write_text("ball\nrobot\n")
    # img0: two overlapping balls (NMS keeps the better) and a weak robot (below threshold).
    (labels / "img0.txt").write_text("0 0.5 0.5 0.2 0.2 0.9\n0 0.51 0.5 0.2 0.2 0.6\n1 0.2 0.5 0.2 0.8 0.1\n")
    (labels / "img2.txt").write_text("1 0.5 0.5 0.5 0.5\n")
    config = PrelabelConfig(backend="labels", labels_path=str(labels), score_threshold=0.3)
    result = prelabel(frames, tmp_path / "labels.parquet", config, progress=False)
    table = read_table(tmp_path / "labels.parquet", schema.LABELS)
    ids = FramesStore(frames).index["frame_id"].tolist()
    assert table[["frame_id", "cls"]].values.tolist() == [[ids[0], "ball"], [ids[2], "robot"]]
    ball = table.iloc[0]
    assert (ball["x1"], ball["y1"], ball["x2"], ball["y2"], ball["score"]) == pytest.approx((25.6, 19.2, 38.4, 28.8, 0.9))
    assert (ball["cx"], ball["cy"], ball["r"]) == pytest.approx((32.0, 24.0, (12.8 + 9.6) / 4))
    assert np.isnan(table.iloc[1]["r"]) and set(table["origin"]) == {"pseudo"} and set(table["backend"]) == {"labels"}
    assert result.frames == 3 and "1 ball, 1 robot" in result.summary()
    write_report(result, config, tmp_path / "report")
    summary = json.loads((tmp_path / "report" / "quality.json").read_text())
    assert summary["boxes"] == {"ball": 1, "robot": 1} and summary["quality"] is None
    assert (tmp_path / "report" / "scores.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| ball | 1 | 1 |" in (tmp_path / "report" / "report.md").read_text()


def test_ball_quality_per_condition():
    index = pd.DataFrame({"frame_id": ["a", "b"], "condition": ["dusk", "indoor"]})
    truth = pd.DataFrame({"frame_id": ["a", "b"], "cls": ["ball", "ball"], "x1": [0, 0], "y1": [0, 0],
                          "x2": [10, 10], "y2": [10, 10]})
    labels = pd.DataFrame({"frame_id": ["a", "b"], "cls": ["ball", "ball"], "x1": [0, 30], "y1": [0, 30],
                           "x2": [10, 40], "y2": [10, 40], "score": [0.9, 0.8]})
    q = ball_quality(labels, index, truth)
    assert (q["ball"]["tp"], q["ball"]["fp"], q["ball"]["fn"]) == (1, 1, 1)
    assert q["per_condition"]["dusk"]["recall"] == 1.0 and q["per_condition"]["indoor"]["precision"] == 0.0
    assert ball_quality(labels, index.assign(frame_id=["c", "d"]), truth) is None  # truth of other frames


def test_bad_settings_and_inputs(tmp_path, frames):
    with pytest.raises(ParamsError, match="backend: must be one of"):
        build(PrelabelConfig, {"backend": "magic"}, "prelabel")
    with pytest.raises(ParamsError, match="labels_path: backend 'labels' needs"):
        build(PrelabelConfig, {"backend": "labels"}, "prelabel")
    with pytest.raises(InputError, match="not a frames store"):
        prelabel(tmp_path / "nothing", tmp_path / "l.parquet", PrelabelConfig(), progress=False)
    with pytest.raises(InputError, match="no such file or folder"):
        prelabel(frames, tmp_path / "l.parquet", PrelabelConfig(backend="labels", labels_path=str(tmp_path / "x")),
                 progress=False)
    assert not (tmp_path / "l.parquet").exists()


def test_label_frames_labels_in_batches_and_thresholds():
    class Counting:
        name, version = "counting", "v1"

        def __init__(self):
            self.batches = []

        def label(self, frames):
            self.batches.append(len(frames))
            return [[Detection("ball", 1, 1, 9, 9, 0.1 * int(meta["frame_id"][1:]))] for meta, _ in frames]

    labeller, done = Counting(), []
    frames = [({"frame_id": f"f{i}"}, np.zeros((8, 8, 3), np.uint8)) for i in range(7)]
    table = label_frames(labeller, iter(frames), PrelabelConfig(batch_size=3, score_threshold=0.35), done.append)
    assert labeller.batches == [3, 3, 1] and done == [3, 3, 1]
    assert table["frame_id"].tolist() == ["f4", "f5", "f6"] and list(table.columns) == schema.LABELS.names
    assert set(table["origin"]) == {"pseudo"} and (table["cx"] == 5).all()
