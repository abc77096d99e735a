"""Video files (MP4/MOV, AVI, Matroska/WebM, MPEG-TS/PS) read frame by frame through OpenCV.

Every frame is grabbed (inter-frame codecs need each one to decode the next, and the position
gives the timestamp), but turned into an RGB array (``retrieve``) only inside ``fetch``, so
frames that extraction drops cost no colour conversion or copy.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from pipeline.errors import InputError
from pipeline.imaging import FrameError
from pipeline.logs.base import LogImage, ReadReport, SourceInfo

_TS_PACKET = 188  # MPEG-TS: a 0x47 sync byte every 188 bytes


def _is_mpeg_ts(path: Path, head: bytes) -> bool:
    """One 0x47 byte could be anything; three sync bytes a packet apart are a transport stream."""
    if head[:1] != b"\x47":
        return False
    try:
        with open(path, "rb") as f:
            data = f.read(2 * _TS_PACKET + 1)
    except OSError:
        return False
    return len(data) > 2 * _TS_PACKET and data[_TS_PACKET] == data[2 * _TS_PACKET] == 0x47


def _fourcc(cap: cv2.VideoCapture) -> str:
    code = int(cap.get(cv2.CAP_PROP_FOURCC))
    return "".join(chr((code >> shift) & 0xFF) for shift in (0, 8, 16, 24)).strip("\x00 ")


class VideoReader:
    """One image per video frame, camera ``"video"``; the every-Nth rule applies as for logs."""

    name = "video"

    def sniff(self, path: Path, head: bytes) -> bool:
        return (
            head[4:8] == b"ftyp"  # MP4, MOV, 3GP
            or (head[:4] == b"RIFF" and head[8:12] == b"AVI ")
            or head[:4] == b"\x1a\x45\xdf\xa3"  # Matroska, WebM (EBML header)
            or head[:4] == b"\x00\x00\x01\xba"  # MPEG program stream
            or _is_mpeg_ts(Path(path), head)
        )

    def open(self, path: Path, report: ReadReport) -> tuple[SourceInfo, Iterator[LogImage]]:
        path = Path(path)
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise InputError(path, "OpenCV cannot open this video (damaged or truncated container, or no codec)")
        if not cap.grab():
            codec = _fourcc(cap) or "unknown"
            cap.release()
            raise InputError(path, f"no frame OpenCV can read (truncated, empty, or codec {codec!r} missing)")
        fps = cap.get(cv2.CAP_PROP_FPS)
        announced = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        info = SourceInfo(
            format=self.name,
            every_nth_applies=True,
            extra={"fps": fps, "frame_count": announced, "fourcc": _fourcc(cap)},
        )
        return info, self._frames(path, cap, fps, announced, report)

    @staticmethod
    def _frames(
        path: Path, cap: cv2.VideoCapture, fps: float, announced: int, report: ReadReport
    ) -> Iterator[LogImage]:
        """Yields the frame ``open`` already grabbed, then grabs the rest one at a time."""
        cursor = _Cursor(path, cap)
        width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        try:
            while True:
                ms = cap.get(cv2.CAP_PROP_POS_MSEC)
                if ms > 0:
                    timestamp_ns = round(ms * 1_000_000)
                else:  # first frame, or a backend that does not report the position
                    timestamp_ns = round(cursor.index * 1e9 / fps) if fps > 0 else 0
                yield LogImage(
                    camera="video",
                    timestamp_ns=timestamp_ns,
                    encoding="rgb_array",
                    fetch=functools.partial(cursor.fetch, cursor.index),
                    width=width,
                    height=height,
                )
                if not cap.grab():
                    break
                cursor.index += 1
            read = cursor.index + 1
            if read < announced:
                report.truncated = True
                report.problems.append(
                    f"{path.name}: the container announces {announced} frames but only {read} could be read "
                    "(file truncated or damaged)"
                )
        finally:
            cursor.index = None
            cap.release()


class _Cursor:
    """The capture and the index of the frame it holds, so a late fetch cannot return another frame."""

    def __init__(self, path: Path, cap: cv2.VideoCapture):
        self.path = path
        self.cap = cap
        self.index: int | None = 0

    def fetch(self, index: int) -> np.ndarray:
        if self.index != index:
            raise RuntimeError(f"video frame {index} fetched after the reader moved past it")
        ok, bgr = self.cap.retrieve()
        if not ok or bgr is None:
            raise FrameError(f"{self.path.name} frame {index}: cannot decode video frame")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


READER = VideoReader()
