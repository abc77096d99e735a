"""B-Human / SimRobot ``.log`` files (releases 2019-2025; SPQR records with the 2021 release).

Layout (``../shared/docs/nao-log-formats.md``): a sequence of tagged chunks, none
length-prefixed: optional settings, message-ID table, type info, then one queue of messages,
either uncompressed (header ``-1,-1`` = "to EOF", or a real size followed by SimRobot's index
chunk) or a run of raw-snappy blocks. Messages group into thread frames
(``idFrameBegin`` .. ``idFrameFinished``); only ``Upper``/``Lower`` frames carry images.

The reader memory-maps the file read-only and yields each image with a lazy ``fetch``, so a
frame that is not kept is never copied or decoded. The writer produces every variant the
reader accepts; the simulator and the tests use it.
"""

from __future__ import annotations

import mmap
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cramjam
import numpy as np

from pipeline import imaging
from pipeline.errors import InputError
from pipeline.logs.base import LogImage, ReadReport, SourceInfo
from pipeline.store import atomic_file

TAG_QUEUE, TAG_COMPRESSED_QUEUE, TAG_MESSAGE_IDS, TAG_TYPE_INFO, TAG_SETTINGS, TAG_INDICES = 0, 1, 2, 3, 4, 5
SETTINGS_VERSION = 1
INDEX_VERSION = 2
UNKNOWN_SIZE = 0xFFFFFFFF
_COUNT_MASK = 0x0FFFFFFF
_LEGACY_HEIGHT_BIT = 0x80000000
DEFAULT_SETTING = "Default"
_RELEASE_BYTES = 64 << 20  # drop walked pages of the mapping every 64 MB

# The message ids the reader needs, by name; all others are skipped. Ids are per file.
FRAME_BEGIN, FRAME_FINISHED = "idFrameBegin", "idFrameFinished"
PROCESS_BEGIN, PROCESS_FINISHED = "idProcessBegin", "idProcessFinished"  # pre-thread logs
CAMERA_INFO, CAMERA_IMAGE, JPEG_IMAGE = "idCameraInfo", "idCameraImage", "idJPEGImage"
CAMERAS = ("upper", "lower")  # CameraInfo::camera: 0 upper, 1 lower
_PROCESS_THREADS = {ord("c"): "Cognition", ord("m"): "Motion", ord("d"): "Debug"}


# Raw snappy inflates at most 64 bytes per 3-byte copy tag: a block announcing more than this
# many times its compressed size is damaged.
_SNAPPY_MAX_RATIO = 22


def _snappy_length(buf, pos: int, end: int) -> int | None:
    """The uncompressed length a raw snappy block starts with (a varint of at most 5 bytes)."""
    value = 0
    for k in range(5):
        if pos + k >= end:
            return None
        byte = buf[pos + k]
        value |= (byte & 0x7F) << (7 * k)
        if not byte & 0x80:
            return value
    return None


class _Truncated(Exception):
    """The buffer ended inside a structure."""


class _Cursor:
    """Bounds-checked little-endian reads from a buffer (mmap, bytes or a snappy block)."""

    def __init__(self, buf, pos: int = 0, end: int | None = None):
        self.buf, self.pos = buf, pos
        self.end = len(buf) if end is None else end

    def remaining(self) -> int:
        return self.end - self.pos

    def take(self, n: int) -> int:
        """Advance by n bytes and return the start offset."""
        if n < 0 or self.pos + n > self.end:
            raise _Truncated
        start = self.pos
        self.pos += n
        return start

    def u8(self) -> int:
        return self.buf[self.take(1)]

    def u32(self) -> int:
        return struct.unpack_from("<I", self.buf, self.take(4))[0]

    def i32(self) -> int:
        return struct.unpack_from("<i", self.buf, self.take(4))[0]

    def string(self) -> str:
        n = self.u32()
        start = self.take(n)
        return bytes(self.buf[start : start + n]).decode("utf-8", "replace")


