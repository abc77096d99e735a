"""Atomic outputs and artifact tables: a failed write never damages what was there."""

from __future__ import annotations

import os
import stat

import pandas as pd
import pyarrow as pa
import pytest

from pipeline import schema
from pipeline.errors import InputError
from pipeline.store import FramesStore, atomic_dir, atomic_file, read_table, write_table


def test_atomic_dir_replaces_on_success_and_keeps_the_old_one_on_failure(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("previous run")
    with pytest.raises(RuntimeError):
        with atomic_dir(out) as tmp:
            (tmp / "half.txt").write_text("half written")
            raise RuntimeError("killed mid-run")
    assert sorted(p.name for p in out.iterdir()) == ["old.txt"]
    with atomic_dir(out) as tmp:
        (tmp / "new.txt").write_text("new run")
    assert sorted(p.name for p in out.iterdir()) == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temp or backup left


def test_atomic_file_and_umask_modes(tmp_path):
    target = tmp_path / "t.bin"
    target.write_bytes(b"old")
    with pytest.raises(ValueError):
        with atomic_file(target) as f:
            f.write(b"new but broken")
            raise ValueError
    assert target.read_bytes() == b"old"
    old_mask = os.umask(0o022)
    try:
        with atomic_file(target) as f:
            f.write(b"new")
        with atomic_dir(tmp_path / "d") as d:
            (d / "x").write_text("x")
    finally:
        os.umask(old_mask)
    assert target.read_bytes() == b"new"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o755


def test_table_round_trip_and_wrong_tables(tmp_path):
    rows = [{"frame_id": "a_upper_000001", "source": "a", "camera": "upper", "timestamp_ns": 5, "frame_number": 1,
             "condition": None, "cls": "ball", "x1": 1.0, "y1": 2.0, "x2": 3.0, "y2": 4.0, "cx": 2.0, "cy": 3.0,
             "r": 1.0, "visible_fraction": 1.0, "cut_by_border": False, "occluded": True}]
    path = tmp_path / "truth.parquet"
    write_table(path, rows, schema.TRUTH)
    back = read_table(path, schema.TRUTH)
    got = back.iloc[0]
    assert (got["frame_id"], got["timestamp_ns"], got["r"], bool(got["occluded"])) == ("a_upper_000001", 5, 1.0, True)
    assert pd.isna(got["condition"])
    assert pa.Schema.from_pandas(back, preserve_index=False).names == schema.TRUTH.names
    other = tmp_path / "other.parquet"
    pd.DataFrame({"x": [1]}).to_parquet(other)
    with pytest.raises(InputError, match=r"other\.parquet: missing columns \['frame_id'"):
        read_table(other, schema.TRUTH)
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not parquet")
    with pytest.raises(InputError, match=r"junk\.parquet: not a readable Parquet table"):
        read_table(junk, schema.TRUTH)


def test_frames_store_needs_an_index(tmp_path):
    with pytest.raises(InputError, match="not a frames store .* run `python -m pipeline extract` first"):
        FramesStore(tmp_path)


def test_frame_ids_are_safe_file_names():
    assert schema.frame_id("game 1/robot#3", "upper", 42) == "game-1-robot-3_upper_000042"
    assert schema.safe_name("///") == "unnamed"
