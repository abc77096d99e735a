"""Runs side by side (pipeline.workers): the same bytes as one after another, errors re-raised."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from synthetic import synthetic_splits

from pipeline.bookkeeping import load_state
from pipeline.errors import InputError
from pipeline.finetune import FinetuneConfig, finetune
from pipeline.models import ModelConfig
from pipeline.training import TrainConfig
from pipeline.workers import side_by_side, thread_share


def test_results_come_back_in_the_jobs_order():
    assert side_by_side(math.pow, [(2, 3), (3, 2), (2, 0.5)], workers=2) == [8.0, 9.0, math.sqrt(2)]
    assert side_by_side(math.pow, [(2, 3)], workers=4) == [8.0]  # one job: no process


def test_a_workers_error_reaches_the_parent_with_its_file_and_message(tmp_path):
    missing = tmp_path / "gone.state.pt"
    with pytest.raises(InputError) as raised:
        side_by_side(load_state, [(missing,), (missing,)], workers=2)
    assert raised.value.path == missing and "unreadable training state" in str(raised.value)


def test_thread_share_splits_the_budget_and_never_drops_to_zero():
    assert thread_share(4, 2) == 2
    assert thread_share(2, 2) == 1
    assert thread_share(1, 3) == 1


def test_runs_side_by_side_train_the_bytes_of_one_after_another(tmp_path):
    """Two seeds x two fractions, two runs after one another in each of two one-thread processes,
    against all four in this process on two threads: every checkpoint and curve equal byte for
    byte (the thread count does not enter the maths, nor does a process's earlier run)."""
    splits = synthetic_splits(tmp_path / "splits", n=96)
    train = TrainConfig(epochs=2, batch_size=16, max_batches_per_epoch=4, threads=2)
    outputs = {}
    for workers in (1, 2):
        config = FinetuneConfig(inits=["random"], seeds=[0, 1], label_fractions=[0.5, 1.0], workers=workers)
        root = tmp_path / f"workers{workers}"
        runs = finetune(splits, "random", config.seeds, root / "models", root / "curves", config, train,
                        ModelConfig(), pretext_dir=tmp_path, progress=False)
        assert [r.name for r in runs] == ["random-0-0.5", "random-0-1", "random-1-0.5", "random-1-1"]
        outputs[workers] = {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}
    assert sorted(map(str, outputs[1])) == [f"{kind}/random-{seed}-{fraction}.{ext}"
                                            for kind, ext in (("curves", "csv"), ("models", "pt"))
                                            for seed in (0, 1) for fraction in ("0.5", "1")]
    assert outputs[1] == outputs[2]
    assert not any(Path(tmp_path).glob("workers*/.models.*.state.pt"))  # training states cleaned up
