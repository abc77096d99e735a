"""Stage ``detect``: full-frame ball detection with the patch model over logs, videos, image
folders or a frames store, and its evaluation against frame labels.

Per frame the candidates (``pipeline.proposals``) go through ``pipeline.inference.detect_frame``
(the model in batches, NMS, re-centred views), and the detections become rows of
``schema.DETECTIONS``; overlays and a video (``pipeline.overlays``) and, with labels, the
full-frame AP and per-frame outcomes (``pipeline.frame_eval``) are written beside them.

Frames come from anything ``extract`` reads (logs, videos, image folders: the same readers and
frame ids, nothing written: ``pipeline.frames.iter_frames``) or from a frames store folder.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import schema, store
from pipeline.errors import InputError
from pipeline.frame_eval import FrameTruth, frame_ap, frame_outcomes
from pipeline.frames import Frame, iter_frames
from pipeline.inference import TorchScorer, detect_frame, load_scorer
from pipeline.overlays import Drawer
from pipeline.proposals import DetectConfig, make_generator
from pipeline.windows import BALL_SHARE

__all__ = ["DetectResult", "detect_frames", "run_detect"]


@dataclass
class DetectResult:
    detections: pd.DataFrame  # schema.DETECTIONS
    # One row per frame: frame_id, source, camera, timestamp_ns, original_name (an image file's
    # path in its folder), width, height, candidates, detections, seconds (not written to files).
    frames: pd.DataFrame
    generator: str
    problems: list[str] = field(default_factory=list)
    metrics: dict | None = None  # frame_ap, when labels were given

    def summary(self) -> str:
        f = self.frames
        lines = []
        if self.metrics is not None:
            m = self.metrics
            lines.append(f"detect: full-frame ball AP@0.5 {_fmt(m['ap50'])}, mAP@0.70:0.95 {_fmt(m['map_70_95'])} "
                         f"on {m['frames']} frames with {m['balls']} labelled balls")
        seconds = f["seconds"].sum() if len(f) else 0.0
        lines.append(f"detect: {len(f)} frames, {len(self.detections)} detections; {self.generator} proposals: "
                     f"{f['candidates'].mean() if len(f) else 0:.1f} candidates per frame (min "
                     f"{f['candidates'].min() if len(f) else 0}, max {f['candidates'].max() if len(f) else 0}); "
                     f"{len(f) / seconds if seconds else 0:.1f} frames/s")
        if self.problems:
            lines.append(f"  {len(self.problems)} problems, e.g. {self.problems[0]}")
        return "\n".join(lines)


def _fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.4f}"


def detect_frames(scorer, frames: Iterable[Frame], config: DetectConfig, generator=None, ball_share: float = BALL_SHARE,
                  on_frame: Callable[[dict, np.ndarray, pd.DataFrame], None] | None = None) -> DetectResult:
    """Detections on every frame. ``scorer``: a BallDetector, :class:`TorchScorer`,
    :class:`OnnxScorer` or any callable with ``patch_size``: uint8 (N, S, S, 3) -> (prob, xyr).
    ``generator``: candidate windows per frame (default: the configured one). ``on_frame(meta,
    rgb, detections of the frame)`` is called after each frame (overlays)."""
    if not hasattr(scorer, "patch_size"):
        scorer = TorchScorer(scorer)
    generator = generator or make_generator(config, ball_share)
    name = getattr(generator, "name", type(generator).__name__)
    tables, rows = [], []
    for meta, rgb in frames:
        start = time.perf_counter()
        height, width = rgb.shape[:2]
        windows = generator(rgb)
        found = detect_frame(scorer, rgb, windows, config, ball_share)
        seconds = time.perf_counter() - start
        cx, cy, r = found["cx"], found["cy"], found["r"]
        table = pd.DataFrame({
            "frame_id": meta["frame_id"], "source": meta.get("source", ""), "camera": meta.get("camera", ""),
            **{k: found[k] for k in ("cx", "cy", "r")},
            "x1": np.clip(cx - r, 0, width), "y1": np.clip(cy - r, 0, height),
            "x2": np.clip(cx + r, 0, width), "y2": np.clip(cy + r, 0, height), "score": found["score"],
            "generator": name, **{k: found[k] for k in ("window_x", "window_y", "window_size")}},
            columns=schema.DETECTIONS.names)
        tables.append(table)
        rows.append({"frame_id": meta["frame_id"], "source": meta.get("source", ""), "camera": meta.get("camera", ""),
                     "timestamp_ns": meta.get("timestamp_ns"),
                     "original_name": meta["original_name"] if isinstance(meta.get("original_name"), str) else "",
                     "width": width, "height": height, "candidates": len(windows), "detections": len(table),
                     "seconds": seconds})
        if on_frame is not None:
            on_frame(meta, rgb, table)
    detections = (pd.concat(tables, ignore_index=True) if tables
                  else pd.DataFrame(columns=schema.DETECTIONS.names))
    frames_table = pd.DataFrame(rows, columns=["frame_id", "source", "camera", "timestamp_ns", "original_name",
                                               "width", "height", "candidates", "detections", "seconds"])
    return DetectResult(detections, frames_table, name)


def run_detect(model: str | Path, inputs: list[str | Path], out: str | Path, config: DetectConfig, *,
               ball_share: float = BALL_SHARE, draw_overlays: bool = False, video: bool = False,
               labels: str | Path | None = None, refine_config=None, frame_ids: Iterable[str] | None = None,
               metrics_path: str | Path | None = None, fps: float = 10.0, progress: bool = True,
               name: str | None = None) -> DetectResult:
    """The ``detect`` command's core: ``out/detections.parquet`` (schema.DETECTIONS),
    ``out/frames.csv`` (candidates and detections per frame; with labels its balls, hits, misses
    and false positives at ``draw_threshold``), ``out/summary.json``; with
    ``draw_overlays`` ``out/overlays/*.png``, with ``video`` ``out/video/*.mp4``; with ``labels``
    (a LABELS Parquet table, or an annotation export read through ``refine_config``: see
    :class:`FrameTruth`) the full-frame AP over the labelled frames, in the summary and at
    ``metrics_path``. ``out`` is
    replaced atomically."""
    from tqdm import tqdm

    scorer = load_scorer(model)
    truth = None if labels is None else FrameTruth(labels, refine_config)
    for p in inputs:
        if not Path(p).exists():
            raise InputError(p, "no such file or folder")
    problems: list[str] = []
    with store.atomic_dir(out) as tmp:
        drawer = None
        if draw_overlays or video:
            drawer = Drawer(tmp, truth.circles if truth is not None else None, config.draw_threshold,
                            draw_overlays, video, fps)
        frames = iter_frames(inputs, config.every_nth, frame_ids, problems)
        if truth is not None:
            frames = truth.follow(frames)
        frames = tqdm(frames, desc="detect", unit="frame", disable=None if progress else True)
        try:
            result = detect_frames(scorer, frames, config, ball_share=ball_share, on_frame=drawer)
        finally:
            if drawer is not None:
                drawer.close()
        if len(result.frames) == 0:
            raise InputError(inputs[0], "no frames to detect on" + (" (none of the selected frame ids)"
                                                                     if frame_ids is not None else ""))
        result.problems = problems
        if truth is not None:
            labelled = truth.labelled_frames(result.frames["frame_id"])
            if not labelled:
                raise InputError(labels, "labels none of the frames detected on (frames are matched by frame id, "
                                         "or for an annotation export by their path or file name)")
            result.metrics = {**frame_ap(result.detections, truth.table(), labelled),
                              "frames_processed": len(result.frames), "labels": str(labels)}
        store.write_table(tmp / "detections.parquet", result.detections, schema.DETECTIONS)
        # Outputs hold no wall-clock time (a re-run must write the same files): the frame rate is
        # printed by the summary, and measured by benchmarks/latency.py.
        per_frame = result.frames.drop(columns="seconds")
        if truth is not None:  # hits, misses, false positives of the labelled frames (as drawn)
            outcomes = frame_outcomes(result.detections, truth.table(), labelled, config.draw_threshold)
            per_frame = per_frame.merge(outcomes, on="frame_id", how="left").astype(
                {c: "Int64" for c in outcomes.columns[1:]})
        per_frame.to_csv(tmp / "frames.csv", index=False)
        f = result.frames
        name = name or ", ".join(map(str, inputs))
        summary = {"name": name, "model": str(model), "inputs": [str(p) for p in inputs],
                   "generator": result.generator,
                   "frames": len(f), "detections": len(result.detections),
                   "candidates_per_frame": {"mean": float(f["candidates"].mean()), "min": int(f["candidates"].min()),
                                            "max": int(f["candidates"].max())},
                   "config": dict(config.__dict__), "problems": problems[:100]}
        if result.metrics is not None:
            summary = {"full_frame": result.metrics, **summary}
        store.write_json(tmp / "summary.json", store.finite(summary))
    if metrics_path is not None and result.metrics is not None:
        store.write_json(metrics_path, store.finite({
            "name": name, "model": str(model), "full_frame": result.metrics, "generator": result.generator,
            "frames": len(result.frames), "candidates_per_frame": summary["candidates_per_frame"]}))
    return result
