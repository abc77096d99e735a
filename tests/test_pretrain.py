"""Stage pretrain@<task>: a splits folder in, a checkpoint the detector loads, curves and a figure out."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from synthetic import synthetic_splits

from pipeline.errors import InputError, ParamsError
from pipeline.models import BallDetector, load_checkpoint, load_into_detector
from pipeline.pretext import TASKS
from pipeline.pretrain import PretrainConfig, load_config, pretrain
from pipeline.study import load_splits
from pipeline.training import TrainConfig

FAST = TrainConfig(epochs=2, batch_size=16, max_batches_per_epoch=2)


@pytest.fixture(scope="module")
def splits(tmp_path_factory):
    return synthetic_splits(tmp_path_factory.mktemp("splits"))


def _run(splits, out: Path, task: str, train: TrainConfig = FAST, **kwargs):
    config = PretrainConfig(task=task, train=train)
    return pretrain(splits, task, out / f"{task}.pt", out / f"{task}.csv", out / f"{task}.png", config,
                    progress=False, **kwargs)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_pretrain_writes_a_checkpoint_the_detector_loads(splits, tmp_path, task):
    result = _run(splits, tmp_path, task, live_dir=tmp_path / "live")
    assert result.train_patches == 32 and result.val_patches == 16
    ckpt = load_checkpoint(tmp_path / f"{task}.pt")
    assert ckpt.kind == task and "val_loss" in ckpt.metrics and ckpt.extra["best_epoch"] >= 1
    detector = BallDetector(ckpt.config)
    report = load_into_detector(detector, ckpt)
    extractor_keys = [k for k in detector.state_dict() if k.startswith("extractor.")]
    assert sorted(report.transferred) == sorted(extractor_keys)
    assert report.unexpected and all(not k.startswith("extractor.") for k in report.unexpected)  # the pretext head
    assert all(k.startswith(("classifier.", "regressor.")) for k in report.missing)
    for key in extractor_keys:
        assert torch.equal(detector.state_dict()[key], ckpt.extractor_state[key.removeprefix("extractor.")])
    curves = pd.read_csv(tmp_path / f"{task}.csv")
    assert curves["epoch"].tolist() == [1, 2] and np.isfinite(curves["val_loss"]).all()
    assert (tmp_path / f"{task}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "live" / "plots" / "metrics" / "train_loss.tsv").is_file()
    assert not (tmp_path / f"{task}.state.pt").exists()  # only an interrupted run leaves its state


def test_same_seed_gives_identical_checkpoints(splits, tmp_path):
    a = load_checkpoint(_run(splits, tmp_path / "a", "triplet").fit.state_path.with_name("triplet.pt"))
    b = load_checkpoint(_run(splits, tmp_path / "b", "triplet").fit.state_path.with_name("triplet.pt"))
    for mine, other in ((a.extractor_state, b.extractor_state), (a.heads_state, b.heads_state)):
        assert mine.keys() == other.keys() and all(torch.equal(mine[k], other[k]) for k in mine)
    c = load_checkpoint(_run(splits, tmp_path / "c", "triplet", TrainConfig(**{**vars(FAST), "seed": 1}))
                        .fit.state_path.with_name("triplet.pt"))
    assert not all(torch.equal(a.extractor_state[k], c.extractor_state[k]) for k in a.extractor_state)


def test_load_config_resolves_task_settings_and_overrides(tmp_path):
    params = tmp_path / "params.yaml"
    params.write_text("train: {epochs: 5, batch_size: 64}\n"
                      "pretext:\n  tasks: [edge, triplet]\n  model: {norm: batch}\n"
                      "  triplet: {margin: 0.3, embedding_dim: 16, train: {epochs: 2}}\n")
    triplet = load_config(params, "triplet")
    assert triplet.task_params == {"margin": 0.3, "embedding_dim": 16}
    assert triplet.train.epochs == 2 and triplet.train.batch_size == 64 and triplet.model.norm == "batch"
    assert triplet.build_task().margin == 0.3
    assert load_config(params, "edge").train.epochs == 5
    assert load_config(params, "edge", {"epochs": 1, "seed": None}).train.epochs == 1
    params.write_text("train: {epochs: 0, colour: 1}\npretext: {triplet: {marginn: 0.3}}\n")
    with pytest.raises(ParamsError) as e:
        load_config(params, "triplet")
    assert "train.colour" in str(e.value) and "train.epochs" in str(e.value)
    params.write_text("train: {lr: -1, batch_size: x}\n")
    with pytest.raises(ParamsError) as e:
        load_config(params, "edge")
    assert e.value.problems == ["train.batch_size: expected int, got 'x'",
                                "train.lr: must be a finite number >= 0, got -1"]  # each problem once
    params.write_text("pretext: {triplet: {marginn: 0.3}}\n")
    with pytest.raises(ParamsError, match="marginn"):
        load_config(params, "triplet")


def test_bad_splits_folder_is_a_clear_error(tmp_path, splits):
    with pytest.raises(InputError, match="manifest"):
        load_splits(tmp_path)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "patches.parquet").write_bytes((splits / "patches.parquet").read_bytes())
    pd.read_csv(splits / "manifest.csv").head(10).to_csv(broken / "manifest.csv", index=False)
    with pytest.raises(InputError, match="no split"):
        load_splits(broken)
    data = load_splits(splits)
    assert len(data) == 64 and set(data.splits) == {"train", "val", "test"}
