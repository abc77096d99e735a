"""Frames from robot logs, videos and image folders: finding the sources (:func:`discover`),
SimRobot's every-Nth rule (:class:`EveryNth`), writing the kept frames to a frames store
(:func:`write_store`, the extract stage's core, which evaluate runs on labelled image sets too)
and reading them without a store (:func:`iter_frames`, for detect): both keep the same frames
under the same ids.

Readers walk each file's structure and yield lazy images; :class:`EveryNth` decides which to
keep; only kept images are fetched, then (in a store) decoded and losslessly re-encoded on a
thread pool (the codecs release the GIL), in order, into the store's shards.
"""

from __future__ import annotations

import collections
import contextlib
import os
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import imaging, logs, schema, store
from pipeline.errors import InputError
from pipeline.imaging import FrameError
from pipeline.limits import setting
from pipeline.logs.base import LogImage, LogReader, ReadReport

Frame = tuple[dict, np.ndarray]


@dataclass
class ExtractConfig:
    """``extract`` section of params.yaml."""

    input: str = "data/sim/logs"  # what dvc.yaml passes as --input (file or folder)
    every_nth: int = setting(20, ge=1)  # keep the Nth, 2Nth, ... upper image (and the lower images after it)
    codec: str = setting("png", choices=imaging.STORE_CODECS)  # lossless codec of stored frames: png, webp, zstd
    level: int = 1  # codec compression level (png 0-9, zstd 1-22; ignored by webp)
    workers: int = setting(0, ge=0)  # threads for decode/encode; 0 = one per CPU core
    shard_mb: int = setting(256, ge=1)  # target size of one Parquet shard


class EveryNth:
    """SimRobot's rule, as intended: a counter advances on upper images only; the Nth, 2Nth, ...
    (1-based) are kept, each with the lower image(s) that follow it; lower images before the
    first upper image are kept too. Other cameras (videos, MCAP topics) count on their own.

    SimRobot's implementation also advances the counter on later non-camera frames while a
    skipped image stays "current", so its actual choice drifts with what was logged; we
    implement the documented rule instead.
    """

    def __init__(self, n: int):
        self.n = n
        self.counts: collections.Counter[str] = collections.Counter()
        self.upper_kept = True

    def keep(self, camera: str) -> bool:
        if camera == "lower":
            return self.upper_kept
        self.counts[camera] += 1
        kept = self.counts[camera] % self.n == 0
        if camera == "upper":
            self.upper_kept = kept
        return kept


@dataclass
class Source:
    path: Path
    reader: LogReader
    name: str


@dataclass
class SourceReport:
    """What happened to one input: the per-log report (JSON, no timings, so it is reproducible)."""

    source: str
    path: str
    format: str
    condition: str | None
    seen: dict[str, int] = field(default_factory=dict)
    kept: dict[str, int] = field(default_factory=dict)
    not_selected: int = 0
    corrupt: int = 0
    corrupt_frames: list[str] = field(default_factory=list)
    truncated: bool = False
    dropped_bytes: int = 0
    problems: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def discover(inputs: list[Path]) -> list[Source]:
    """Files and folders -> sources. A folder holding logs or videos contributes each of them;
    a folder holding only images is one image-folder source. Unrecognised files inside a
    folder are skipped; an unrecognised file named directly is an error."""
    sources: list[Source] = []
    for raw in inputs:
        path = Path(raw)
        if not path.exists():
            raise InputError(path, "no such file or folder")
        if path.is_file():
            sources.append(Source(path, logs.detect(path), path.stem))
            continue
        found = []
        # Hidden entries (.git, .dvc/cache, editor files) are never sources.
        visible = (p for p in path.rglob("*") if not any(part.startswith(".") for part in p.relative_to(path).parts))
        for f in sorted(p for p in visible if p.is_file()):
            try:
                found.append(Source(f, logs.detect(f), f.stem))
            except InputError:
                continue  # not a log: an image, a sidecar file, ...
        if found:
            sources.extend(found)
            continue
        sources.append(Source(path, logs.detect(path), path.name))  # an image folder, checked on opening
    seen: dict[str, Path] = {}
    for s in sources:
        key = schema.safe_name(s.name)
        if key in seen:
            raise InputError(s.path, f"source name {key!r} is also used by {seen[key]}; rename one of them")
        seen[key] = s.path
    return sources


