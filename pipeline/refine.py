"""Stages ``export-labels`` and ``import-labels``: the manual-refinement round trip.

:func:`export_labels` writes frames as image files and a label table in one of the annotation
formats, for people to correct; the refined export comes back through
:func:`pipeline.labels.import_labels` (format told from its content, images matched to frames by
file stem, the audit), whose result :func:`write_report` writes up.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import pandas as pd
from tqdm import tqdm

from pipeline import annotations, schema, store
from pipeline.annotations.base import Box, ImageAnnotations
from pipeline.errors import InputError
from pipeline.labelers.base import CLASSES
from pipeline.labelers.from_files import frame_key
from pipeline.labels import ImportResult


def truth_as_labels(truth: pd.DataFrame, frame_ids: set[str]) -> pd.DataFrame:
    """The simulator's truth of the frames ``frame_ids`` (it covers every image of a log) as a
    label table (score 1), so the demo exports it as the 'refined' set."""
    rows = truth[truth["cls"].isin(CLASSES) & truth["frame_id"].isin(frame_ids)].copy()
    rows["score"] = 1.0
    rows["backend"] = "simulator"
    rows["backend_version"] = ""
    rows["origin"] = "refined"
    return rows[schema.LABELS.names].reset_index(drop=True)


def export_labels(frames_dir: Path, labels: pd.DataFrame, fmt: str, out: Path, *, images: bool = True,
                  progress: bool = True) -> dict:
    """Every frame of the store and its labels in ``fmt`` under ``out`` (replaced atomically);
    the frames as PNG files under ``out/images`` unless ``images`` is false."""
    if fmt not in annotations.FORMATS:
        raise InputError(out, f"unknown format {fmt!r}; expected one of {', '.join(annotations.FORMATS)}")
    frames = store.FramesStore(frames_dir)
    if len(frames) == 0:
        raise InputError(frames_dir, "the frames store holds no frames")
    index = frames.index
    unknown = set(labels["frame_id"]) - set(index["frame_id"])
    if unknown:
        raise InputError(frames_dir, f"{len(unknown)} labelled frames are not in the store, e.g. {sorted(unknown)[:3]}")
    names = _export_names(index, frames_dir)
    by_frame = {k: g for k, g in labels.groupby("frame_id")}
    exported = []
    for meta in index.to_dict("records"):
        rows = by_frame.get(meta["frame_id"])
        boxes = [] if rows is None else [_box(r) for r in rows.to_dict("records")]
        exported.append(ImageAnnotations(names[meta["frame_id"]], boxes, int(meta["width"]), int(meta["height"])))
    with store.atomic_dir(out) as tmp:
        annotations.write(fmt, tmp, exported, labels=list(CLASSES))
        if images:
            (tmp / "images").mkdir()
            bar = tqdm(total=len(index), desc="export images", unit="frame", disable=None if progress else True)
            for meta, rgb in frames.frames():
                cv2.imwrite(str(tmp / "images" / names[meta["frame_id"]]), rgb[..., ::-1])
                bar.update()
            bar.close()
    return {"frames": len(index), "boxes": int(len(labels)), "format": fmt}


def _export_names(index: pd.DataFrame, frames_dir: Path) -> dict[str, str]:
    """frame id -> image file name; the stem is how the refined export finds its frame again."""
    names = {}
    seen: dict[str, str] = {}
    for meta in index.to_dict("records"):
        key = frame_key(meta)
        if key in seen:
            raise InputError(frames_dir, f"frames {seen[key]} and {meta['frame_id']} would both be exported as "
                                         f"{key!r}; give the image files distinct names")
        seen[key] = meta["frame_id"]
        names[meta["frame_id"]] = f"{key}.png"
    return names


def _box(row: dict) -> Box:
    circle = {} if math.isnan(row["r"]) else {"cx": row["cx"], "cy": row["cy"], "r": row["r"]}
    return Box(row["cls"], row["x1"], row["y1"], row["x2"], row["y2"], row["score"], **circle)


def write_report(result: ImportResult, directory: Path) -> None:
    """``audit.json`` (DVC metrics), ``audit.md`` and ``per_frame.csv`` in ``directory``."""
    a = result.audit
    store.write_json(directory / "audit.json", a)
    with store.atomic_file(directory / "per_frame.csv", "w") as f:
        result.per_frame.to_csv(f, index=False)
    lines = ["# Manual refinement audit", "",
             f"Refined set `{a['refined_path']}` (content hash {a['refined_version']}): {a['frames_reviewed']} of "
             f"{a['frames_in_store']} frames reviewed; {a['frames_unreviewed']} unreviewed frames "
             + ("keep their pseudo-labels." if a["keep_unreviewed"] else "are left out of the final labels."), "",
             f"A pseudo box paired with a refined one (IoU >= {a['pair_iou']}) is *kept* at IoU >= {a['moved_iou']}, "
             f"else *moved*; unpaired pseudo boxes were *deleted*, unpaired refined boxes *added*. Precision and "
             f"recall of the pseudo-labels against the refined ones at IoU {a['iou']}.", "",
             "| class | pseudo | refined | kept | moved | deleted | added | frames changed | precision | recall |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for cls, e in a["classes"].items():
        lines.append(f"| {cls} | {e['pseudo_boxes']} | {e['refined_boxes']} | {e['kept']} | {e['moved']} | "
                     f"{e['deleted']} | {e['added']} | {e['frames_changed']} | {e['precision']:.3f} | "
                     f"{e['recall']:.3f} |")
    if result.skipped_shapes:
        lines += ["", "Shapes the importer does not read (left out):", ""] + [f"- {s}" for s in result.skipped_shapes]
    lines += ["", "Per frame: `per_frame.csv`.", ""]
    with store.atomic_file(directory / "audit.md", "w") as f:
        f.write("\n".join(lines))
