"""Determinism: the data stages, re-run with ``dvc repro --force`` in another folder, give the
same output hashes in dvc.lock; training on the CPU with a fixed seed gives identical checkpoints
(tensor by tensor, exactly) and curves in two separate processes."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest
import torch
import yaml
from hardening_helpers import DVC, copy_project, pipeline_cmd, run, set_params

pytestmark = pytest.mark.slow
DATA_STAGES = ("simulate", "extract", "prelabel", "patches", "demo-refined", "refine", "split")


def _outs(repo: Path) -> dict[str, dict[str, str]]:
    lock = yaml.safe_load((repo / "dvc.lock").read_text())["stages"]
    return {stage: {o["path"]: o["md5"] for o in lock[stage]["outs"]} for stage in DATA_STAGES}


def test_forced_rerun_of_the_data_stages_gives_the_same_hashes(data_project: Path, tmp_path: Path):
    first = _outs(data_project)
    repo = copy_project(data_project, tmp_path / "elsewhere")  # another folder: no absolute paths in outputs
    out = run([*DVC, "repro", "--force", "split", "patches"], repo).stdout
    for stage in DATA_STAGES:
        assert f"Running stage '{stage}'" in out
    assert _outs(repo) == first


def assert_same(a, b, where: str = "checkpoint") -> None:
    """Equal, with tensors compared exactly (dtype, shape and every bit of every value)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape, where
        assert torch.equal(a, b), f"{where}: tensors differ"
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{where}: keys {set(a) ^ set(b)}"
        for k in a:
            assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b or (a != a and b != b), f"{where}: {a!r} != {b!r}"  # NaN == NaN here


def load(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def curves(path: Path) -> pd.DataFrame:
    return pd.read_csv(path)


def live_curves(live: Path) -> dict[str, pd.DataFrame]:
    """dvclive's per-metric TSVs (they hold no wall-clock column: no timestamp, no seconds)."""
    return {p.stem: pd.read_csv(p, sep="\t") for p in sorted((live / "plots" / "metrics").glob("*.tsv"))}


def assert_same_live(a: Path, b: Path) -> None:
    x, y = live_curves(a), live_curves(b)
    assert x.keys() == y.keys() and "val_loss" in x
    for k in x:
        pd.testing.assert_frame_equal(x[k], y[k])


def test_training_on_the_cpu_is_identical_in_two_processes(data_project: Path, tmp_path: Path):
    repo = copy_project(data_project, tmp_path / "repo")
    set_params(repo, {"finetune": {"label_fractions": [0.5, 1.0], "train": {"epochs": 2}}})
    for name in ("a", "b"):
        run(pipeline_cmd("pretrain", "--task", "edge", "--splits", "data/splits", "--out", f"{name}/edge.pt",
                         "--metrics", f"{name}/edge.csv", "--figure", f"{name}/edge.png", "--live",
                         f"{name}/live", "--device", "cpu"), repo)
        run(pipeline_cmd("finetune", "--init", "random", "--seeds", "0", "--splits", "data/splits",
                         "--pretext", f"{name}", "--out", f"{name}/finetuned", "--curves", f"{name}/curves"), repo)
    a, b = repo / "a", repo / "b"
    assert_same(load(a / "edge.pt"), load(b / "edge.pt"))
    pd.testing.assert_frame_equal(curves(a / "edge.csv"), curves(b / "edge.csv"))
    assert len(pd.read_csv(a / "edge.csv")) == 3
    assert (a / "edge.png").read_bytes() == (b / "edge.png").read_bytes()
    assert_same_live(a / "live", b / "live")
    models = sorted(p.name for p in (a / "finetuned").iterdir())
    assert models == ["random-0-0.5.pt", "random-0-1.pt"]  # and no training state left behind
    assert models == sorted(p.name for p in (b / "finetuned").iterdir())
    for m in models:
        assert_same(load(a / "finetuned" / m), load(b / "finetuned" / m), m)
        csv = m.removesuffix(".pt") + ".csv"
        pd.testing.assert_frame_equal(curves(a / "curves" / csv), curves(b / "curves" / csv))
