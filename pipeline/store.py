"""Artifacts on disk: atomic writes, and the frames store (a few Parquet shards + an index).

DVC is slow with many small files, so frames are never one file each: shards of a few hundred
MB hold the losslessly encoded pixels; ``index.parquet`` holds every frame's metadata and
where its pixels are, so later stages can filter without touching the pixels.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import imaging, schema
from pipeline.errors import InputError

SHARD_DIR = "shards"
INDEX_FILE = "index.parquet"
ROW_GROUP_ROWS = 32  # small row groups: reading one frame reads little more than that frame


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _publishable(path: Path) -> None:
    """mkstemp/mkdtemp create private (0600/0700) entries; give outputs the usual umask modes."""
    mode = 0o777 if path.is_dir() else 0o666
    os.chmod(path, mode & ~_umask())


@contextlib.contextmanager
def atomic_dir(out: str | Path) -> Iterator[Path]:
    """Yield a fresh temporary directory beside ``out``; on success it replaces ``out``.

    On any failure the temporary directory is removed and ``out`` is left as it was.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp"))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists() or out.is_symlink():
        old = out.with_name(f".{out.name}.old-{os.getpid()}")
        os.replace(out, old)
    _publishable(tmp)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True) if old.is_dir() else old.unlink()


@contextlib.contextmanager
def atomic_file(out: str | Path, mode: str = "wb") -> Iterator:
    """Open a temporary file beside ``out``; it replaces ``out`` only if the block succeeds."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        _publishable(Path(tmp))
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: str | Path, data) -> None:
    with atomic_file(path, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.write("\n")


def write_table(path: str | Path, rows: list[dict] | pd.DataFrame, table_schema: pa.Schema) -> None:
    """A whole table in one Parquet file, checked against its schema, atomically."""
    df = rows if isinstance(rows, pd.DataFrame) else pd.DataFrame(rows, columns=table_schema.names)
    table = pa.Table.from_pandas(df[table_schema.names], schema=table_schema, preserve_index=False)
    with atomic_file(path) as f:
        pq.write_table(table.replace_schema_metadata(None), f, compression="zstd")


def read_table(path: str | Path, table_schema: pa.Schema) -> pd.DataFrame:
    """Read a table written by :func:`write_table`; a clear error if it is not that table."""
    path = Path(path)
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise InputError(path, f"not a readable Parquet table ({exc})") from exc
    missing = [n for n in table_schema.names if n not in table.column_names]
    if missing:
        raise InputError(path, f"missing columns {missing}; is this the right artifact?")
    return table.select(table_schema.names).cast(table_schema).to_pandas()


class FramesWriter:
    """Append frames (metadata + encoded pixels) into shards in ``directory``; ``close`` writes
    the index. Use inside :func:`atomic_dir` so a failed run leaves no half store."""

    def __init__(self, directory: Path, shard_bytes: int = 256 << 20):
        self.directory = Path(directory)
        (self.directory / SHARD_DIR).mkdir(parents=True, exist_ok=True)
        self.shard_bytes = shard_bytes
        self._rows: list[dict] = []
        self._writer: pq.ParquetWriter | None = None
        self._shard_name = ""
        self._shard_size = 0
        self._shard_count = 0
        self._shard_rows = 0
        self._index: list[dict] = []
        self._ids: set[str] = set()

    def add(self, meta: dict, image: bytes) -> None:
        if meta["frame_id"] in self._ids:
            raise ValueError(f"duplicate frame id {meta['frame_id']}")
        self._ids.add(meta["frame_id"])
        if self._writer is None:
            self._shard_name = f"{SHARD_DIR}/part-{self._shard_count:05d}.parquet"
            self._writer = pq.ParquetWriter(
                self.directory / self._shard_name, schema.FRAMES,
                compression={name: ("none" if name == "image" else "zstd") for name in schema.FRAMES.names},
            )
            self._shard_count += 1
            self._shard_rows = self._shard_size = 0
        self._rows.append({**meta, "image": image})
        self._index.append({**meta, "shard": self._shard_name, "row": self._shard_rows})
        self._shard_rows += 1
        self._shard_size += len(image)
        if len(self._rows) >= ROW_GROUP_ROWS:
            self._flush_rows()
        if self._shard_size >= self.shard_bytes:
            self._close_shard()

    def _flush_rows(self) -> None:
        if self._rows:
            self._writer.write_table(pa.Table.from_pylist(self._rows, schema=schema.FRAMES))
            self._rows = []

    def _close_shard(self) -> None:
        self._flush_rows()
        self._writer.close()
        self._writer = None

    def close(self) -> pd.DataFrame:
        if self._writer is not None:
            self._close_shard()
        index = pd.DataFrame(self._index, columns=schema.FRAME_INDEX.names)
        table = pa.Table.from_pandas(index, schema=schema.FRAME_INDEX, preserve_index=False)
        pq.write_table(table.replace_schema_metadata(None), self.directory / INDEX_FILE, compression="zstd")
        return index

    @property
    def shards(self) -> int:
        return self._shard_count


class FramesStore:
    """Read access to a frames store: the index as a DataFrame, frames as RGB arrays."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        index_path = self.directory / INDEX_FILE
        if not index_path.is_file():
            raise InputError(self.directory, f"not a frames store (no {INDEX_FILE}); run `python -m pipeline extract` first")
        self.index = read_table(index_path, schema.FRAME_INDEX)

    def __len__(self) -> int:
        return len(self.index)

    def frames(self, frame_ids: Iterable[str] | None = None) -> Iterator[tuple[dict, np.ndarray]]:
        """Yield ``(metadata, rgb)`` in index order (optionally only ``frame_ids``), shard by shard."""
        index = self.index
        if frame_ids is not None:
            wanted = set(frame_ids)
            index = index[index["frame_id"].isin(wanted)]
            if len(index) != len(wanted):
                unknown = sorted(wanted - set(index["frame_id"]))[:5]
                raise KeyError(f"frame ids not in {self.directory}: {unknown}")
        for shard, group in index.groupby("shard", sort=True):
            pf = pq.ParquetFile(self.directory / shard)
            rows = set(group["row"])
            offset = 0
            for rg in range(pf.num_row_groups):
                n = pf.metadata.row_group(rg).num_rows
                if rows.isdisjoint(range(offset, offset + n)):
                    offset += n
                    continue
                images = pf.read_row_group(rg, columns=["frame_id", "image"]).to_pydict()
                by_id = dict(zip(images["frame_id"], images["image"]))
                for meta in group[(group["row"] >= offset) & (group["row"] < offset + n)].to_dict("records"):
                    yield meta, imaging.decode_lossless(by_id[meta["frame_id"]], meta["codec"], meta["width"], meta["height"])
                offset += n

    def image(self, frame_id: str) -> np.ndarray:
        return next(self.frames([frame_id]))[1]
