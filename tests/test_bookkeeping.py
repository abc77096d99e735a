"""The bookkeeping every training run shares: the saved state and resuming from it, the best
weights, the history CSV, dvclive."""

from __future__ import annotations

import json
import logging
import shutil
import subprocess

import pytest
import torch
from project import DVC
from torch import nn

from pipeline.bookkeeping import Best, Live, RunBook, load_state, torch_threads
from pipeline.errors import InputError


def _book(tmp_path, fingerprint=None, **kwargs) -> RunBook:
    return RunBook("train x", fingerprint or {"lr": 0.1}, tmp_path / "state.pt", **kwargs)


def test_a_saved_state_resumes_with_its_history_and_fields(tmp_path, caplog):
    model = nn.Linear(2, 1)
    book = _book(tmp_path, metrics_csv=tmp_path / "curves.csv")
    with book.running(total=2, done=0, unit="batch", progress=False):
        book.record({"epoch": 1, "train_loss": 0.5, "val_loss": 0.25, "lr": 0.1})
        book.save(model, epoch=1, extra=torch.ones(2))
    again = _book(tmp_path)
    with caplog.at_level(logging.INFO):
        state = again.resume(True)
    assert "resuming train x from epoch 1" in caplog.text  # what the CLI shows
    assert state["epoch"] == 1 and torch.equal(state["extra"], torch.ones(2))
    assert again.history == [{"epoch": 1, "train_loss": 0.5, "val_loss": 0.25, "lr": 0.1}]
    assert all(torch.equal(state["model"][k], v) for k, v in model.state_dict().items())
    assert (tmp_path / "curves.csv").read_text() == "epoch,train_loss,val_loss,lr\n1,0.5,0.25,0.1\n"
    assert _book(tmp_path).resume(False) is None  # not asked


def test_a_state_with_other_settings_is_not_resumed(tmp_path, caplog):
    book = _book(tmp_path, {"lr": 0.1})
    with book.running(1, 0, "it", False):
        book.save(nn.Linear(2, 1))
    with caplog.at_level(logging.WARNING):
        assert _book(tmp_path, {"lr": 0.2}).resume(True) is None
    assert "other settings" in caplog.text and "state.pt" in caplog.text
    assert _book(tmp_path / "elsewhere").resume(True) is None  # no state yet


@pytest.mark.parametrize("content", [b"not a torch file", None])
def test_a_damaged_or_foreign_state_is_refused_naming_the_file(tmp_path, content):
    path = tmp_path / "state.pt"
    if content is None:
        torch.save({"format": "something else"}, path)
    else:
        path.write_bytes(content)
    with pytest.raises(InputError, match="state.pt"):
        load_state(path)
    with pytest.raises(InputError):
        _book(tmp_path).resume(True)


def test_the_csv_exists_after_a_run_that_recorded_nothing_and_not_after_a_failure(tmp_path):
    with _book(tmp_path, metrics_csv=tmp_path / "a.csv").running(1, 0, "it", False):
        pass
    assert (tmp_path / "a.csv").read_text() == "epoch,train_loss,val_loss,lr\n"
    with pytest.raises(RuntimeError), _book(tmp_path, metrics_csv=tmp_path / "b.csv").running(1, 0, "it", False):
        raise RuntimeError("diverged")
    assert not (tmp_path / "b.csv").exists()


def test_best_keeps_a_copy_of_the_lowest_values_weights(tmp_path):
    model = nn.Linear(2, 1)
    best = Best()
    assert best.offer(1.0, 1, model)
    kept = best.weights["weight"].clone()
    with torch.no_grad():
        model.weight.add_(1)
    assert not best.offer(1.0, 2, model)  # equal is not better
    assert best.index == 1 and torch.equal(best.weights["weight"], kept)
    assert best.offer(0.5, 3, model) and torch.equal(best.weights["weight"], model.weight)


def test_torch_threads_are_restored():
    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    with torch_threads(0):
        assert torch.get_num_threads() == before
    assert torch.get_num_threads() == before


def test_dvclive_logs_in_a_git_repository_without_commits(tmp_path, monkeypatch):
    # A teammate's fresh `git init && dvc init` project: dvclive's own repository lookup raises
    # there (scmrepo's "Empty git repo"); the curves must still be logged, not the run lost.
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    subprocess.run([*DVC, "init", "-q"], cwd=tmp_path, check=True)
    monkeypatch.chdir(tmp_path)
    with pytest.warns(UserWarning, match="dvclive could not look at the Git"):
        live = Live(tmp_path / "live", [{"epoch": 0, "train_loss": 1.0, "val_loss": 2.0}])
    live.log({"epoch": 1, "train_loss": 0.5, "val_loss": 1.5})
    live.close()
    assert json.loads((tmp_path / "live" / "metrics.json").read_text()) == {"train_loss": 0.5, "val_loss": 1.5,
                                                                             "step": 1}
    assert (tmp_path / "live" / "plots" / "metrics" / "val_loss.tsv").read_text().splitlines()[1:] == [
        "0\t2.0", "1\t1.5"]
