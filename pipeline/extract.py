"""Stage ``extract``: robot logs, videos and image folders -> the frames store.

The core is :func:`pipeline.frames.write_store` (the every-Nth selection, parallel decode /
encode, per-source reports); the stage times it and sums it up for the command line.
"""

from __future__ import annotations

import collections
import time
from dataclasses import dataclass
from pathlib import Path

from pipeline.frames import ExtractConfig, SourceReport, write_store


@dataclass
class ExtractResult:
    reports: list[SourceReport]
    frames: int
    shards: int
    bytes_in: int
    seconds: float

    def summary(self) -> str:
        seen = sum(sum(r.seen.values()) for r in self.reports)
        kept: collections.Counter[str] = collections.Counter()
        for r in self.reports:
            kept.update(r.kept)
        corrupt = sum(r.corrupt for r in self.reports)
        truncated = sum(r.truncated for r in self.reports)
        per_camera = ", ".join(f"{n} {c}" for c, n in sorted(kept.items()))
        rate = self.frames / self.seconds if self.seconds else 0.0
        mbps = self.bytes_in / 1e6 / self.seconds if self.seconds else 0.0
        return (
            f"extract: {len(self.reports)} sources, {seen} images seen, {self.frames} kept ({per_camera}), "
            f"{corrupt} corrupt, {truncated} truncated; {self.shards} shards; "
            f"{self.seconds:.1f} s ({rate:.1f} kept frames/s, {mbps:.0f} MB/s of input)"
        )


def _size(path: Path) -> int:
    return path.stat().st_size if path.is_file() else sum(p.stat().st_size for p in path.rglob("*") if p.is_file())




def extract(inputs: list[Path], out: Path, config: ExtractConfig, png_dir: Path | None = None,
            progress: bool = True) -> ExtractResult:
    """The frames store at ``out`` from ``inputs`` (:func:`pipeline.frames.write_store`), timed."""
    start = time.perf_counter()
    reports, frames, shards = write_store(inputs, out, config, png_dir, progress)
    bytes_in = sum(_size(Path(r.path)) for r in reports)
    return ExtractResult(reports, frames, shards, bytes_in, time.perf_counter() - start)