@dataclass
class Settings:
    """The 2022+ settings chunk: who recorded the log, where, and in which scenario."""

    head_name: str = "Nao"
    body_name: str = "Nao"
    player_number: int = 1
    location: str = DEFAULT_SETTING
    scenario: str = DEFAULT_SETTING

    def condition(self) -> str | None:
        """Location and scenario as one deployment-condition name, leaving out defaults."""
        parts = [p for p in (self.location, self.scenario) if p and p != DEFAULT_SETTING]
        return "/".join(parts) or None


def _read_settings(c: _Cursor, path: Path) -> Settings:
    at = c.pos
    version = c.u32()
    if version != SETTINGS_VERSION:
        raise InputError(path, f"settings chunk version {version}, only {SETTINGS_VERSION} is known", at)
    return Settings(c.string(), c.string(), c.i32(), c.string(), c.string())


def _skip_type_info(c: _Cursor) -> None:
    """Type info must be parsed in full just to find where the next chunk starts."""
    for _ in range(c.u32() & 0x7FFFFFFF):  # bit 31: names normalised
        c.string()
    for _ in range(c.u32()):
        c.string()
        for _ in range(c.u32()):
            c.string(), c.string()
    for _ in range(c.u32()):
        c.string()
        for _ in range(c.u32()):
            c.string()


class _Frame:
    """A thread frame being collected: its camera (from CameraInfo) and its image messages."""

    __slots__ = ("thread", "camera", "images")

    def __init__(self, thread: str):
        self.thread, self.camera, self.images = thread, None, []


