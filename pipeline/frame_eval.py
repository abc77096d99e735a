"""Full-frame evaluation of detections: the labelled balls of the frames detected on
(:class:`FrameTruth`), full-frame AP (:func:`frame_ap`) and each frame's hits, misses and false
positives (:func:`frame_outcomes`). Apart from ``pipeline.fullframe`` (the metrics files as a
table), so that the report and the model card do not depend on the label readers.

:func:`frame_ap` scores detections against a labels table with the same COCO code as the patch
metrics (``metrics.coco_ap`` with circle IoU, one image per frame). Unlike patch F1 it does not
depend on how negatives were sampled, so it is the headline number for users.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import annotations, metrics, schema, store
from pipeline.errors import InputError
from pipeline.frames import Frame
from pipeline.labels import RefineConfig, export_rows, frame_finder

__all__ = ["FrameTruth", "frame_ap", "frame_outcomes"]


class FrameTruth:
    """The labelled balls of the frames detected on, from a LABELS Parquet table (by frame id) or
    from an annotation export (CVAT, COCO, YOLO, Label Studio: whatever ``import-labels``
    imports, the same class map), whose images are matched to frames as they are read by the
    longest unambiguous tail of the frame's path, as ``import-labels`` matches them
    (``pipeline.labels``). With an export only the matched frames count in the AP: a frame
    without an annotation entry is unknown, not empty."""

    def __init__(self, path: str | Path, refine_config=None):
        self.path = Path(path)
        self.config = refine_config or RefineConfig()
        self.images = None  # an export's images; None for a LABELS table
        self._ids: set[str] = set()  # frames matched to an export's images
        if self.path.is_file() and self.path.suffix == ".parquet":
            self._table = store.read_table(self.path, schema.LABELS)
            return
        if not self.path.exists():
            raise InputError(self.path, "no such labels file or annotation export")
        self.images = annotations.read(self.path, dict(enumerate(self.config.yolo_names)))
        if not self.images:
            raise InputError(self.path, "the annotation export holds no images")
        self._find = frame_finder(pd.DataFrame({"original_name": [im.name for im in self.images],
                                                "frame_id": [str(i) for i in range(len(self.images))]}))
        self._rows: list[dict] = []
        self._table = None

    def follow(self, frames: Iterable[Frame]) -> Iterator[Frame]:
        """Pass the frames through, matching each to its annotation entry (exports only)."""
        for meta, rgb in frames:
            if self.images is not None and meta["frame_id"] not in self._ids:
                name = meta.get("original_name") or meta["frame_id"]
                hit = self._find(str(name))
                if hit is not None:
                    k = int(hit["frame_id"])
                    self._rows += export_rows([(f"image #{k} {self.images[k].name!r}", self.images[k], meta)],
                                              self.path, self.config, "export")
                    self._ids.add(meta["frame_id"])
                    self._table = None
            yield meta, rgb

    def table(self) -> pd.DataFrame:
        if self._table is None:
            self._table = pd.DataFrame(self._rows, columns=schema.LABELS.names)
        return self._table

    def labelled_frames(self, frame_ids: Iterable[str]) -> list[str]:
        """The frames that count: all of them for a LABELS table (a reviewed frame without balls
        has no rows), the matched ones for an export."""
        return list(frame_ids) if self.images is None else [f for f in frame_ids if f in self._ids]

    def circles(self, frame_id: str) -> pd.DataFrame:
        """The frame's labelled ball circles (empty when it has none)."""
        table = self.table()
        return metrics.label_circles(table[table["frame_id"] == frame_id])


