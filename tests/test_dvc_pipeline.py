"""End to end through DVC on small presets: ``dvc repro extract`` runs simulate and extract and a
second run does nothing; ``dvc repro split`` goes through the CVAT import and the splits survive
a push / pull through a remote; the real-image recipe splits the RoboEireann frames."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pandas as pd
import pytest
import yaml
from project import DVC, make_project, set_params, tool_env

from pipeline import schema
from pipeline.store import FramesStore, read_table

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def run(cmd: list[str], cwd: Path) -> str:
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=900, env=tool_env())
    assert done.returncode == 0, f"{' '.join(cmd)} failed:\n{done.stdout}\n{done.stderr}"
    return done.stdout + done.stderr


@pytest.fixture
def project(tmp_path: Path) -> Path:
    """A copy of the project (code, dvc.yaml, params.yaml) in its own git + DVC repository."""
    # 4 logs over 2 conditions: formats alternate per round of conditions (bhuman, bhuman, mcap, mcap).
    return make_project(tmp_path / "repo", {"simulate": {"logs": 4, "frames_per_log": 20,
                                                         "environments": ["indoor", "outdoor_sun"]},
                                            "extract": {"every_nth": 10}})


def test_dvc_repro_extract_runs_simulate_then_extract_and_is_then_up_to_date(project: Path):
    out = run([*DVC, "repro", "extract"], project)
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
    again = run([*DVC, "repro", "extract"], project)
    assert "Running stage" not in again
    assert (project / "dvc.lock").read_text() == lock
    status = run([*DVC, "status", "extract"], project)
    assert "up to date" in status


def test_dvc_repro_split_then_share_the_splits_through_a_remote(project: Path, tmp_path: Path):
    # Six logs per condition's worth of groups: 3 per condition over 2 conditions -> 1/1/1 each.
    set_params(project, dict(simulate={"logs": 6, "frames_per_log": 60}, extract={"every_nth": 10}))
    out = run([*DVC, "repro", "split"], project)
    for stage in ("simulate", "extract", "prelabel", "demo-refined", "refine", "split"):
        assert f"Running stage '{stage}'" in out
    splits = project / "data" / "splits"
    manifest = pd.read_csv(splits / "manifest.csv")
    assert (manifest.groupby("group")["split"].nunique() == 1).all()
    assert set(manifest["split"]) == {"train", "val", "test"}
    audit = json.loads((project / "reports" / "refine" / "audit.json").read_text())
    assert audit["frames_reviewed"] == len(FramesStore(project / "data" / "frames"))
    before = {p.name: p.read_bytes() for p in splits.iterdir()}

    # A teammate's round trip: push to a remote, lose the data and the cache, pull it back.
    remote = tmp_path / "remote"
    run([*DVC, "remote", "add", "-d", "team", str(remote)], project)
    run([*DVC, "push", "split"], project)
    shutil.rmtree(splits)
    shutil.rmtree(project / ".dvc" / "cache")
    run([*DVC, "pull", "split"], project)
    assert {p.name: p.read_bytes() for p in splits.iterdir()} == before
    assert "up to date" in run([*DVC, "status", "split"], project)


SHARED = ROOT.parent / "shared" / "data" / "spl-roboeireann"


@pytest.mark.skipif(not SHARED.is_dir(), reason="../shared/data/spl-roboeireann (real NAO frames) is not here")
def test_real_image_preset_splits_the_roboeireann_frames(project: Path):
    # The README's recipe for a folder of images with YOLO labels as the refined set.
    # Then MAML on it: its tasks are colour clusters, and the recipe's empty holdout holds none out.
    set_params(project, dict(simulate={"logs": 1, "frames_per_log": 20, "environments": ["indoor"]},
                             extract={"input": str(SHARED / "images")}, refine={"refined": str(SHARED / "labels")},
                             split={"group_by": "sequence"}, maml={"holdout": [], "meta_iterations": 2}))
    run([*DVC, "repro", "maml"], project)
    manifest = pd.read_csv(project / "data" / "splits" / "manifest.csv")
    assert manifest["frame_id"].nunique() == 291
    per_ball = yaml.safe_load((project / "params.yaml").read_text())["patches"]["positives_per_ball"]
    assert (manifest["label"] == 1).sum() == 261 * per_ball  # every labelled ball of the dataset
    maml = json.loads((project / "reports" / "maml" / "summary.json").read_text())
    assert maml["condition_source"] == "kmeans" and {t["role"] for t in maml["tasks"]} == {"meta-train"}
    assert (manifest.groupby("group")["split"].nunique() == 1).all()
    summary = json.loads((project / "reports" / "split" / "summary.json").read_text())
    assert all(s["positives"] > 0 and s["groups"] >= 3 for s in summary["splits"].values())


def test_pretext_tasks_in_params_are_the_pretrain_stages(project: Path):
    def stages() -> set[str]:
        return {line.split()[0] for line in run([*DVC, "stage", "list"], project).splitlines() if line.strip()}

    assert {"pretrain@colorization", "pretrain@edge", "pretrain@triplet"} <= stages()
    set_params(project, dict(pretext={"tasks": ["edge"]}))
    assert {s for s in stages() if s.startswith("pretrain")} == {"pretrain@edge"}
