"""Stage ``prelabel``: pseudo-labels for every frame from a labeller backend.

The paper pre-labels with YOLO-World; the ``classical`` backend needs no weights so the demo
runs anywhere, and ``labels`` reads detections a team already has. Whatever the backend, the
output is one ``schema.LABELS`` table and, where the simulator's truth exists, the ball
precision and recall of those pseudo-labels, so users see how noisy they are.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from pipeline import metrics, schema, store
from pipeline.errors import InputError
from pipeline.labelers.base import CLASSES, Detection, Labeller
from pipeline.limits import setting
from pipeline.windows import BALL_SHARE

BACKENDS = ("classical", "labels", "yolo_world", "detector")


@dataclass
class PrelabelConfig:
    """``prelabel`` section of params.yaml."""

    backend: str = setting("classical", choices=BACKENDS)
    score_threshold: float = setting(0.3, ge=0, le=1)
    nms_iou: float = setting(0.5, gt=0, le=1)
    batch_size: int = setting(16, ge=1)
    labels_path: str = ""  # backend "labels": a folder of YOLO txt files or a COCO JSON file
    yolo_names: list[str] = field(default_factory=lambda: ["ball", "robot", "goalpost", "goalspot"])
    weights: str = "models/yolov8s-worldv2.pt"  # yolo_world: local checkpoint; detector: .onnx, checkpoint or SPQR folder
    prompts: dict[str, list[str]] = field(default_factory=lambda: {"ball": ["soccer ball"], "robot": ["robot"]})
    clip_weights: str = ""  # local CLIP ViT-B/32 file; empty: the checkpoint's own vocabulary
    device: str = "auto"  # auto = CUDA when present, else CPU
    image_size: int = 640
    # detector: its candidates. Classical by default: the study's proposer is trained after this
    # stage, from its labels; learned reads detect.proposer (one trained before, e.g. last event's).
    proposals: str = setting("classical", choices=("classical", "learned", "sliding"))

    def validate(self) -> list[str]:
        problems = []
        if not self.prompts.get("ball"):
            problems.append(f"prompts: needs at least one 'ball' prompt, got {self.prompts}")
        if self.image_size < 32 or self.image_size % 32:
            problems.append(f"image_size: must be a multiple of 32, got {self.image_size}")
        if self.backend == "labels" and not self.labels_path:
            problems.append("labels_path: backend 'labels' needs the folder or file of existing detections")
        return problems


def make_labeller(config: PrelabelConfig, detect=None, ball_share: float = BALL_SHARE) -> Labeller:
    """The configured backend; ``detect`` (the ``detect`` section, a DetectConfig) and ``ball_share``
    (``patches.ball_share``) are backend detector's candidates and trained scale."""
    if config.backend == "detector":
        from pipeline.labelers.detector import DetectorLabeller
        from pipeline.proposals import DetectConfig

        return DetectorLabeller(Path(config.weights), detect or DetectConfig(), ball_share)
    if config.backend == "classical":
        from pipeline.labelers.classical import ClassicalLabeller

        return ClassicalLabeller()
    if config.backend == "yolo_world":
        from pipeline.labelers.yolo_world import YoloWorldLabeller

        return YoloWorldLabeller(Path(config.weights), config.prompts,
                                 clip_weights=Path(config.clip_weights) if config.clip_weights else None,
                                 device=config.device, image_size=config.image_size,
                                 min_score=config.score_threshold, nms_iou=config.nms_iou)
    from pipeline.labelers.from_files import FileLabeller

    return FileLabeller(Path(config.labels_path), yolo_names=dict(enumerate(config.yolo_names)))