class BHumanReader:
    name = "bhuman"

    def sniff(self, path: Path, head: bytes) -> bool:
        """Settings chunk (tag 4, version 1) or message-ID table (tag 2) with ``undefined`` first
        or an ``id...`` name. Checks structure, not the extension."""
        if len(head) >= 5 and head[0] == TAG_SETTINGS:
            return struct.unpack_from("<I", head, 1)[0] == SETTINGS_VERSION
        if len(head) >= 6 and head[0] == TAG_MESSAGE_IDS and head[1] > 0:
            n = struct.unpack_from("<I", head, 2)[0]
            name = head[6 : 6 + min(n, 9)]
            return 0 < n < 256 and (name.startswith(b"undefined") or name.startswith(b"id"))
        return False

    def open(self, path: Path, report: ReadReport) -> tuple[SourceInfo, Iterator[LogImage]]:
        path = Path(path)
        f = open(path, "rb")  # read-only: input logs are never modified
        try:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                raise InputError(path, "file is empty")
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except BaseException:
            f.close()
            raise
        try:
            settings, ids, queue_at = self._read_header(mm, path)
        except BaseException:
            mm.close()
            f.close()
            raise
        info = SourceInfo(format=self.name, condition=settings.condition() if settings else None)
        if settings:
            info.extra.update(head=settings.head_name, body=settings.body_name, player=settings.player_number)
        return info, self._images(mm, f, path, ids, queue_at, report)

    def _read_header(self, mm, path: Path) -> tuple[Settings | None, dict[int, str], int]:
        """Chunks before the queue; returns settings, message-id table and the queue's offset."""
        c = _Cursor(mm)
        settings, ids = None, None
        try:
            while c.remaining():
                at = c.pos
                tag = c.u8()
                if tag == TAG_SETTINGS:
                    settings = _read_settings(c, path)
                elif tag == TAG_MESSAGE_IDS:
                    ids = {i: c.string() for i in range(c.u8())}
                elif tag == TAG_TYPE_INFO:
                    _skip_type_info(c)
                elif tag in (TAG_QUEUE, TAG_COMPRESSED_QUEUE):
                    if ids is None:
                        raise InputError(path, "message queue before any message-ID table", at)
                    return settings, ids, at
                elif tag == TAG_INDICES:
                    raise InputError(path, "index chunk before the message queue", at)
                else:
                    raise InputError(path, f"unknown chunk tag {tag}", at)
        except _Truncated:
            raise InputError(path, "file ends inside the log header (settings / message ids / type info)") from None
        raise InputError(path, "no message queue: the log holds no frames")

    def _images(self, mm, f, path: Path, ids: dict[int, str], queue_at: int, report: ReadReport) -> Iterator[LogImage]:
        try:
            yield from self._walk_queue(mm, path, ids, queue_at, report)
        finally:
            mm.close()
            f.close()

    def _walk_queue(self, mm, path: Path, ids: dict[int, str], at: int, report: ReadReport) -> Iterator[LogImage]:
        tag = mm[at]
        if tag == TAG_QUEUE:
            c = _Cursor(mm, at + 1)
            try:
                size_low, count_field = c.u32(), c.u32()
            except _Truncated:
                report.truncated = True
                report.problems.append("file ends inside the queue header")
                return
            end = len(mm)
            if not (size_low == UNKNOWN_SIZE and count_field & _COUNT_MASK == _COUNT_MASK):
                size = size_low | (count_field >> 28) << 32
                if c.pos + size > len(mm):
                    report.problems.append(f"queue header announces {size} bytes, file holds {len(mm) - c.pos}")
                else:
                    end = c.pos + size
                    if end < len(mm) and mm[end] != TAG_INDICES:
                        report.problems.append(f"unexpected chunk tag {mm[end]} after the queue at byte {end}")
            state = _QueueState(path, ids, report)
            yield from state.messages(mm, c.pos, end)
            state.finish()
        else:
            state = _QueueState(path, ids, report)
            pos = at + 1
            while pos < len(mm):
                if pos + 4 > len(mm):
                    report.truncated = True
                    report.problems.append(f"file ends inside a compressed block size at byte {pos}")
                    break
                n = struct.unpack_from("<I", mm, pos)[0]
                if pos + 4 + n > len(mm):
                    report.truncated = True
                    report.problems.append(f"compressed block at byte {pos} is cut off ({n} bytes announced)")
                    break
                inflated = _snappy_length(mm, pos + 4, pos + 4 + n)
                if inflated is None or inflated > _SNAPPY_MAX_RATIO * n:
                    # Checked before inflating: the library allocates the announced size up front
                    # (and aborts the process when that fails), whatever the block holds.
                    announced = "an unreadable size" if inflated is None else f"{inflated} bytes"
                    report.problems.append(
                        f"compressed block at byte {pos} announces {announced} from {n} compressed bytes, more "
                        f"than snappy can encode ({_SNAPPY_MAX_RATIO}x); rest of log skipped")
                    break
                try:
                    block = bytes(cramjam.snappy.decompress_raw(mm[pos + 4 : pos + 4 + n]))
                except Exception as exc:
                    report.problems.append(f"compressed block at byte {pos} does not inflate ({exc}); rest of log skipped")
                    break
                # Each block is an 8-byte queue header followed by messages.
                yield from state.messages(block, 8, len(block), block_at=pos)
                pos += 4 + n
            state.finish()


