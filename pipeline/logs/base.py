"""What every log reader yields, and the registry that picks a reader by file content.

A reader only walks the file structure: it yields one :class:`LogImage` per camera image,
cheap to create, whose pixels are fetched and decoded only if the frame is kept. That is what
lets extraction touch one frame in twenty (the every-Nth rule lives in ``pipeline.frames``).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from pipeline import imaging


@dataclass
class LogImage:
    """One camera image in a log, not yet decoded.

    ``fetch`` returns the payload (bytes, or an RGB array for video) and must be called before
    the reader advances; ``encoding`` says how :func:`decode` turns it into RGB.
    """

    camera: str  # "upper", "lower", or a topic/stream name for non-NAO sources
    timestamp_ns: int
    encoding: str  # "bhuman_jpeg", a RAW_ENCODINGS name, "compressed", or "rgb_array"
    fetch: Callable[[], bytes | np.ndarray]
    width: int = 0  # pixels; 0 where only the payload knows
    height: int = 0
    step: int = 0
    offset: int | None = None  # byte offset in the file, for error messages
    name: str | None = None  # original file name for image folders
    key: str | None = None  # image folders: what names the frame in its id (the file's path, see frame_id)


def decode(encoding: str, payload: bytes | np.ndarray, width: int, height: int, step: int = 0) -> np.ndarray:
    """Payload of a :class:`LogImage` -> RGB uint8 (H, W, 3). Raises ``imaging.FrameError``."""
    if encoding == "rgb_array":
        return np.asarray(payload)
    if encoding == "bhuman_jpeg":
        return imaging.decode_bhuman_jpeg(bytes(payload), width // 2, height)
    if encoding == "compressed":
        return imaging.decode_compressed(bytes(payload))
    return imaging.decode_raw(bytes(payload), encoding, width, height, step)


@dataclass
class SourceInfo:
    """What a reader knows about a whole log before or while reading it."""

    format: str
    condition: str | None = None  # deployment condition (location/scenario, environment)
    # False for folders of already-exported images: the team chose those frames, keep them all.
    every_nth_applies: bool = True
    extra: dict = field(default_factory=dict)


@dataclass
class ReadReport:
    """Filled in by the reader as it goes; extraction adds its own counts."""

    truncated: bool = False
    dropped_bytes: int = 0
    problems: list[str] = field(default_factory=list)
    # Images the reader found but could not hand out (impossible size fields, undecodable
    # messages): one "where: why" line each, counted as corrupt frames by extraction.
    skipped: list[str] = field(default_factory=list)


class LogReader(Protocol):
    """A log format. ``sniff`` looks at the first bytes (and the path, for containers such as
    video that OpenCV must probe); ``open`` returns source info and the image iterator."""

    name: str

    def sniff(self, path: Path, head: bytes) -> bool: ...

    def open(self, path: Path, report: ReadReport) -> tuple[SourceInfo, Iterator[LogImage]]: ...
