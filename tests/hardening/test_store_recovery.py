"""pipeline.store after a killed run: what the dead run left beside an output is removed (or put
back) by the next write of that output; a live writer's temporaries are left alone; a folder is
swapped in by one atomic exchange where the platform has one."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from pipeline import store


def _dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_the_next_write_removes_a_killed_runs_temporaries(tmp_path):
    out = tmp_path / "labels.parquet"
    out.write_bytes(b"previous")
    dead, alive = _dead_pid(), os.getppid()
    (tmp_path / f".labels.parquet.{dead}.abcd_123.tmp").write_bytes(b"half")
    (tmp_path / f".labels.parquet.{alive}.abcd_123.tmp").write_bytes(b"another process, writing")
    (tmp_path / f".other.parquet.{dead}.abcd_123.tmp").write_bytes(b"not this output's")
    with store.atomic_file(out) as f:
        f.write(b"new")
    assert out.read_bytes() == b"new"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([
        "labels.parquet", f".labels.parquet.{alive}.abcd_123.tmp", f".other.parquet.{dead}.abcd_123.tmp"])


def test_a_folder_moved_aside_by_a_killed_run_is_put_back(tmp_path):
    # The fallback without an atomic exchange: killed after "out -> .out.old-PID", before "tmp -> out".
    dead = _dead_pid()
    old = tmp_path / f".frames.old-{dead}"
    old.mkdir()
    (old / "index.parquet").write_bytes(b"previous store")
    new = tmp_path / f".frames.{dead}.x1y2z3w4.tmp"
    new.mkdir()
    (new / "index.parquet").write_bytes(b"complete, never put in place")
    assert store.remove_stale(tmp_path / "frames") == [new, old]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]
    assert (tmp_path / "frames" / "index.parquet").read_bytes() == b"previous store"
    # With the output there, a backup is stale and goes.
    old.mkdir()
    store.remove_stale(tmp_path / "frames")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="renameat2 is Linux's")
def test_a_folder_is_swapped_in_one_step(tmp_path, monkeypatch):
    out = tmp_path / "frames"
    out.mkdir()
    (out / "a").write_text("old")
    calls = []
    exchange = store._exchange
    monkeypatch.setattr(store, "_exchange", lambda a, b: calls.append(exchange(a, b)) or calls[-1])
    renames = []
    replace = os.replace
    monkeypatch.setattr(os, "replace", lambda a, b: renames.append((a, b)) or replace(a, b))
    with store.atomic_dir(out) as tmp:
        (tmp / "b").write_text("new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]
    assert [p.name for p in out.iterdir()] == ["b"]
    if calls == [True]:  # the file system swapped the two folders: no moment without ``out``
        assert renames == []
    else:  # e.g. a file system without RENAME_EXCHANGE: the two renames
        assert len(renames) == 2


def test_output_errors_are_os_errors_naming_the_output(tmp_path):
    import errno

    err = store.OutputError(tmp_path / "x.json", OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)))
    assert isinstance(err, OSError) and err.errno == errno.ENOSPC and err.filename == str(tmp_path / "x.json")
    assert str(err) == f"cannot write {tmp_path / 'x.json'}: {os.strerror(errno.ENOSPC)}; its previous content is " \
                       "left as it was"