def _encode(image: LogImage, payload, codec: str, level: int, want_png: bool) -> tuple[bytes, int, int, bytes | None]:
    """Per-frame work (runs on the pool): decode to RGB, encode losslessly for the store."""
    rgb = logs.decode(image.encoding, payload, image.width, image.height, image.step)
    data = imaging.encode_lossless(rgb, codec, level)
    png = None
    if want_png:
        png = data if codec == "png" else imaging.encode_lossless(rgb, "png", 1)
    return data, rgb.shape[1], rgb.shape[0], png


def _png_name(camera: str, timestamp_ns: int, frame_number: int, used: set[str]) -> str:
    """SimRobot's ``upper_%06d.png`` naming by timestamp (ms); frame number on a clash."""
    name = f"{schema.safe_name(camera)}_{timestamp_ns // 1_000_000:06d}.png"
    if name in used:
        name = f"{schema.safe_name(camera)}_{timestamp_ns // 1_000_000:06d}_{frame_number:06d}.png"
    used.add(name)
    return name


def write_store(inputs: list[Path], out: Path, config: ExtractConfig, png_dir: Path | None = None,
                progress: bool = True) -> tuple[list[SourceReport], int, int]:
    """Read every input, keep every Nth frame, write the frames store at ``out`` atomically (and
    with ``png_dir`` each kept frame as a PNG file there); returns the per-source reports, the
    frames written and the shards.

    All inputs are opened (and their headers checked) before any work starts, so a bad file
    fails the run at once and ``out`` keeps its previous content.
    """
    sources = discover(inputs)
    for s in sources:  # fail fast: headers of every input, before writing anything
        try:
            _, images = s.reader.open(s.path, ReadReport())
        except InputError as exc:
            if s.path.is_dir():  # a folder without logs that is no image folder either
                raise InputError(s.path, f"no logs, videos or images found ({exc.problem})") from None
            raise
        getattr(images, "close", lambda: None)()
    workers = config.workers or os.cpu_count() or 1
    reports: list[SourceReport] = []
    with store.atomic_dir(out) as tmp_out, _optional_dir(png_dir) as tmp_png, \
            ThreadPoolExecutor(workers, thread_name_prefix="extract") as pool:
        writer = store.FramesWriter(tmp_out, shard_bytes=config.shard_mb << 20)
        for s in sources:
            reports.append(_extract_source(s, writer, pool, workers, config, tmp_png, progress))
        index = writer.close()
        store.write_json(tmp_out / "report.json", {"every_nth": config.every_nth, "codec": config.codec,
                                                   "sources": [r.as_dict() for r in reports]})
    return reports, len(index), writer.shards


def _optional_dir(path: Path | None):
    return store.atomic_dir(path) if path is not None else contextlib.nullcontext()


