"""Training interrupted and resumed: the pretrain stage's command (``--resume``, as dvc.yaml runs
it) SIGKILLed once its first epoch's training state is on disk, then run again, ends with the
checkpoint an uninterrupted run writes, tensor by tensor, exactly (tests/test_training.py checks
the same in-process; here the interruption is a real kill between two processes)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
from hardening_helpers import copy_project, kill_when, leftovers, pipeline_cmd, run, snapshot
from test_determinism import assert_same, assert_same_live, curves, load

pytestmark = pytest.mark.slow


def _pretrain(name: str) -> list[str]:
    return pipeline_cmd("pretrain", "--task", "edge", "--splits", "data/splits", "--out", f"{name}/edge.pt",
                        "--metrics", f"{name}/edge.csv", "--figure", f"{name}/edge.png", "--live", f"{name}/live",
                        "--device", "cpu", "--resume")


def test_pretrain_killed_after_an_epoch_resumes_to_the_uninterrupted_checkpoint(data_project: Path, tmp_path: Path):
    repo = copy_project(data_project, tmp_path / "repo")
    run(_pretrain("whole"), repo)
    whole = repo / "whole"
    assert not (whole / "edge.state.pt").exists()

    # The outputs of an earlier, shorter run are there; the killed run must leave its checkpoint
    # and figure as they were (each is replaced only when the run has finished).
    part = repo / "part"
    run([*_pretrain("part"), "--epochs", "1"], repo)
    previous = snapshot(part / "edge.pt", part / "edge.png")
    state = part / "edge.state.pt"
    assert kill_when(_pretrain("part"), repo, state.is_file) == -9
    saved = load(state)
    assert saved["epoch"] == 1  # killed in the second epoch
    assert snapshot(part / "edge.pt", part / "edge.png") == previous

    resumed = run([a for a in _pretrain("part") if a != "--quiet"], repo)  # --quiet: warnings only
    # It resumed from the killed run's state (the CLI logs it), it did not start over.
    assert "resuming edge from epoch 1" in resumed.stderr, resumed.stderr[-2000:]
    assert_same(load(whole / "edge.pt"), load(part / "edge.pt"))
    pd.testing.assert_frame_equal(curves(whole / "edge.csv"), curves(part / "edge.csv"))
    assert_same_live(whole / "live", part / "live")
    assert not state.exists() and leftovers(part) == []
