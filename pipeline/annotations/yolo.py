"""YOLO txt labels (Ultralytics, Roboflow, darknet exports): ``cls cx cy w h [conf]`` per line,
normalised to the image size, or ``cls x1 y1 x2 y2 x3 y3 ...`` polygons (segmentation exports),
whose bounding box is taken. Class names come from ``data.yaml`` / ``*.yaml`` (``names`` as a
list or a dict) or ``classes.txt`` when the folder has one, else from the caller. The format has no
image names, sizes or circles: the writer keeps the stems and the boxes (clipped to the image)."""

from __future__ import annotations

import math
from pathlib import Path

import yaml

from pipeline.annotations.base import Box, ImageAnnotations, label_set, read_text
from pipeline.errors import InputError
from pipeline.store import atomic_dir, atomic_file


def class_names(folder: Path) -> dict[int, str] | None:
    """``names`` of a dataset YAML (data.yaml first) or the lines of classes.txt, if any."""
    candidates = sorted(folder.glob("*.yaml"), key=lambda p: (p.name != "data.yaml", p.name))
    for path in candidates:
        try:
            data = yaml.safe_load(read_text(path))
        except yaml.YAMLError as exc:
            raise InputError(path, f"not valid YAML ({exc})") from None
        except RecursionError:
            raise InputError(path, "not valid YAML: nested too deeply to read") from None
        names = data.get("names") if isinstance(data, dict) else None
        if isinstance(names, list):
            return {i: _name(path, i, n) for i, n in enumerate(names)}
        if isinstance(names, dict):
            ids = {}
            for k, v in names.items():
                if isinstance(k, bool) or not isinstance(k, (int, str)):
                    raise InputError(path, f"names keys must be class ids, got {k!r}")
                try:
                    ids[int(k)] = _name(path, k, v)
                except ValueError:
                    raise InputError(path, f"names keys must be class ids, got {list(names)[:5]}") from None
            return ids
    classes = folder / "classes.txt"
    if classes.is_file():
        return {i: line.strip() for i, line in enumerate(read_text(classes).splitlines()) if line.strip()}
    return None


def _name(path: Path, key, value) -> str:
    """A class name from a dataset YAML: a scalar (a list or mapping there is a mistake, and
    printing one built from YAML aliases could take gigabytes)."""
    if isinstance(value, bool) or not isinstance(value, (str, int, float)) or not str(value).strip():
        shown = repr(value) if isinstance(value, (str, int, float, type(None))) else type(value).__name__
        raise InputError(path, f"names[{key!r}] must be a class name, got {shown}")
    return str(value)


def read_label_file(path: Path, names: dict[int, str]) -> list[Box]:
    """One YOLO txt file -> normalised boxes; a clear error naming the file and line."""
    boxes = []
    for number, line in enumerate(read_text(path).splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        where = f"line {number}"
        try:
            cls = int(parts[0])
            values = [float(v) for v in parts[1:]]
        except ValueError:
            raise InputError(path, f"{where}: expected 'class cx cy w h', got {line.strip()[:200]!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise InputError(path, f"{where}: numbers must be finite, got {line.strip()[:200]!r}")
        if cls not in names:
            raise InputError(path, f"{where}: class id {cls} has no name (known: {sorted(names)})")
        score = None
        if len(values) in (4, 5):
            cx, cy, w, h = values[:4]
            score = values[4] if len(values) == 5 else None
            x1, y1, x2, y2 = cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2
        elif len(values) >= 6 and len(values) % 2 == 0:
            xs, ys = values[0::2], values[1::2]
            x1, y1, x2, y2 = min(xs), min(ys), max(xs), max(ys)
        else:
            raise InputError(path, f"{where}: {len(values)} numbers after the class id; expected 4 (box), "
                                   "5 (box + confidence) or an even number >= 6 (polygon)")
        if not (x2 > x1 and y2 > y1):
            raise InputError(path, f"{where}: box has non-positive size")
        if min(x1, y1) < -0.01 or max(x2, y2) > 1.01:
            raise InputError(path, f"{where}: coordinates must be normalised to 0..1, got {values[:4]}")
        boxes.append(Box(names[cls], x1, y1, x2, y2, score))
    return boxes


def read_folder(folder: Path, names: dict[int, str] | None = None) -> list[ImageAnnotations]:
    """Every ``*.txt`` label file below ``folder`` (classes.txt and README-like files aside).

    ``names``: class id -> name for exports that carry no names file (the folder's own names
    file wins when present)."""
    folder = Path(folder)
    # Dataset YAMLs sit at the dataset root: test/labels/ -> ../../data.yaml (Roboflow, Ultralytics).
    found = next((n for d in [folder, *list(folder.resolve().parents)[:3]] if (n := class_names(d))), None) or names
    if found is None:
        raise InputError(folder, "YOLO labels without class names: add data.yaml or classes.txt, "
                                 "or give the class names in params")
    out = []
    for path in sorted(folder.rglob("*.txt")):
        if path.name == "classes.txt" or path.name.lower().startswith("readme"):
            continue
        rel = path.relative_to(folder).as_posix()
        out.append(ImageAnnotations(name=rel, boxes=read_label_file(path, found), normalized=True))
    if not out:
        raise InputError(folder, "no YOLO .txt label files found")
    return out


def write_folder(out_dir: Path, images: list[ImageAnnotations], labels: list[str] | None = None) -> list[Path]:
    """``labels/<stem>.txt`` per image (replacing the old folder) and ``data.yaml``; class ids follow
    ``labels``, then the other labels sorted. Images go to ``images/``, which the caller writes."""
    out_dir = Path(out_dir)
    names = label_set(images, labels)
    ids = {name: i for i, name in enumerate(names)}
    stems: dict[str, str] = {}
    written = []
    with atomic_dir(out_dir / "labels") as tmp:
        for image in images:
            if image.stem in stems:
                raise InputError(out_dir / "labels" / f"{image.stem}.txt", f"images {stems[image.stem]!r} and "
                                 f"{image.name!r} share a file stem, so their YOLO label files would collide")
            stems[image.stem] = image.name
            (tmp / f"{image.stem}.txt").write_text("".join(_line(ids[b.label], b) for b in _fractions(image)))
            written.append(out_dir / "labels" / f"{image.stem}.txt")
    with atomic_file(out_dir / "data.yaml", "w") as f:
        yaml.safe_dump({"path": ".", "train": "images", "val": "images", "nc": len(names), "names": names}, f,
                       sort_keys=False)
    return [out_dir / "data.yaml", *written]


def _fractions(image: ImageAnnotations) -> list[Box]:
    """The boxes as fractions clipped to the image; boxes wholly outside it are dropped."""
    if image.normalized:
        width, height = 1, 1
    elif image.width is None or image.height is None:
        raise ValueError(f"image {image.name!r}: width and height are needed to write it")
    else:
        width, height = image.width, image.height
    out = []
    for b in image.boxes:
        x1, y1 = max(b.x1 / width, 0.0), max(b.y1 / height, 0.0)
        x2, y2 = min(b.x2 / width, 1.0), min(b.y2 / height, 1.0)
        if x2 > x1 and y2 > y1:
            out.append(Box(b.label, x1, y1, x2, y2, b.score))
    return out


def _line(cls: int, b: Box) -> str:
    numbers = [(b.x1 + b.x2) / 2, (b.y1 + b.y2) / 2, b.x2 - b.x1, b.y2 - b.y1]
    if b.score is not None:
        numbers.append(b.score)
    return f"{cls} " + " ".join(f"{v:.6f}" for v in numbers) + "\n"