def _extract_source(s: Source, writer: store.FramesWriter, pool: ThreadPoolExecutor, workers: int,
                    config: ExtractConfig, png_dir: Path | None, progress: bool) -> SourceReport:
    read_report = ReadReport()
    info, images = s.reader.open(s.path, read_report)
    report = SourceReport(source=schema.safe_name(s.name), path=str(s.path), format=info.format, condition=info.condition)
    select = EveryNth(config.every_nth)
    pending: collections.deque[tuple[dict, Future]] = collections.deque()
    png_sub = None
    if png_dir is not None:
        png_sub = png_dir / report.source
        png_sub.mkdir(parents=True, exist_ok=True)
    png_names: set[str] = set()

    def drain(limit: int) -> None:
        while len(pending) > limit:
            meta, fut = pending.popleft()
            try:
                data, width, height, png = fut.result()
            except FrameError as exc:
                report.corrupt += 1
                report.corrupt_frames.append(f"frame {meta['frame_number']} ({_where(meta)}): {exc}")
                continue
            meta.update(width=width, height=height)
            meta.pop("_offset")
            writer.add(meta, data)
            report.kept[meta["camera"]] = report.kept.get(meta["camera"], 0) + 1
            if png_sub is not None:
                (png_sub / _png_name(meta["camera"], meta["timestamp_ns"], meta["frame_number"], png_names)).write_bytes(png)

    bar = tqdm(images, desc=report.source[:32], unit="img", disable=None if progress else True, mininterval=1.0, leave=False)
    try:
        for number, image in enumerate(bar):
            report.seen[image.camera] = report.seen.get(image.camera, 0) + 1
            if info.every_nth_applies and not select.keep(image.camera):
                report.not_selected += 1
                continue
            meta = {
                "frame_id": schema.frame_id(s.name, image.camera, number, image.key), "source": report.source,
                "source_path": str(s.path), "source_format": info.format, "camera": image.camera,
                "timestamp_ns": image.timestamp_ns, "frame_number": number, "width": image.width,
                "height": image.height, "condition": info.condition, "original_name": image.name,
                "codec": config.codec, "_offset": image.offset,
            }
            try:
                payload = image.fetch()
            except FrameError as exc:
                report.corrupt += 1
                report.corrupt_frames.append(f"frame {number} ({_where(meta)}): {exc}")
                continue
            pending.append((meta, pool.submit(_encode, image, payload, config.codec, config.level, png_sub is not None)))
            drain(2 * workers + 2)
        drain(0)
    finally:
        bar.close()
        getattr(images, "close", lambda: None)()
    report.truncated = read_report.truncated
    report.dropped_bytes = read_report.dropped_bytes
    report.problems = list(read_report.problems)
    report.corrupt += len(read_report.skipped)
    report.corrupt_frames.extend(read_report.skipped)
    return report


def _where(meta: dict) -> str:
    if meta.get("_offset") is not None:
        return f"byte {meta['_offset']}"
    return meta.get("original_name") or f"{meta['camera']} at {meta['timestamp_ns']} ns"


def iter_frames(inputs: Iterable[str | Path], every_nth: int = 1, frame_ids: Iterable[str] | None = None,
                problems: list[str] | None = None) -> Iterator[Frame]:
    """(meta, rgb) of every frame of ``inputs``: frames store folders, or logs / videos / image
    folders read as :func:`write_store` reads them (same frame ids, same every-Nth rule), without
    writing a store. ``frame_ids``: only these (a store reads only them). Corrupt frames are
    skipped, one line each appended to ``problems``."""
    wanted = None if frame_ids is None else set(frame_ids)
    stores, others = [], []
    for raw in inputs:
        path = Path(raw)
        (stores if (path / store.INDEX_FILE).is_file() else others).append(path)
    for path in stores:
        frames = store.FramesStore(path)
        ids = None if wanted is None else [f for f in frames.index["frame_id"] if f in wanted]
        yield from frames.frames(ids)
    for source in discover(others) if others else []:
        report = ReadReport()
        info, images = source.reader.open(source.path, report)
        select = EveryNth(every_nth)
        try:
            for number, image in enumerate(images):
                if info.every_nth_applies and not select.keep(image.camera):
                    continue
                fid = schema.frame_id(source.name, image.camera, number, image.key)
                if wanted is not None and fid not in wanted:
                    continue
                try:
                    rgb = logs.decode(image.encoding, image.fetch(), image.width, image.height, image.step)
                except FrameError as exc:
                    if problems is not None:
                        problems.append(f"{source.path}: frame {number}: {exc}")
                    continue
                yield ({"frame_id": fid, "source": schema.safe_name(source.name), "camera": image.camera,
                        "frame_number": number, "timestamp_ns": image.timestamp_ns, "width": rgb.shape[1],
                        "height": rgb.shape[0], "condition": info.condition, "original_name": image.name}, rgb)
        finally:
            getattr(images, "close", lambda: None)()
        if problems is not None:
            problems.extend(f"{source.path}: {p}" for p in [*report.problems, *report.skipped])
