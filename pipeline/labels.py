"""Label tables from annotation exports: a refined export's images matched to the frames of a
store (:func:`frame_finder`), their boxes as LABELS rows through the class map
(:func:`export_rows`), and :func:`import_labels`, the final label table from a refined export and
the pseudo-labels it corrects, with :func:`audit` making the refinement measurable. The
import-labels stage writes its result; evaluate imports another team's labels the same way, and
detect scores against an export with the same matching and class map.

A frame in the refined set replaces its pseudo-labels entirely (a deleted box is a correction,
not missing data); a frame absent from it keeps its pseudo-labels only with ``keep_unreviewed``.
The audit: pseudo boxes kept, moved, deleted and added, and the pseudo-labels' precision and
recall against the refined ones.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
import pandas as pd

from pipeline import annotations, metrics, schema, store
from pipeline.annotations.base import Box, SkippedShapes
from pipeline.errors import InputError
from pipeline.labelers.base import CLASSES, ball_circle
from pipeline.labelers.from_files import frame_key
from pipeline.limits import setting

IGNORE = "ignore"  # class_map value: a label that is neither ball nor robot (goal posts, spots)
BOUNDS_TOLERANCE = 0.02  # boxes may overflow the image by this fraction of its side (tools clip late)


@dataclass
class RefineConfig:
    """``refine`` section of params.yaml."""

    refined: str = "data/sim/refined"  # the refined export: a file or folder in any of the four formats
    keep_unreviewed: bool = False  # frames absent from the refined set keep their pseudo-labels
    class_map: dict[str, str] = setting(factory=lambda: {
        "ball": "ball", "sports ball": "ball", "soccer ball": "ball", "robot": "robot", "nao": "robot",
        "goalpost": IGNORE, "goal post": IGNORE, "goalspot": IGNORE, "penalty spot": IGNORE},
        choices=(*CLASSES, IGNORE))
    yolo_names: list[str] = field(default_factory=lambda: ["ball", "robot", "goalpost", "goalspot"])
    moved_iou: float = 0.9  # audit: a pseudo box paired with a refined one below this IoU was moved
    pair_iou: float = 0.1  # audit: below this IoU a pseudo and a refined box are different objects

    def validate(self) -> list[str]:
        if not 0 < self.pair_iou <= self.moved_iou <= 1:
            return [f"pair_iou / moved_iou: need 0 < pair_iou <= moved_iou <= 1, got {self.pair_iou}, "
                    f"{self.moved_iou}"]
        return []


@dataclass
class ImportResult:
    labels: pd.DataFrame  # schema.LABELS: refined rows, plus pseudo rows of unreviewed frames if kept
    frames: pd.DataFrame  # schema.LABELLED_FRAMES: the frames whose labels are final
    audit: dict
    per_frame: pd.DataFrame
    skipped_shapes: list[str]


def import_labels(frames_dir: Path, pseudo: pd.DataFrame, refined_path: Path, config: RefineConfig) -> ImportResult:
    """The final label table from a refined export and the pseudo-labels it corrects."""
    refined_path = Path(refined_path)
    index = store.FramesStore(frames_dir).index
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SkippedShapes)
        images = annotations.read(refined_path, dict(enumerate(config.yolo_names)))
    skipped = [str(w.message) for w in caught if issubclass(w.category, SkippedShapes)]
    if not images:
        raise InputError(refined_path, "the refined set holds no images")
    find = frame_finder(index)
    version = _content_hash(refined_path)
    reviewed: dict[str, str] = {}
    matched = []
    for i, image in enumerate(images):
        meta = find(image.name)
        where = f"image #{i} {image.name!r}"
        if meta is None:
            raise InputError(refined_path, f"{where} is not in the frames store {frames_dir} (frames are matched by "
                                           "their path or file name without extension)")
        if meta["frame_id"] in reviewed:
            raise InputError(refined_path, f"{where} and {reviewed[meta['frame_id']]!r} are the same frame "
                                           f"{meta['frame_id']}: duplicate image names")
        reviewed[meta["frame_id"]] = image.name
        matched.append((where, image, meta))
    rows = export_rows(matched, refined_path, config, version)
    labels = pd.DataFrame(rows, columns=schema.LABELS.names)
    frames = pd.DataFrame({"frame_id": list(reviewed), "status": "reviewed"})
    unreviewed = index.loc[~index["frame_id"].isin(reviewed), "frame_id"]
    if config.keep_unreviewed:
        labels = pd.concat([labels, pseudo[pseudo["frame_id"].isin(unreviewed)]], ignore_index=True)
        frames = pd.concat([frames, pd.DataFrame({"frame_id": unreviewed, "status": "unreviewed"})],
                           ignore_index=True)
    labels = labels.sort_values(["frame_id", "cls", "x1", "y1"], kind="stable").reset_index(drop=True)
    frames = frames.sort_values("frame_id", kind="stable").reset_index(drop=True)
    per_frame, totals = audit(pseudo, labels[labels["origin"] == "refined"], index, set(reviewed), config)
    totals.update({"refined_path": str(refined_path), "refined_version": version, "skipped_shapes": skipped,
                   "frames_in_store": len(index), "frames_reviewed": len(reviewed),
                   "frames_unreviewed": int(len(unreviewed)), "keep_unreviewed": config.keep_unreviewed})
    return ImportResult(labels, frames, totals, per_frame, skipped)


def export_rows(matched, path: Path, config: RefineConfig, version: str) -> list[dict]:
    """LABELS rows of an export's images, each matched to its frame's metadata (``(where,
    image, meta)``): boxes in pixels, labels through ``config.class_map`` (``ignore`` dropped),
    balls with their circle. Raises InputError for a size mismatch, an unknown label or a box
    outside its image."""
    class_map = {k.lower(): v for k, v in config.class_map.items()}
    rows: list[dict] = []
    for where, image, meta in matched:
        width, height = int(meta["width"]), int(meta["height"])
        if image.width and image.height and (image.width, image.height) != (width, height):
            raise InputError(path, f"{where} is {image.width}x{image.height} in the export but "
                                   f"{width}x{height} in the frames store (a resized export?)")
        for j, box in enumerate(image.in_pixels(width, height)):
            cls = class_map.get(box.label.lower())
            if cls is None:
                raise InputError(path, f"{where}, box #{j}: unknown label {box.label!r}; map it in "
                                       f"refine.class_map (known: {sorted(class_map)})")
            if cls == IGNORE:
                continue
            rows.append(_refined_row(meta["frame_id"], cls, box, width, height, version, path, f"{where}, box #{j}"))
    return rows


def frame_finder(index: pd.DataFrame):
    """image name in an export -> the frame's metadata, or None. Exports name images by file
    name, by a path inside the dataset (``Train/img0.jpg``) or with a folder prefix of their own
    (``images/...``): the longest trailing part of the name's path (without extension) that
    identifies exactly one frame wins, so ``Train/img0`` and ``Test/img0`` stay apart."""
    by_tail: dict[str, dict | None] = {}
    for meta in index.to_dict("records"):
        name = meta.get("original_name")
        parts = PurePosixPath(name).with_suffix("").parts if isinstance(name, str) and name else (frame_key(meta),)
        for k in range(len(parts)):
            tail = "/".join(parts[k:])
            by_tail[tail] = None if tail in by_tail else meta  # None: more than one frame has this tail

    def find(image_name: str) -> dict | None:
        parts = PurePosixPath(image_name.replace("\\", "/")).with_suffix("").parts
        for k in range(len(parts)):
            meta = by_tail.get("/".join(parts[k:]))
            if meta is not None:
                return meta
        return None

    return find


def _refined_row(frame_id: str, cls: str, box: Box, width: int, height: int, version: str, path: Path,
                 where: str) -> dict:
    tol_x, tol_y = BOUNDS_TOLERANCE * width, BOUNDS_TOLERANCE * height
    if box.x2 - box.x1 <= 0 or box.y2 - box.y1 <= 0:
        raise InputError(path, f"{where}: non-positive size ({box.x1}, {box.y1}, {box.x2}, {box.y2})")
    if box.x1 < -tol_x or box.y1 < -tol_y or box.x2 > width + tol_x or box.y2 > height + tol_y:
        raise InputError(path, f"{where}: ({box.x1:.1f}, {box.y1:.1f}, {box.x2:.1f}, {box.y2:.1f}) lies outside "
                               f"the {width}x{height} image")
    x1, y1 = max(0.0, box.x1), max(0.0, box.y1)
    x2, y2 = min(float(width), box.x2), min(float(height), box.y2)
    if cls == "ball":
        cx, cy, r = box.circle or ball_circle(x1, y1, x2, y2, width, height)
    else:
        cx = cy = r = math.nan
    return {"frame_id": frame_id, "cls": cls, "x1": x1, "y1": y1, "x2": x2, "y2": y2, "cx": cx, "cy": cy, "r": r,
            "score": 1.0, "backend": "refined", "backend_version": version, "origin": "refined"}


def _content_hash(path: Path) -> str:
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    digest = hashlib.sha256()
    for f in files:
        digest.update(f.relative_to(path.parent).as_posix().encode() + f.read_bytes())
    return digest.hexdigest()[:12]


# ------------------------------------------------------------------------------------------ audit

AUDIT_COUNTS = ("kept", "moved", "deleted", "added")


def audit(pseudo: pd.DataFrame, refined: pd.DataFrame, index: pd.DataFrame, reviewed: set[str],
          config: RefineConfig, iou: float = 0.5) -> tuple[pd.DataFrame, dict]:
    """Per reviewed frame and class: pseudo boxes kept (paired, IoU >= moved_iou), moved (paired
    below it), deleted (unpaired pseudo) and added (unpaired refined); pairs are formed greedily
    by IoU, never below ``pair_iou``. Totals add the pseudo-labels' precision / recall at ``iou``."""
    conditions = dict(zip(index["frame_id"], index["condition"].fillna("unknown")))
    groups = {name: {k: g for k, g in table.groupby(["frame_id", "cls"])} for name, table in
              (("pseudo", pseudo), ("refined", refined))}
    empty = np.zeros((0, 4))
    records = []
    match_totals = {c: [0, 0, 0] for c in CLASSES}
    for frame_id in sorted(reviewed):
        record = {"frame_id": frame_id, "condition": conditions.get(frame_id, "unknown")}
        for cls in CLASSES:
            p = groups["pseudo"].get((frame_id, cls))
            r = groups["refined"].get((frame_id, cls))
            pb = empty if p is None else p[["x1", "y1", "x2", "y2"]].to_numpy(np.float64)
            rb = empty if r is None else r[["x1", "y1", "x2", "y2"]].to_numpy(np.float64)
            counts = _pair(pb, rb, config.pair_iou, config.moved_iou)
            record.update({f"{cls}_{k}": v for k, v in zip(AUDIT_COUNTS, counts)})
            scores = np.zeros(0) if p is None else p["score"].to_numpy()
            for i, v in enumerate(metrics.match_counts(pb, scores, rb, iou)):
                match_totals[cls][i] += v
        records.append(record)
    columns = ["frame_id", "condition", *(f"{c}_{k}" for c in CLASSES for k in AUDIT_COUNTS)]
    per_frame = pd.DataFrame(records, columns=columns)
    totals: dict = {"iou": iou, "moved_iou": config.moved_iou, "pair_iou": config.pair_iou, "classes": {}}
    for cls in CLASSES:
        tp, fp, fn = match_totals[cls]
        entry = {k: int(per_frame[f"{cls}_{k}"].sum()) for k in AUDIT_COUNTS}
        changed = per_frame[[f"{cls}_{k}" for k in AUDIT_COUNTS[1:]]].sum(axis=1) > 0
        entry.update({"pseudo_boxes": entry["kept"] + entry["moved"] + entry["deleted"],
                      "refined_boxes": entry["kept"] + entry["moved"] + entry["added"],
                      "precision": tp / (tp + fp) if tp + fp else 0.0, "recall": tp / (tp + fn) if tp + fn else 0.0,
                      "frames_changed": int(changed.sum())})
        totals["classes"][cls] = entry
    return per_frame, totals


def _pair(pseudo: np.ndarray, refined: np.ndarray, pair_iou: float, moved_iou: float) -> tuple[int, int, int, int]:
    """Greedy IoU pairing -> kept, moved, deleted, added."""
    if len(pseudo) == 0 or len(refined) == 0:
        return 0, 0, len(pseudo), len(refined)
    ious = metrics.box_iou(pseudo, refined)
    kept = moved = 0
    used_p, used_r = set(), set()
    for flat in np.argsort(-ious, axis=None, kind="stable"):
        i, j = divmod(int(flat), ious.shape[1])
        if ious[i, j] < pair_iou:
            break
        if i in used_p or j in used_r:
            continue
        used_p.add(i)
        used_r.add(j)
        if ious[i, j] >= moved_iou:
            kept += 1
        else:
            moved += 1
    return kept, moved, len(pseudo) - len(used_p), len(refined) - len(used_r)