class _QueueState:
    """Walks messages, groups them into thread frames, yields the camera images of each frame."""

    def __init__(self, path: Path, ids: dict[int, str], report: ReadReport):
        self.path, self.report = path, report
        self.names = ids
        self.frame: _Frame | None = None
        self.frame_at = 0

    def messages(self, buf, pos: int, end: int, block_at: int | None = None) -> Iterator[LogImage]:
        """Messages in ``buf[pos:end]``. ``buf`` is the memory-mapped file (offsets are file
        offsets) or, with ``block_at``, an inflated snappy block found at that file offset."""
        names = self.names
        released = pos & ~(mmap.PAGESIZE - 1)
        while pos < end:
            where = pos if block_at is None else block_at
            if pos + 4 > end:
                self._cut(where, end - pos)
                return
            header = struct.unpack_from("<I", buf, pos)[0]
            msg_id, size = header & 0xFF, header >> 8
            start = pos + 4
            if start + size > end:
                self._cut(where, end - pos)
                return
            if block_at is None and pos - released >= _RELEASE_BYTES:
                # Pages already walked are dropped from this process (re-read from the file if
                # ever touched again), so memory stays flat however long the log is.
                upto = pos & ~(mmap.PAGESIZE - 1)
                buf.madvise(mmap.MADV_DONTNEED, released, upto - released)
                released = upto
            name = names.get(msg_id)
            if name in (FRAME_BEGIN, PROCESS_BEGIN):
                if self.frame is not None:
                    self.report.problems.append(f"frame of thread {self.frame.thread} at byte {self.frame_at} never finished")
                self.frame, self.frame_at = _Frame(self._thread_name(buf, start, size)), where
            elif self.frame is None:
                pass  # messages outside a frame (e.g. a log cut at the front) carry no camera context
            elif name in (FRAME_FINISHED, PROCESS_FINISHED):
                frame, self.frame = self.frame, None
                camera = frame.camera or _camera_of_thread(frame.thread)
                for image in frame.images:
                    image.camera = camera or frame.thread.lower()
                    yield image
            elif name == CAMERA_INFO:
                if size >= 1 and buf[start] < len(CAMERAS):
                    self.frame.camera = CAMERAS[buf[start]]
            elif name in (JPEG_IMAGE, CAMERA_IMAGE):
                image = self._image(buf, start, size, name, where)
                if image is not None:
                    self.frame.images.append(image)
            pos = start + size

    def finish(self) -> None:
        if self.frame is not None:
            self.report.truncated = True
            self.report.problems.append(
                f"incomplete last frame (thread {self.frame.thread}) at byte {self.frame_at} dropped"
            )
            self.frame = None

    def _cut(self, at: int, dropped: int) -> None:
        self.report.truncated = True
        self.report.dropped_bytes += dropped
        self.report.problems.append(f"log cut inside a message at byte {at}")

    @staticmethod
    def _thread_name(buf, start: int, size: int) -> str:
        if size == 1:  # idProcessBegin carries one char: 'c' cognition, 'm' motion, 'd' debug
            return _PROCESS_THREADS.get(buf[start], chr(buf[start]))
        c = _Cursor(buf, start, start + size)
        try:
            return c.string()
        except _Truncated:
            return "?"

    def _image(self, buf, start: int, size: int, name: str, where: int) -> LogImage | None:
        """An image message -> LogImage, or None (counted) when its size fields are impossible."""
        if name == JPEG_IMAGE:
            if size < 16:
                return self._bad(where, f"JPEGImage payload of {size} bytes is too short")
            pairs, half_rows, stamp, n = struct.unpack_from("<iiII", buf, start)
            if not (0 < pairs <= 4096 and 0 < half_rows <= 4096) or n != size - 16:
                return self._bad(where, f"JPEGImage size fields impossible ({pairs} pairs x {2 * half_rows} rows, {n} JPEG bytes in a {size}-byte message)")
            data_at, data_len = start + 16, n
            width, height, encoding = 2 * pairs, 2 * half_rows, "bhuman_jpeg"
        else:
            if size < 12:
                return self._bad(where, f"CameraImage payload of {size} bytes is too short")
            pairs, rows, stamp = struct.unpack_from("<III", buf, start)
            if stamp & _LEGACY_HEIGHT_BIT:  # legacy logs: height stored halved
                rows *= 2
            if not (0 < pairs <= 4096 and 0 < rows <= 4096) or pairs * rows * 4 != size - 12:
                return self._bad(where, f"CameraImage size fields impossible ({pairs} pairs x {rows} rows in a {size}-byte message)")
            data_at, data_len = start + 12, size - 12
            width, height, encoding = 2 * pairs, rows, "yuyv"
        stamp &= ~_LEGACY_HEIGHT_BIT

        def fetch(buf=buf, a=data_at, b=data_at + data_len) -> bytes:
            return bytes(buf[a:b])

        return LogImage(
            camera="", timestamp_ns=stamp * 1_000_000, encoding=encoding, fetch=fetch,
            width=width, height=height, step=width * 2 if encoding == "yuyv" else 0, offset=where,
        )

    def _bad(self, where: int, problem: str) -> None:
        self.report.skipped.append(f"byte {where}: {problem}")
        return None


