"""Log readers behind one registry: the format is detected from content, not the extension.

A team adds its own format with :func:`register` (an object with ``name``, ``sniff`` and
``open``, see :class:`pipeline.logs.base.LogReader`).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import InputError
from pipeline.logs.base import LogImage, LogReader, ReadReport, SourceInfo, decode

_READERS: list[LogReader] = []
SNIFF_BYTES = 64


def register(reader: LogReader) -> None:
    """Add a reader; later registrations are tried first, so a team can override ours."""
    _READERS.insert(0, reader)


def readers() -> list[LogReader]:
    _ensure_builtin()
    return list(_READERS)


def detect(path: Path) -> LogReader:
    """The reader whose ``sniff`` accepts ``path``; a clear error when none does."""
    _ensure_builtin()
    path = Path(path)
    if path.is_dir():
        head = b""
    else:
        try:
            with open(path, "rb") as f:
                head = f.read(SNIFF_BYTES)
        except OSError as exc:
            raise InputError(path, f"cannot open: {exc.strerror or exc}") from exc
        if not head:
            raise InputError(path, "file is empty")
    for reader in _READERS:
        if reader.sniff(path, head):
            return reader
    names = ", ".join(r.name for r in _READERS)
    raise InputError(path, f"unknown log format (first bytes {head[:8]!r}); readers tried: {names}")


_BUILTIN_LOADED = False


def _ensure_builtin() -> None:
    global _BUILTIN_LOADED
    if _BUILTIN_LOADED:
        return
    from pipeline.logs import bhuman, folder, mcap, video

    # Most specific first; user registrations (via register) go in front of these.
    _READERS.extend([bhuman.READER, mcap.READER, folder.READER, video.READER])
    _BUILTIN_LOADED = True


__all__ = ["LogImage", "LogReader", "ReadReport", "SourceInfo", "decode", "detect", "readers", "register"]
