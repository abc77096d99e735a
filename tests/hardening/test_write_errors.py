"""Disk full / permission denied on an output: ``python -m pipeline`` exits 1 with one line naming
the output and the OS's reason (no traceback), the previous output is left byte-identical and no
temporary is left beside it. The tests run as root (permissions do not stop root), so ENOSPC and
EACCES are raised from monkeypatched writes, in-process through ``pipeline.cli.main``; one real
permission test runs where the user is not root."""

from __future__ import annotations

import errno
import io
import os
import shutil
from pathlib import Path

import pytest
import yaml
from hardening_helpers import leftovers, snapshot

from pipeline import store
from pipeline.cli import main

ENOSPC = os.strerror(errno.ENOSPC)  # "No space left on device"
EACCES = os.strerror(errno.EACCES)  # "Permission denied"


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    """Two small simulated logs, their frames store and pseudo-labels (in-process)."""
    root = tmp_path_factory.mktemp("write-errors")
    params = yaml.safe_load((Path(__file__).resolve().parents[2] / "params.yaml").read_text())
    params["simulate"].update(logs=2, frames_per_log=20, environments=["indoor"], workers=1)
    params["extract"].update(every_nth=10, workers=1)
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    p = ["--params", str(root / "params.yaml"), "--quiet"]
    assert main([*p, "simulate", "--out", str(root / "logs"), "--truth", str(root / "truth.parquet")]) == 0
    assert main([*p, "extract", "--input", str(root / "logs"), "--out", str(root / "frames")]) == 0
    assert main([*p, "prelabel", "--frames", str(root / "frames"), "--out", str(root / "labels" / "pseudo.parquet"),
                 "--truth", str(root / "truth.parquet"), "--report", str(root / "report")]) == 0
    return root


@pytest.fixture
def case(work: Path, tmp_path: Path) -> Path:
    """A private copy of the module's outputs (a test may damage its own)."""
    dst = tmp_path / "w"
    shutil.copytree(work, dst)
    return dst


def _args(root: Path, *cmd: str) -> list[str]:
    return ["--params", str(root / "params.yaml"), "--quiet", *cmd]


def _extract(root: Path) -> list[str]:
    return _args(root, "extract", "--input", str(root / "logs"), "--out", str(root / "frames"))


def _prelabel(root: Path) -> list[str]:
    return _args(root, "prelabel", "--frames", str(root / "frames"), "--out", str(root / "labels" / "pseudo.parquet"),
                 "--truth", str(root / "truth.parquet"), "--report", str(root / "report"))


def _fails_cleanly(argv: list[str], root: Path, capsys, path: Path, reason: str) -> str:
    before = snapshot(root)
    capsys.readouterr()
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err, err
    assert str(path) in err and reason in err, err
    assert snapshot(root) == before  # previous outputs byte-identical, nothing added
    assert leftovers(root) == []
    return err


def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, ENOSPC)


def test_disk_full_while_writing_the_frames_store(case, capsys, monkeypatch):
    # The store's shards are written by pyarrow into the temporary folder: fail after some rows.
    calls = {"n": 0}
    add = store.FramesWriter.add

    def add_then_full(self, meta, image):
        calls["n"] += 1
        if calls["n"] > 5:
            _enospc()
        return add(self, meta, image)

    monkeypatch.setattr(store.FramesWriter, "add", add_then_full)
    err = _fails_cleanly(_extract(case), case, capsys, case / "frames", ENOSPC)
    assert "previous content is left as it was" in err


def test_disk_full_when_the_new_frames_store_replaces_the_old(case, capsys, monkeypatch):
    # The last step: the complete temporary folder swapped in (renameat2 exchange, else two renames).
    monkeypatch.setattr(store, "_exchange", lambda a, b: _enospc())
    _fails_cleanly(_extract(case), case, capsys, case / "frames", ENOSPC)
    monkeypatch.setattr(store, "_exchange", lambda a, b: False)
    real_replace = os.replace

    def replace(src, dst):
        if Path(dst) == case / "frames" and str(src).endswith(".tmp"):  # the old store is moved aside already:
            _enospc()                                                   # it must be put back
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    _fails_cleanly(_extract(case), case, capsys, case / "frames", ENOSPC)


class _FullDisk(io.RawIOBase):
    """A file whose writes fail with ENOSPC after ``room`` bytes."""

    def __init__(self, f, room: int):
        self.f, self.room = f, room

    def writable(self):
        return True

    def write(self, b):
        if self.room < len(b):
            _enospc()
        self.room -= len(b)
        return self.f.write(b)

    def close(self):
        self.f.close()
        super().close()


def test_disk_full_while_writing_a_table(case, capsys, monkeypatch):
    real_fdopen = os.fdopen
    monkeypatch.setattr(os, "fdopen", lambda fd, mode="r", *a, **k: _FullDisk(real_fdopen(fd, mode, *a, **k), 100)
                        if "b" in mode else real_fdopen(fd, mode, *a, **k))
    _fails_cleanly(_prelabel(case), case, capsys, case / "labels" / "pseudo.parquet", ENOSPC)


def test_permission_denied_creating_the_temporary(case, capsys, monkeypatch):
    def denied(*args, dir=None, **kwargs):
        raise PermissionError(errno.EACCES, EACCES, dir)

    monkeypatch.setattr(store.tempfile, "mkstemp", denied)
    _fails_cleanly(_prelabel(case), case, capsys, case / "labels" / "pseudo.parquet", EACCES)
    monkeypatch.setattr(store.tempfile, "mkdtemp", denied)
    _fails_cleanly(_extract(case), case, capsys, case / "frames", EACCES)


def test_permission_denied_on_the_final_rename_of_a_report(case, capsys, monkeypatch):
    real_replace = os.replace
    target = case / "report" / "quality.json"

    def replace(src, dst):
        if Path(dst) == target:
            raise PermissionError(errno.EACCES, EACCES, str(src), None, str(dst))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    before = snapshot(case / "report")
    assert main(_prelabel(case)) == 1
    err = capsys.readouterr().err
    assert f"cannot write {target}: {EACCES}" in err and "Traceback" not in err
    assert snapshot(case / "report") == before and leftovers(case) == []


def test_other_os_errors_exit_1_without_a_traceback(case, capsys, monkeypatch):
    # An OSError outside pipeline.store (here: reading the frames store) is reported the same way.
    def unreadable(self, *args, **kwargs):
        raise OSError(errno.EIO, os.strerror(errno.EIO), str(case / "frames" / "index.parquet"))

    monkeypatch.setattr(store.FramesStore, "__init__", unreadable)
    assert main(_prelabel(case)) == 1
    err = capsys.readouterr().err
    assert err.strip() == f"error: {case / 'frames' / 'index.parquet'}: {os.strerror(errno.EIO)}"


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through any permission bits")
def test_real_permission_denied(case, capsys):
    labels = case / "labels"
    labels.chmod(0o555)
    try:
        _fails_cleanly(_prelabel(case), case, capsys, labels / "pseudo.parquet", EACCES)
    finally:
        labels.chmod(0o755)