def _camera_of_thread(thread: str) -> str | None:
    t = thread.lower()
    return t if t in CAMERAS else None


READER = BHumanReader()


# --- writer -----------------------------------------------------------------------------------


def _string(s: str) -> bytes:
    b = s.encode("utf-8")
    return struct.pack("<I", len(b)) + b


@dataclass
class ThreadFrame:
    """One frame of one thread: the thread name and its messages as (message name, payload)."""

    thread: str
    messages: list[tuple[str, bytes]] = field(default_factory=list)


def camera_info_payload(camera: str, width: int, height: int) -> bytes:
    """CameraInfo: camera, width, height, opening angles, optical centre (NAO V6 values)."""
    return struct.pack("<Bii4f", CAMERAS.index(camera), width, height, 0.9826, 0.7627, width / 2, height / 2)


def jpeg_image_payload(rgb: np.ndarray, timestamp_ms: int, quality: int = 75) -> bytes:
    """JPEGImage as the robot logs it: width in pairs, half the rows, flagged timestamp, size, CMYK JPEG."""
    rows, width = rgb.shape[:2]
    data = imaging.encode_bhuman_jpeg(rgb, quality)
    return struct.pack("<iiII", width // 2, rows // 2, (timestamp_ms | _LEGACY_HEIGHT_BIT) & 0xFFFFFFFF, len(data)) + data


def camera_image_payload(yuyv: np.ndarray, timestamp_ms: int, legacy_half_height: bool = False) -> bytes:
    """Raw CameraImage: width in pairs, rows, timestamp, then rows x pairs x (Y0 U Y1 V)."""
    rows, pairs = yuyv.shape[:2]
    stamp = timestamp_ms
    if legacy_half_height:
        rows //= 2
        stamp |= _LEGACY_HEIGHT_BIT
    return struct.pack("<III", pairs, rows, stamp & 0xFFFFFFFF) + np.ascontiguousarray(yuyv, np.uint8).tobytes()


def _type_info() -> bytes:
    """A small but well-formed type-info chunk, enough to exercise the reader's parser."""
    primitives = ["bool", "char", "unsigned char", "short", "int", "unsigned int", "float", "double", "std::string"]
    classes = {
        "CameraInfo": [("camera", "CameraInfo::Camera"), ("width", "int"), ("height", "int"),
                       ("openingAngleWidth", "Angle"), ("openingAngleHeight", "Angle"), ("opticalCenter", "Vector2f")],
        "JPEGImage": [("width", "int"), ("height", "int"), ("timestamp", "unsigned int"), ("size", "unsigned int")],
    }
    enums = {"CameraInfo::Camera": ["upper", "lower"]}
    out = [struct.pack("<I", len(primitives) | 0x80000000), *map(_string, primitives), struct.pack("<I", len(classes))]
    for name, attrs in classes.items():
        out += [_string(name), struct.pack("<I", len(attrs))] + [_string(a) + _string(t) for a, t in attrs]
    out.append(struct.pack("<I", len(enums)))
    for name, values in enums.items():
        out += [_string(name), struct.pack("<I", len(values)), *map(_string, values)]
    return b"".join(out)


def write_log(
    path: str | Path,
    frames: Iterable[ThreadFrame],
    *,
    settings: Settings | None = None,
    queue: str = "robot",
    message_names: list[str] | None = None,
    frames_per_block: int = 32,
) -> None:
    """Write a log the way its producer does, atomically (temp file + rename), streaming.

    ``queue``: ``"robot"`` (uncompressed, ``-1,-1`` header: what the robot's Logger writes),
    ``"simrobot"`` (real size in the header plus an index chunk, as SimRobot rewrites a log it
    opened) or ``"snappy"`` (2018/2019 compressed blocks). ``message_names`` fixes the id table
    (the default puts entries in a non-obvious order so readers must map through it).
    """
    if queue not in ("robot", "simrobot", "snappy"):
        raise ValueError(f"unknown queue kind {queue!r}")
    names = message_names or [
        "undefined", "idAnnotation", "idCameraImage", "idFrameInfo", "idStopwatch", "idJPEGImage",
        "idFrameFinished", "idCameraInfo", "idJointSensorData", "idFrameBegin", "idProcessBegin",
        "idProcessFinished", "idGameControllerData",
    ]
    ids = {n: i for i, n in enumerate(names)}
    with atomic_file(path) as out:
        if settings is not None:
            s = settings
            out.write(bytes([TAG_SETTINGS]) + struct.pack("<I", SETTINGS_VERSION) + _string(s.head_name)
                      + _string(s.body_name) + struct.pack("<i", s.player_number) + _string(s.location) + _string(s.scenario))
        out.write(bytes([TAG_MESSAGE_IDS, len(names)]) + b"".join(map(_string, names)))
        out.write(bytes([TAG_TYPE_INFO]) + _type_info())
        if queue == "snappy":
            _write_snappy_queue(out, frames, ids, frames_per_block)
        else:
            _write_plain_queue(out, frames, ids, sized=queue == "simrobot")


def _frame_bytes(frame: ThreadFrame, ids: dict[str, int]) -> bytes:
    begin, end = (FRAME_BEGIN, FRAME_FINISHED) if FRAME_BEGIN in ids else (PROCESS_BEGIN, PROCESS_FINISHED)
    marker = _string(frame.thread) if begin == FRAME_BEGIN else frame.thread[:1].lower().encode()
    parts = []
    for name, payload in [(begin, marker), *frame.messages, (end, marker)]:
        if len(payload) >= 1 << 24:
            raise ValueError(f"{name} payload of {len(payload)} bytes does not fit a 24-bit size field")
        parts.append(struct.pack("<I", ids[name] | len(payload) << 8) + payload)
    return b"".join(parts)


def _has_image(frame: ThreadFrame) -> bool:
    return any(name in (JPEG_IMAGE, CAMERA_IMAGE) for name, _ in frame.messages)


def _write_plain_queue(out, frames: Iterable[ThreadFrame], ids: dict[str, int], sized: bool) -> None:
    out.write(bytes([TAG_QUEUE]))
    header_at = out.tell()
    out.write(struct.pack("<II", UNKNOWN_SIZE, UNKNOWN_SIZE))
    offsets, count = [], 0
    for frame in frames:
        at = out.tell() - header_at - 8
        offsets.append(at | (1 << 63 if _has_image(frame) else 0))
        data = _frame_bytes(frame, ids)
        count += 2 + len(frame.messages)
        out.write(data)
    if not sized:
        return
    size = out.tell() - header_at - 8
    out.seek(header_at)
    out.write(struct.pack("<II", size & 0xFFFFFFFF, min(count, _COUNT_MASK) | (size >> 32) << 28))
    out.seek(0, os.SEEK_END)
    out.write(bytes([TAG_INDICES, INDEX_VERSION]) + struct.pack("<III", size & 0xFFFFFFFF, size >> 32, len(offsets)))
    out.write(struct.pack(f"<{len(offsets)}Q", *offsets))
    out.write(struct.pack("<II", 0, 0))  # thread statistics and annotations: none


def _write_snappy_queue(out, frames: Iterable[ThreadFrame], ids: dict[str, int], frames_per_block: int) -> None:
    out.write(bytes([TAG_COMPRESSED_QUEUE]))
    pending: list[bytes] = []
    count = 0

    def flush() -> None:
        nonlocal count
        if not pending:
            return
        body = b"".join(pending)
        block = struct.pack("<II", len(body), min(count, _COUNT_MASK)) + body
        compressed = bytes(cramjam.snappy.compress_raw(block))
        out.write(struct.pack("<I", len(compressed)) + compressed)
        pending.clear()
        count = 0

    for frame in frames:
        pending.append(_frame_bytes(frame, ids))
        count += 2 + len(frame.messages)
        if len(pending) >= frames_per_block:
            flush()
    flush()