def _rows(frame_id: str, dets: list[Detection], labeller: Labeller, config: PrelabelConfig) -> list[dict]:
    """Threshold, per-class NMS, and the table rows of one frame."""
    rows = []
    for cls in CLASSES:
        mine = [d for d in dets if d.cls == cls and d.score >= config.score_threshold]
        if not mine:
            continue
        keep = metrics.nms(np.array([[d.x1, d.y1, d.x2, d.y2] for d in mine]), np.array([d.score for d in mine]),
                           config.nms_iou)
        for d in (mine[i] for i in keep):
            cx, cy, r = d.circle() if cls == "ball" else (math.nan, math.nan, math.nan)
            rows.append({"frame_id": frame_id, "cls": cls, "x1": d.x1, "y1": d.y1, "x2": d.x2, "y2": d.y2,
                         "cx": cx, "cy": cy, "r": r, "score": d.score, "backend": labeller.name,
                         "backend_version": labeller.version, "origin": "pseudo"})
    return rows


def label_frames(labeller: Labeller, frames: Iterable[tuple[dict, np.ndarray]], config: PrelabelConfig,
                 done: Callable[[int], object] | None = None) -> pd.DataFrame:
    """The LABELS table of ``frames`` ((meta, rgb) pairs) in batches of ``config.batch_size``;
    ``done(n)`` after each batch of n frames."""
    rows: list[dict] = []
    batch: list[tuple[dict, np.ndarray]] = []

    def flush() -> None:
        for (meta, _), dets in zip(batch, labeller.label(batch)):
            rows.extend(_rows(meta["frame_id"], dets, labeller, config))
        if done is not None:
            done(len(batch))
        batch.clear()

    for item in frames:
        batch.append(item)
        if len(batch) >= config.batch_size:
            flush()
    if batch:
        flush()
    return pd.DataFrame(rows, columns=schema.LABELS.names)


@dataclass
class PrelabelResult:
    labels: pd.DataFrame
    frames: int
    seconds: float
    quality: dict | None
    backend_version: str = ""
    vocabulary: str = ""  # yolo_world: which vocabulary it used (CLIP prompts, saved, COCO)

    def summary(self) -> str:
        counts = self.labels["cls"].value_counts().to_dict()
        per_class = ", ".join(f"{counts.get(c, 0)} {c}" for c in CLASSES)
        text = (f"prelabel: {self.frames} frames, {per_class} boxes in {self.seconds:.1f} s "
                f"({self.frames / self.seconds if self.seconds else 0:.1f} frames/s)")
        if self.vocabulary:
            text += f"; vocabulary: {self.vocabulary}"
        if self.quality:
            q = self.quality["ball"]
            text += f"; ball precision {q['precision']:.3f}, recall {q['recall']:.3f} at IoU 0.5 against the truth"
        return text


def prelabel(frames_dir: Path, out: Path, config: PrelabelConfig, truth_path: Path | None = None,
             progress: bool = True, detect=None, ball_share: float = BALL_SHARE) -> PrelabelResult:
    """Label every frame of the store at ``frames_dir``; write the labels table to ``out``.
    ``detect``, ``ball_share``: see :func:`make_labeller`."""
    start = time.perf_counter()
    frames = store.FramesStore(frames_dir)
    if len(frames) == 0:
        raise InputError(frames_dir, "the frames store holds no frames")
    labeller = make_labeller(config, detect, ball_share)
    with tqdm(total=len(frames), desc="prelabel", unit="frame", disable=None if progress else True) as bar:
        labels = label_frames(labeller, frames.frames(), config, bar.update)
    quality = ball_quality(labels, frames.index, store.read_table(truth_path, schema.TRUTH)) if truth_path else None
    store.write_table(out, labels, schema.LABELS)
    return PrelabelResult(labels, len(frames), time.perf_counter() - start, quality, labeller.version,
                          getattr(labeller, "vocabulary", ""))


