"""End to end through DVC: ``dvc repro extract`` runs simulate and extract on a small preset,
and a second ``dvc repro`` does nothing."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from pipeline import schema
from pipeline.store import FramesStore, read_table

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def run(cmd: list[str], cwd: Path) -> str:
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, f"{' '.join(cmd)} failed:\n{done.stdout}\n{done.stderr}"
    return done.stdout + done.stderr


@pytest.fixture
def project(tmp_path: Path) -> Path:
    """A copy of the project (code, dvc.yaml, params.yaml) in its own git + DVC repository."""
    repo = tmp_path / "repo"
    repo.mkdir()
    for name in ("pipeline", "dvc.yaml", "params.yaml", ".dvc", "data"):
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, repo / name, ignore=shutil.ignore_patterns("__pycache__", "tmp", "cache",
                                                                             "sim", "frames"))
        else:
            shutil.copy(src, repo / name)
    params = yaml.safe_load((repo / "params.yaml").read_text())
    # 4 logs over 2 conditions: formats alternate per round of conditions (bhuman, bhuman, mcap, mcap).
    params["simulate"].update(logs=4, frames_per_log=20, environments=["indoor", "outdoor_sun"])
    params["extract"].update(every_nth=10)
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    run(["git", "init", "-q"], repo)
    return repo


def test_dvc_repro_extract_runs_simulate_then_extract_and_is_then_up_to_date(project: Path):
    out = run(["dvc", "repro", "extract"], project)
    assert "Running stage 'simulate'" in out and "Running stage 'extract'" in out
    store = FramesStore(project / "data" / "frames")
    # 4 logs x 20 steps, every 10th upper image + the lower after it: 4 x (2 + 2).
    assert len(store) == 16
    assert set(store.index["source_format"]) == {"bhuman", "mcap"}
    assert set(store.index["condition"]) == {"indoor", "outdoor_sun"}
    # Ground truth and frames share frame ids: same camera and timestamp for every kept frame.
    truth = read_table(project / "data" / "sim" / "truth.parquet", schema.TRUTH)
    joined = store.index.merge(truth, on="frame_id", suffixes=("", "_truth"))
    assert joined["frame_id"].nunique() >= len(store) // 2  # most frames show some object
    assert (joined["camera"] == joined["camera_truth"]).all()
    assert (joined["timestamp_ns"] == joined["timestamp_ns_truth"]).all()
    lock = (project / "dvc.lock").read_text()
    again = run(["dvc", "repro", "extract"], project)
    assert "Running stage" not in again
    assert (project / "dvc.lock").read_text() == lock
    status = run(["dvc", "status", "extract"], project)
    assert "up to date" in status
