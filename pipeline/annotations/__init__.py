"""Annotation formats for the manual-refinement round trip: pseudo-labels go out to an annotation
tool (CVAT, Label Studio) or a dataset format (COCO, YOLO), and the refined labels come back.

The format of an input is told from its content, not its name: an XML root ``<annotations>`` is
CVAT, a JSON object with ``images`` is COCO, a JSON list of tasks with ``data`` is Label Studio, a
folder of ``.txt`` labels is YOLO, and a folder holding exactly one recognised file is that file.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.annotations import coco, cvat, labelstudio, yolo
from pipeline.annotations.base import Box, ImageAnnotations, SkippedShapes, label_set, load_json
from pipeline.errors import InputError

__all__ = ["FORMATS", "Box", "ImageAnnotations", "SkippedShapes", "detect", "read", "write"]

FORMATS = ("cvat", "coco", "yolo", "labelstudio")


def detect(path: Path) -> str:
    """Which of ``FORMATS`` ``path`` (a file or a folder) holds; InputError when none or unclear."""
    return _locate(Path(path))[0]


def read(path: Path, yolo_names: dict[int, str] | None = None) -> list[ImageAnnotations]:
    """The images and boxes of an export in any of ``FORMATS``.

    ``yolo_names``: class id -> name for YOLO labels without a names file. Readers warn with
    :class:`SkippedShapes` about shapes they could not import; Label Studio gives reviewed tasks only."""
    fmt, found = _locate(Path(path))
    if fmt == "yolo":
        return yolo.read_folder(found, yolo_names)
    return {"cvat": cvat.read_file, "coco": coco.read_file, "labelstudio": labelstudio.read_file}[fmt](found)


def write(fmt: str, out_dir: Path, images: list[ImageAnnotations], labels: list[str] | None = None,
          model_version: str = "pseudo-labels") -> list[Path]:
    """Write ``images`` into ``out_dir`` in ``fmt``; returns the files written.

    ``labels``: the class order (YOLO ids, COCO category ids, label lists), other labels follow
    sorted. ``model_version`` names the predictions in Label Studio. Boxes need the image size
    (``width`` / ``height``) unless they are normalised (YOLO only)."""
    out_dir = Path(out_dir)
    if fmt == "cvat":
        return [cvat.write_file(out_dir / cvat.FILE_NAME, images, labels)]
    if fmt == "coco":
        return [coco.write_file(out_dir / coco.FILE_NAME, images, labels)]
    if fmt == "yolo":
        return yolo.write_folder(out_dir, images, labels)
    if fmt == "labelstudio":
        return [labelstudio.write_file(out_dir / labelstudio.FILE_NAME, images, model_version),
                labelstudio.write_config(out_dir / labelstudio.CONFIG_NAME, label_set(images, labels))]
    raise ValueError(f"unknown annotation format {fmt!r}; expected one of {', '.join(FORMATS)}")


def _locate(path: Path) -> tuple[str, Path]:
    """The format and the file (or YOLO folder) to read."""
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.is_file():
        return _sniff(path), path
    if any(p.is_file() and p.name != "classes.txt" and not p.name.lower().startswith("readme")
           for p in path.rglob("*.txt")):
        return "yolo", path
    candidates = sorted(p for p in path.rglob("*") if p.suffix.lower() in (".xml", ".json") and p.is_file())
    found, problems = [], []
    for candidate in candidates:
        try:
            found.append((_sniff(candidate), candidate))
        except InputError as exc:
            problems.append(exc)
    if len(found) == 1:
        return found[0]
    if not found and len(problems) == 1:
        raise problems[0]
    if found:
        listed = ", ".join(f"{p.relative_to(path)} ({fmt})" for fmt, p in found)
        raise InputError(path, f"holds {len(found)} annotation files ({listed}): give the one to read")
    raise InputError(path, "no annotations found: expected YOLO .txt labels or one CVAT XML, COCO JSON "
                           "or Label Studio JSON file")


def _sniff(path: Path) -> str:
    """A file's format from its content."""
    with path.open("rb") as f:
        head = f.read(4096).lstrip(b"\xef\xbb\xbf \t\r\n")
    if head.startswith(b"<"):
        root = cvat.parse(path)
        if root.tag != "annotations":
            raise InputError(path, f"XML root is <{root.tag}>, not CVAT's <annotations>")
        return "cvat"
    if head[:1] in (b"{", b"["):
        data = load_json(path)
        if isinstance(data, dict) and isinstance(data.get("images"), list):
            return "coco"
        if isinstance(data, list) and data and all(isinstance(t, dict) and "data" in t for t in data):
            return "labelstudio"
        raise InputError(path, "JSON but neither COCO (an object with 'images') nor Label Studio "
                               "(a non-empty list of tasks with 'data')")
    if path.suffix.lower() == ".txt":
        raise InputError(path, "a single YOLO label file: give the folder of labels (with data.yaml)")
    raise InputError(path, "not a recognised annotation file (CVAT XML, COCO JSON, Label Studio JSON)")