def frame_ap(detections: pd.DataFrame, labels: pd.DataFrame, frame_ids: Iterable[str] | None = None,
             thresholds=metrics.MAP_THRESHOLDS, min_radius: float = 0.0) -> dict:
    """Full-frame ball AP with circle IoU: COCO AP@0.5 and the mean over ``thresholds``
    (0.70:0.05:0.95), one image per frame of ``frame_ids`` (default: every frame that has a
    detection or a labelled ball; pass the frames actually processed, so that a labelled frame
    without detections counts as missed and unprocessed frames do not). Labelled balls with
    r < ``min_radius`` are left out. NaN APs when there is no labelled ball.

    ``by_radius``: the same APs per bin of ``metrics.RADIUS_BINS`` (ball radius in px), as COCO's
    small / medium / large: balls outside the bin, detections that take them and unmatched
    detections of a radius outside it are left out."""
    truth = metrics.label_circles(labels)
    truth = truth[truth["r"] >= min_radius]
    det = detections[["frame_id", "cx", "cy", "r", "score"]]
    if frame_ids is None:
        ids = sorted(set(det["frame_id"]) | set(truth["frame_id"]))
    else:
        ids = sorted(set(frame_ids))
    det_by = {k: g for k, g in det.groupby("frame_id", sort=False)}
    tru_by = {k: g for k, g in truth.groupby("frame_id", sort=False)}
    empty = pd.DataFrame(columns=["cx", "cy", "r", "score"])
    per_det = [(d[["cx", "cy", "r"]].to_numpy(np.float64).reshape(-1, 3), d["score"].to_numpy(np.float64))
               for d in (det_by.get(i, empty) for i in ids)]
    per_tru = [tru_by[i][["cx", "cy", "r"]].to_numpy(np.float64).reshape(-1, 3) if i in tru_by else np.zeros((0, 3))
               for i in ids]
    thresholds = np.asarray(thresholds, np.float64).reshape(-1)

    def aps(lo: float = -math.inf, hi: float = math.inf) -> dict:
        outside = [(t[:, 2] <= lo) | (t[:, 2] > hi) for t in per_tru]
        values = metrics.coco_ap(per_det, per_tru, metrics.circle_iou, np.r_[0.5, thresholds],
                                 truths_ignored=outside,
                                 detections_outside=[(d[:, 2] <= lo) | (d[:, 2] > hi) for d, _ in per_det]) \
            if ids else np.full(len(thresholds) + 1, np.nan)
        return {"ap50": float(values[0]), "map_70_95": float(np.mean(values[1:])) if len(thresholds) else math.nan,
                **{f"ap{int(round(t * 100)):02d}": float(ap) for t, ap in zip(thresholds, values[1:])},
                "balls": int(sum((~o).sum() for o in outside))}

    out = aps()
    out.update(frames=len(ids), detections=int(sum(len(s) for _, s in per_det)))
    out["by_radius"] = {metrics.radius_bin_name(lo, hi): {k: v for k, v in aps(lo, hi).items()
                                                          if k in ("ap50", "map_70_95", "balls")}
                        for lo, hi in zip(metrics.RADIUS_BINS[:-1], metrics.RADIUS_BINS[1:])}
    return out


def frame_outcomes(detections: pd.DataFrame, labels: pd.DataFrame, frame_ids: Iterable[str], threshold: float,
                   iou: float = 0.5) -> pd.DataFrame:
    """Per frame of ``frame_ids``: labelled balls, hits, misses and false positives of the
    detections at or above ``threshold`` (what an overlay shows), matched greedily by score at
    circle IoU >= ``iou``; so a person (and the report) can go straight to the frames that fail."""
    truth = metrics.label_circles(labels)
    det = detections[detections["score"] >= threshold]
    det_by = {k: g for k, g in det.groupby("frame_id")}
    tru_by = {k: g[["cx", "cy", "r"]].to_numpy(np.float64) for k, g in truth.groupby("frame_id")}
    rows = []
    for frame_id in frame_ids:
        d = det_by.get(frame_id, det.iloc[:0])
        true = tru_by.get(frame_id, np.zeros((0, 3)))
        hits, false_positives, misses = metrics.match_counts(d[["cx", "cy", "r"]].to_numpy(np.float64),
                                                             d["score"].to_numpy(), true, iou, metrics.circle_iou)
        rows.append({"frame_id": frame_id, "balls": len(true), "hits": hits, "misses": misses,
                     "false_positives": false_positives})
    return pd.DataFrame(rows, columns=["frame_id", "balls", "hits", "misses", "false_positives"])
