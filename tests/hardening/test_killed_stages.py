"""Atomic outputs under SIGKILL: a stage killed mid-run leaves its previous outputs byte-identical
(each output is replaced by one rename of a complete temporary), ``dvc status`` tells the truth
about what is on disk, and the next run (``dvc repro``) completes and leaves no temporaries.

Kill points: by timing (the stage's temporary folder already holds written shards) and exact
ones through ``killer.py`` (just before / after the N-th output is put in place, and between
the two renames of the fallback used where directories cannot be swapped atomically)."""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import pandas as pd
import pytest
from hardening_helpers import DVC, copy_project, kill_when, leftovers, pipeline_cmd, run, snapshot

from pipeline import store
from pipeline.store import FramesStore

pytestmark = pytest.mark.slow
KILLER = str(Path(__file__).with_name("killer.py"))

EXTRACT = ["extract", "--input", "data/sim/logs", "--out", "data/frames"]
SPLIT = ["split", "--frames", "data/frames", "--labels", "data/labels/refined", "--out", "data/splits",
         "--report", "reports/split"]


def killed_at(repo: Path, point: str, n: int, args: list[str]) -> None:
    done = run([sys.executable, KILLER, point, str(n), "--quiet", *args], repo, check=False)
    assert done.returncode == -9, f"not killed at {point} {n}: rc {done.returncode}\n{done.stderr}"


def status(repo: Path, *stages: str) -> str:
    return run([*DVC, "status", *stages], repo).stdout


def test_killed_extract_keeps_the_previous_frames_store(data_project: Path, tmp_path: Path):
    repo = copy_project(data_project, tmp_path / "repo")
    frames = repo / "data" / "frames"
    before = snapshot(frames)
    other = [*EXTRACT, "--every-nth", "5"]  # a run whose store would differ from the one on disk

    # 1. By timing: killed while pyarrow writes shards into the temporary folder.
    def writing() -> bool:
        return any(p.stat().st_size > 0 for p in (repo / "data").glob(".frames.*.tmp/shards/*.parquet"))

    assert kill_when(pipeline_cmd(*other), repo, writing)
    assert snapshot(frames) == before
    assert leftovers(repo / "data")  # the killed run's temporary: cleaned by the next run
    assert "up to date" in status(repo, "extract")  # the files on disk are the locked ones

    # 2. Exactly: the complete new store, killed just before it is swapped in.
    killed_at(repo, "commit", 1, other)
    assert snapshot(frames) == before and "up to date" in status(repo, "extract")

    # 3. The fallback without an atomic swap, killed between its two renames: the store is
    # missing for that moment; the next write beside it (or remove_stale) puts it back first.
    killed_at(repo, "aside", 1, other)
    assert not frames.exists() and "deleted" in status(repo, "extract")
    assert store.remove_stale(frames)
    assert snapshot(frames) == before and leftovers(repo / "data") == []

    # 4. Killed just after the swap: the new store is complete and DVC says it is not the locked one.
    assert kill_when(pipeline_cmd(*other), repo, writing)  # a leftover for the next run to clean up
    killed_at(repo, "committed", 1, other)
    assert len(FramesStore(frames)) == 2 * len(pd.read_parquet(data_project / "data/frames/index.parquet"))
    assert "modified:           data/frames" in status(repo, "extract")
    assert leftovers(repo / "data")  # the previous store, swapped out, not yet removed

    # The next run recovers: it rebuilds the locked store, byte-identical, and removes the leftover.
    # (Through the stage's code: a `dvc repro` that restores the stage from DVC's run-cache runs
    # none of it, and the leftover stays until the stage's code next writes that output.)
    run(pipeline_cmd(*EXTRACT), repo)
    assert snapshot(frames) == before and leftovers(repo / "data") == []
    assert "up to date" in status(repo, "extract")

    # SIGTERM (a cancelled CI job) is turned into an interrupt: the temporary is removed at once.
    assert kill_when(pipeline_cmd(*other), repo, writing, sig=signal.SIGTERM) == 128 + signal.SIGTERM
    assert snapshot(frames) == before and leftovers(repo / "data") == []


