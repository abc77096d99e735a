"""A folder of already-exported images (SimRobot exports, labelled datasets such as YOLO or CVAT).

The team chose these frames, so every image is kept (``every_nth_applies=False``). Images are
recognised by their first bytes, so a PNG saved as ``.jpg`` or a file without an extension still
counts, while labels, annotations and other side files are ignored and counted.
"""

from __future__ import annotations

import functools
import os
import re
from collections import Counter
from collections.abc import Iterator
from pathlib import Path, PurePosixPath

from pipeline.errors import InputError
from pipeline.imaging import FrameError
from pipeline.logs.base import LogImage, ReadReport, SourceInfo
from pipeline.schema import safe_name

HEAD_BYTES = 12
# Extensions still count when the content does not look like an image: a broken download saved
# as .jpg is then reported as a corrupt frame by extraction instead of vanishing silently.
IMAGE_EXTENSIONS = {".jpg", ".jpeg", ".jpe", ".png", ".webp", ".bmp", ".tif", ".tiff"}
# SimRobot writes camera images as upper_%06d.png / lower_%06d.png, numbered by time in ms.
_SIMROBOT_NAME = re.compile(r"(upper|lower)_(\d{6,})\.[A-Za-z]+")


def is_image_head(head: bytes) -> bool:
    """True for the signatures of JPEG, PNG, WebP, BMP and TIFF files."""
    return (
        head.startswith(b"\xff\xd8\xff")
        or head.startswith(b"\x89PNG")
        or (head[:4] == b"RIFF" and head[8:12] == b"WEBP")
        or head.startswith(b"BM")
        or head.startswith((b"II*\x00", b"MM\x00*"))
    )


def camera_and_time(file_name: str) -> tuple[str, int]:
    """``("upper"|"lower", ns)`` for SimRobot export names, ``("image", 0)`` for anything else."""
    match = _SIMROBOT_NAME.fullmatch(file_name)
    if match is None:
        return "image", 0
    return match.group(1), int(match.group(2)) * 1_000_000


def _looks_like_image(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            head = f.read(HEAD_BYTES)
    except OSError:
        # Keep an unreadable *.png: fetch then fails and extraction counts it as skipped.
        return path.suffix.lower() in IMAGE_EXTENSIONS
    return is_image_head(head) or path.suffix.lower() in IMAGE_EXTENSIONS


def _read_bytes(path: Path, name: str) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise FrameError(f"{name}: cannot read image file ({exc.strerror or exc})") from exc


def _walk(folder: Path, report: ReadReport) -> Iterator[tuple[str, Path]]:
    """``(relative POSIX path, path)`` of every non-hidden file; hidden folders are not entered."""

    def note(exc: OSError) -> None:
        report.problems.append(f"cannot list {exc.filename}: {exc.strerror or exc}")

    for root, dirs, files in os.walk(folder, onerror=note):
        dirs[:] = [d for d in dirs if not d.startswith(".")]
        for file_name in files:
            path = Path(root, file_name)
            yield path.relative_to(folder).as_posix(), path


class FolderReader:
    """Reads a directory tree of image files, sorted by relative path so runs are reproducible."""

    name = "images"

    def sniff(self, path: Path, head: bytes) -> bool:
        return Path(path).is_dir()

    def open(self, path: Path, report: ReadReport) -> tuple[SourceInfo, Iterator[LogImage]]:
        folder = Path(path)
        if not folder.is_dir():
            raise InputError(folder, "not a folder")
        images: list[tuple[str, Path]] = []
        ignored = 0
        for rel, file_path in sorted(_walk(folder, report)):
            if not file_path.name.startswith(".") and _looks_like_image(file_path):
                images.append((rel, file_path))
            else:
                ignored += 1  # labels, annotations, data.yaml, hidden and macOS "._" files
        if not images:
            looked_for = "looked for JPEG/PNG/WebP/BMP/TIFF files"
            raise InputError(folder, f"no images found ({looked_for}, {ignored} other files ignored)")
        info = SourceInfo(
            format=self.name,
            every_nth_applies=False,
            extra={"image_files": len(images), "ignored_files": ignored},
        )
        return info, (self._image(rel, file_path, key) for (rel, file_path), key in zip(images, _keys(images)))

    @staticmethod
    def _image(rel: str, file_path: Path, key: str) -> LogImage:
        camera, timestamp_ns = camera_and_time(file_path.name)
        return LogImage(
            camera=camera,
            timestamp_ns=timestamp_ns,
            encoding="compressed",
            fetch=functools.partial(_read_bytes, file_path, rel),
            name=rel,
            key=key,
        )


def _keys(images: list[tuple[str, Path]]) -> list[str]:
    """What names each image in its frame id: its relative path without the extension; with it
    where two files differ only there (``a.jpg``, ``a.png``); with the image's number as well
    where even that is shared (``a b.jpg``, ``a-b.jpg``: the same safe name), so ids stay unique."""
    stems = [safe_name(str(PurePosixPath(rel).with_suffix(""))) for rel, _ in images]
    counts = Counter(stems)
    keys = [stem if counts[stem] == 1 else safe_name(rel) for stem, (rel, _) in zip(stems, images)]
    counts = Counter(keys)
    return [key if counts[key] == 1 else f"{key}_{number:06d}" for number, key in enumerate(keys)]


READER = FolderReader()