def write_report(result: PrelabelResult, config: PrelabelConfig, directory: Path) -> None:
    """``quality.json`` (DVC metrics), ``report.md`` and ``scores.png`` in ``directory``."""
    from pipeline import plots

    labels = result.labels
    counts = {c: int((labels["cls"] == c).sum()) for c in CLASSES}
    frames_with = {c: int(labels.loc[labels["cls"] == c, "frame_id"].nunique()) for c in CLASSES}
    summary = {"backend": config.backend, "backend_version": result.backend_version,
               "vocabulary": result.vocabulary or None, "frames": result.frames, "boxes": counts,
               "frames_with": frames_with, "score_threshold": config.score_threshold, "quality": result.quality}
    directory.mkdir(parents=True, exist_ok=True)
    store.write_json(directory / "quality.json", summary)
    plots.score_histogram({c: labels.loc[labels["cls"] == c, "score"].tolist() for c in CLASSES},
                          directory / "scores.png")
    lines = [f"# Pseudo-labels ({config.backend})", "",
             f"{result.frames} frames; score threshold {config.score_threshold}, NMS IoU {config.nms_iou}; "
             f"backend version {result.backend_version}"
             + (f"; vocabulary: {result.vocabulary}" if result.vocabulary else "") + ".", "",
             "| class | boxes | frames with one |", "|---|---|---|"]
    lines += [f"| {c} | {counts[c]} | {frames_with[c]} |" for c in CLASSES]
    if result.quality is None:
        lines += ["", "No ground truth for these frames: pseudo-label quality not measured."]
    else:
        q = result.quality
        lines += ["", f"## Ball pseudo-labels against the ground truth (IoU >= {q['iou']})", "",
                  "| condition | precision | recall | TP | FP | FN |", "|---|---|---|---|---|---|"]
        for name, r in [("all", q["ball"]), *q["per_condition"].items()]:
            lines.append(f"| {name} | {r['precision']:.3f} | {r['recall']:.3f} | {r['tp']} | {r['fp']} | {r['fn']} |")
    lines += ["", "![scores](scores.png)", ""]
    with store.atomic_file(directory / "report.md", "w") as f:
        f.write("\n".join(lines))


def ball_quality(labels: pd.DataFrame, index: pd.DataFrame, truth: pd.DataFrame, iou: float = 0.5) -> dict | None:
    """Ball precision / recall of the pseudo-labels at ``iou``, overall and per condition;
    None when the truth covers none of these frames (your own logs against the demo's truth)."""
    if not truth["frame_id"].isin(index["frame_id"]).any():
        return None
    truth = truth[(truth["cls"] == "ball") & truth["frame_id"].isin(index["frame_id"])]
    balls = labels[labels["cls"] == "ball"]
    by_frame_pred = {k: g for k, g in balls.groupby("frame_id")}
    by_frame_truth = {k: g for k, g in truth.groupby("frame_id")}
    totals: dict[str, list[int]] = {}
    for frame_id, condition in zip(index["frame_id"], index["condition"].fillna("unknown")):
        p = by_frame_pred.get(frame_id)
        t = by_frame_truth.get(frame_id)
        pb = p[["x1", "y1", "x2", "y2"]].to_numpy() if p is not None else np.zeros((0, 4))
        ps = p["score"].to_numpy() if p is not None else np.zeros(0)
        tb = t[["x1", "y1", "x2", "y2"]].to_numpy() if t is not None else np.zeros((0, 4))
        counts = metrics.match_counts(pb, ps, tb, iou)
        for key in ("all", condition):
            acc = totals.setdefault(key, [0, 0, 0])
            for i in range(3):
                acc[i] += counts[i]

    def rates(tp: int, fp: int, fn: int) -> dict:
        return {"tp": tp, "fp": fp, "fn": fn, "precision": tp / (tp + fp) if tp + fp else 0.0,
                "recall": tp / (tp + fn) if tp + fn else 0.0}

    return {"iou": iou, "ball": rates(*totals.get("all", [0, 0, 0])),
            "per_condition": {k: rates(*v) for k, v in sorted(totals.items()) if k != "all"}}