def test_killed_split_between_its_outputs_is_reported_and_repaired(data_project: Path, tmp_path: Path):
    # split writes two outputs (data/splits, then reports/split/summary.json): each is put in place
    # by one rename, so a kill between them leaves new splits beside the old summary, both complete.
    repo = copy_project(data_project, tmp_path / "repo")
    outs = [repo / "data" / "splits", repo / "reports" / "split" / "summary.json"]
    before = snapshot(*outs)
    killed_at(repo, "commit", 1, [*SPLIT, "--seed", "1"])  # before the first output: all as it was
    assert snapshot(*outs) == before and "up to date" in status(repo, "split")

    killed_at(repo, "committed", 1, [*SPLIT, "--seed", "1"])
    after = snapshot(*outs)
    assert after[str(outs[1])] == before[str(outs[1])]  # the old summary ...
    assert after[str(outs[0] / "manifest.csv")] != before[str(outs[0] / "manifest.csv")]  # ... new splits
    pd.read_parquet(outs[0] / "patches.parquet")  # complete, readable
    text = status(repo, "split")
    assert "modified:           data/splits" in text and "up to date" not in text

    left = leftovers(repo / "data", repo / "reports")
    assert [p.name.startswith(".splits.") for p in left] == [True]  # the swapped-out old splits

    out = run([*DVC, "repro", "split"], repo).stdout
    assert snapshot(*outs) == before and "up to date" in status(repo, "split")
    # DVC restored split from its run-cache without running it: the leftover is still there
    # (harmless in data/, but see the report: a .dvcignore for these names keeps them out of
    # directory hashes). The stage's next run removes it.
    assert "Stage 'split' is cached" in out and leftovers(repo / "data", repo / "reports") == left
    run([*DVC, "repro", "--force", "--single-item", "split"], repo)  # runs the command, not the run-cache
    assert snapshot(*outs) == before and leftovers(repo / "data", repo / "reports") == []
    assert "up to date" in status(repo, "split")


def test_killed_dvc_repro_is_reported_and_the_next_repro_recovers(data_project: Path, tmp_path: Path):
    repo = copy_project(data_project, tmp_path / "repo")
    lock = (repo / "dvc.lock").read_text()
    before = snapshot(repo / "data" / "frames")
    # A real change (the PNG level of the frames store), so dvc repro re-runs extract and what follows.
    params = (repo / "params.yaml").read_text()
    (repo / "params.yaml").write_text(params.replace("  level: 1\n", "  level: 3\n"))

    def writing() -> bool:
        return any(p.stat().st_size > 0 for p in (repo / "data").glob(".frames.*.tmp/shards/*.parquet"))

    assert kill_when([*DVC, "repro", "split"], repo, writing)  # dvc and the stage's process: one group
    text = status(repo, "extract")
    assert "extract" in text and "up to date" not in text
    # DVC removes a stage's outputs before running it: the locked store is gone, not half replaced.
    assert not (repo / "data" / "frames").exists() or snapshot(repo / "data" / "frames") == before
    out = run([*DVC, "repro", "split"], repo).stdout  # no stale lock; the leftover temporary is cleaned
    assert "Running stage 'extract'" in out and "Running stage 'split'" in out
    assert "up to date" in status(repo, "split")
    assert leftovers(repo / "data", repo / "reports") == []
    assert len(FramesStore(repo / "data" / "frames")) == len(FramesStore(data_project / "data" / "frames"))

    # Back to the old setting: dvc restores the first run's outputs (the same hashes as its lock).
    (repo / "params.yaml").write_text(params)
    run([*DVC, "repro", "split"], repo)
    assert (repo / "dvc.lock").read_text() == lock
    assert snapshot(repo / "data" / "frames") == before
