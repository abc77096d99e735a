"""Artifacts on disk: atomic writes, and the frames store (a few Parquet shards + an index).

DVC is slow with many small files, so frames are never one file each: shards of a few hundred
MB hold the losslessly encoded pixels; ``index.parquet`` holds every frame's metadata and
where its pixels are, so later stages can filter without touching the pixels.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import math
import os
import re
import shutil
import sys
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import imaging, schema
from pipeline.errors import InputError, PipelineError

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


class OutputError(PipelineError, OSError):
    """An output could not be written (disk full, permission denied, ...); what was there is kept.

    Also an OSError (same errno), so callers that catch OSError still do."""

    def __init__(self, path: str | Path, exc: OSError):
        OSError.__init__(self, exc.errno, exc.strerror or str(exc), str(path))
        self.path = Path(path)

    def __str__(self) -> str:
        return f"cannot write {self.path}: {self.strerror}; its previous content is left as it was"


# Temporaries are ``.<name>.<pid>.<8 random chars>.tmp`` beside their output (the pid: a later
# run can tell a killed run's leftovers from a live writer's); a directory's previous content is
# ``.<name>.old-<pid>`` for a moment where the platform cannot swap two directories atomically.
def _temp_prefix(out: Path) -> str:
    return f".{out.name}.{os.getpid()}."


def _stale_pattern(out: Path) -> re.Pattern:
    return re.compile(rf"\.{re.escape(out.name)}\.(?:(\d+)\.[a-z0-9_]{{8}}\.tmp|old-(\d+))")


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return False  # this process has no write to ``out`` open yet
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            path.unlink()


def remove_stale(out: str | Path) -> list[Path]:
    """Remove what a killed run (SIGKILL, power loss) left beside ``out``: temporaries and a
    backup of the previous directory. A backup is put back first when ``out`` itself is missing
    (the run died between its two renames). Returns the entries removed or restored."""
    out = Path(out)
    if not out.parent.is_dir():
        return []
    pattern = _stale_pattern(out)
    found = []
    for entry in sorted(out.parent.iterdir()):
        m = pattern.fullmatch(entry.name)
        if m is None or _alive(int(m.group(1) or m.group(2))):
            continue
        found.append(entry)
        if m.group(2) is not None and not (out.exists() or out.is_symlink()):
            os.replace(entry, out)
        else:
            _remove(entry)
    return found


def _exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one atomic step (Linux renameat2 RENAME_EXCHANGE); False
    where the platform or file system cannot."""
    if not sys.platform.startswith("linux"):
        return False
    libc = ctypes.CDLL(None, use_errno=True)
    renameat2 = getattr(libc, "renameat2", None)
    if renameat2 is None:
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _output_error(out: Path, tmp: Path, exc: OSError) -> OutputError | None:
    """The OSError of a write into ``tmp`` (the temporary of ``out``) as an OutputError naming
    ``out``; None for errors about other files (an unreadable input is not an output problem)."""
    if isinstance(exc, OutputError):
        return None
    name = exc.filename
    if name is None:
        # File objects' write / flush / close give no file name: a full disk or quota is ours.
        return OutputError(out, exc) if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS) else None
    try:
        rel = Path(os.fsdecode(name)).resolve().relative_to(tmp.resolve())
    except ValueError:
        return None
    return OutputError(out / rel if str(rel) != "." and tmp.is_dir() else out, exc)


@contextlib.contextmanager
def atomic_dir(out: str | Path) -> Iterator[Path]:
    """Yield a fresh temporary directory beside ``out``; on success it replaces ``out``.

    On any failure the temporary directory is removed and ``out`` is left as it was; a write
    that fails for lack of space or permission raises :class:`OutputError` naming ``out``.
    What a killed run left beside ``out`` is cleaned up first (:func:`remove_stale`).
    """
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale(out)
        tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=_temp_prefix(out), suffix=".tmp"))
    except OSError as exc:
        raise OutputError(out, exc) from exc
    try:
        try:
            yield tmp
        except OSError as exc:
            wrapped = _output_error(out, tmp, exc)
            if wrapped is None:
                raise
            raise wrapped from exc
        try:
            _publishable(tmp)
            if out.is_dir() and not out.is_symlink() and _exchange(tmp, out):
                _remove(tmp)  # now the previous content
                return
            old = None
            if out.exists() or out.is_symlink():
                old = out.with_name(f".{out.name}.old-{os.getpid()}")
                os.replace(out, old)
            try:
                os.replace(tmp, out)
            except BaseException:
                if old is not None:
                    os.replace(old, out)
                raise
            if old is not None:
                _remove(old)
        except OSError as exc:
            raise OutputError(out, exc) from exc
    except BaseException:
        _remove(tmp)
        raise


@contextlib.contextmanager
def atomic_file(out: str | Path, mode: str = "wb") -> Iterator:
    """Open a temporary file beside ``out``; it replaces ``out`` only if the block succeeds.

    A write that fails for lack of space or permission raises :class:`OutputError` naming
    ``out`` (and removes the temporary); ``out`` keeps its previous content."""
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        remove_stale(out)
        fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=_temp_prefix(out), suffix=".tmp")
    except OSError as exc:
        raise OutputError(out, exc) from exc
    try:
        try:
            with os.fdopen(fd, mode) as f:
                yield f
        except OSError as exc:
            wrapped = _output_error(out, Path(tmp), exc)
            if wrapped is None:
                raise
            raise wrapped from exc
        try:
            _publishable(Path(tmp))
            os.replace(tmp, out)
        except OSError as exc:
            raise OutputError(out, exc) from exc
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: str | Path, data) -> None:
    with atomic_file(path, "w") as f:
        json.dump(data, f, indent=2, sort_keys=True)
        f.write("\n")


def finite(value):
    """JSON without NaN (not valid JSON; DVC's metrics reader refuses it): NaN -> null."""
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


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


def _manifest_frames(manifest: Path) -> pd.DataFrame:
    """The frame_id and split columns of a split stage's ``manifest.csv`` (one row per patch)."""
    try:
        return pd.read_csv(manifest, usecols=["frame_id", "split"], dtype=str)
    except (OSError, ValueError) as exc:
        raise InputError(manifest, f"not a split manifest with frame_id and split columns ({exc})") from None


def frame_splits(manifest: str | Path) -> pd.Series:
    """Split of every frame of a split stage's ``manifest.csv`` (frame id -> train / val / test)."""
    table = _manifest_frames(Path(manifest))
    return table.drop_duplicates("frame_id").set_index("frame_id")["split"].sort_index()


def split_frame_ids(manifest: str | Path, split: str) -> set[str]:
    """Frame ids of one split of a split stage's ``manifest.csv`` (its patches' frames)."""
    manifest = Path(manifest)
    table = _manifest_frames(manifest)
    ids = set(table.loc[table["split"] == split, "frame_id"])
    if not ids:
        raise InputError(manifest, f"no frames in split {split!r} (splits: {sorted(set(table['split']))})")
    return ids
