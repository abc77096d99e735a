"""Backend ``labels``: detections a team already has (its own YOLO, an online service), read
from a folder of YOLO txt files or a COCO JSON file and matched to frames by file stem."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path, PurePosixPath

import numpy as np

from pipeline import annotations
from pipeline.annotations.base import ImageAnnotations
from pipeline.errors import InputError
from pipeline.labelers.base import Detection, ball_circle

# Export class names -> our classes; anything else (goal posts, spots, ...) is left out.
DEFAULT_CLASS_MAP = {"ball": "ball", "sports ball": "ball", "soccer ball": "ball", "football": "ball",
                     "robot": "robot", "nao": "robot", "person": "robot"}


def read_annotations(path: Path, yolo_names: dict[int, str] | None = None) -> list[ImageAnnotations]:
    """Any export :func:`pipeline.annotations.read` knows (YOLO, COCO, CVAT, Label Studio)."""
    return annotations.read(path, yolo_names)


def frame_key(meta: dict) -> str:
    """How a frame is found in an export: its original file stem (image folders), else its id."""
    name = meta.get("original_name")
    return PurePosixPath(name).stem if isinstance(name, str) and name else meta["frame_id"]


class FileLabeller:
    name = "labels"

    def __init__(self, path: Path, yolo_names: dict[int, str] | None = None,
                 class_map: dict[str, str] | None = None):
        self.path = Path(path)
        self.class_map = {k.lower(): v for k, v in (class_map or DEFAULT_CLASS_MAP).items()}
        self.by_stem: dict[str, ImageAnnotations] = {}
        for ann in read_annotations(self.path, yolo_names):
            if ann.stem in self.by_stem:
                raise InputError(self.path, f"two annotated images share the file stem {ann.stem!r}: "
                                            f"{self.by_stem[ann.stem].name} and {ann.name}")
            self.by_stem[ann.stem] = ann
        files = [self.path] if self.path.is_file() else sorted(p for p in self.path.rglob("*") if p.is_file())
        digest = hashlib.sha256()
        for f in files:
            digest.update(f.relative_to(self.path.parent).as_posix().encode() + f.read_bytes())
        self.version = digest.hexdigest()[:12]
        self.matched: set[str] = set()

    def label(self, frames: Sequence[tuple[dict, np.ndarray]]) -> list[list[Detection]]:
        out = []
        for meta, rgb in frames:
            ann = self.by_stem.get(frame_key(meta))
            if ann is None:
                out.append([])
                continue
            self.matched.add(ann.stem)
            height, width = rgb.shape[:2]
            dets = []
            for box in ann.in_pixels(width, height):
                cls = self.class_map.get(box.label.lower())
                if cls is None:
                    continue
                x1, y1 = max(0.0, box.x1), max(0.0, box.y1)
                x2, y2 = min(float(width), box.x2), min(float(height), box.y2)
                if x2 > x1 and y2 > y1:
                    circle = (box.circle or ball_circle(x1, y1, x2, y2, width, height)) if cls == "ball" else ()
                    dets.append(Detection(cls, x1, y1, x2, y2, 1.0 if box.score is None else float(box.score),
                                          *circle))
            out.append(dets)
        return out

    def unmatched(self) -> list[str]:
        """Annotated images that no frame matched so far (a wrong folder shows up here)."""
        return sorted(set(self.by_stem) - self.matched)
