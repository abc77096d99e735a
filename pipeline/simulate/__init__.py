"""Stage ``simulate``: the built-in demo data, so a fresh clone runs end to end offline.

:mod:`pipeline.simulate.render` draws NAO head-camera sequences of an SPL field; this module
records them into real log files through the same writers the tests use (B-Human ``.log``
with CMYK-packed YUYV JPEGs, MCAP with ``foxglove.CompressedImage``), one deployment
condition per log, and writes the ground truth of every image to a table.
"""

from __future__ import annotations

import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from pipeline import schema, store
from pipeline.limits import setting
from pipeline.logs import bhuman

FORMATS = ("bhuman", "mcap")
LOWER_DELAY_MS = 8  # the lower camera is read a few ms after the upper one
MOTION_FRAMES_PER_CAMERA_FRAME = 3  # the Motion thread runs at ~83 Hz, cameras at 30 Hz


def _environments() -> list[str]:
    from pipeline.simulate.render import ENVIRONMENTS

    return list(ENVIRONMENTS)


def _mcap_schemas() -> tuple[str, ...]:
    from pipeline.logs.mcap import SCHEMAS

    return SCHEMAS


@dataclass
class SimulateConfig:
    """``simulate`` section of params.yaml."""

    seed: int = 2025
    logs: int = setting(12, ge=1)
    frames_per_log: int = setting(600, ge=1)  # time steps at 30 Hz; each gives one upper and one lower image
    environments: list[str] = setting(factory=_environments, choices=_environments, nonempty=True)
    formats: list[str] = setting(factory=lambda: list(FORMATS), choices=FORMATS, nonempty=True)
    mcap_schema: str = setting("foxglove_compressed", choices=_mcap_schemas)
    jpeg_quality: int = setting(75, ge=1, le=100)  # the robot's JPEGImage default
    workers: int = setting(0, ge=0)  # logs rendered in parallel processes; 0 = one per CPU core


@dataclass
class LogPlan:
    """One log to render: its file name, condition, format and seed."""

    index: int
    name: str
    environment: str
    format: str
    seed: int


def plan_logs(config: SimulateConfig) -> list[LogPlan]:
    """Log i gets environment i mod E and format (i div E) mod F, so every condition is
    recorded in every format and no format is confounded with a condition."""
    plans = []
    n_env = len(config.environments)
    for i in range(config.logs):
        env = config.environments[i % n_env]
        fmt = config.formats[(i // n_env) % len(config.formats)]
        seed = int(np.random.SeedSequence([config.seed, i]).generate_state(1)[0])
        plans.append(LogPlan(i, f"sim{i:02d}_{env}", env, fmt, seed))
    return plans


@dataclass
class SimulateResult:
    logs: list[Path]
    images: int
    truth_rows: int
    seconds: float

    def summary(self) -> str:
        size = sum(p.stat().st_size for p in self.logs) / 1e6
        return (f"simulate: {len(self.logs)} logs ({size:.0f} MB), {self.images} images, "
                f"{self.truth_rows} ground-truth objects in {self.seconds:.1f} s")


def simulate(out_dir: Path, truth_path: Path, config: SimulateConfig, progress: bool = True) -> SimulateResult:
    """Render every planned log into ``out_dir`` and the ground truth into ``truth_path``.

    Both outputs are replaced atomically; logs are rendered in parallel processes and the
    result does not depend on how many (each log has its own seed).
    """
    start = time.perf_counter()
    plans = plan_logs(config)
    workers = min(config.workers or os.cpu_count() or 1, len(plans))
    rows: list[dict] = []
    # spawn, not fork: forking a process that already runs threads (OpenCV's, a thread pool of
    # an earlier stage in the same process) can deadlock the child.
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        with store.atomic_dir(out_dir) as tmp:
            results = pool.map(_record_log, [(p, tmp, config) for p in plans])
            for log_rows in tqdm(results, total=len(plans), desc="simulate", unit="log",
                                 disable=None if progress else True):
                rows.extend(log_rows)
            # Inside the block: a failure here leaves the previous logs and truth as they were.
            store.write_table(truth_path, rows, schema.TRUTH)
    finally:
        pool.shutdown(cancel_futures=True)
    paths = [out_dir / _file_name(p) for p in plans]
    images = 2 * config.frames_per_log * len(plans)
    return SimulateResult(paths, images, len(rows), time.perf_counter() - start)


def _file_name(plan: LogPlan) -> str:
    return plan.name + (".log" if plan.format == "bhuman" else ".mcap")


def _record_log(job: tuple[LogPlan, Path, SimulateConfig]) -> list[dict]:
    """Render one log and write it; returns its ground-truth rows."""
    import cv2

    from pipeline.simulate.render import simulate_sequence

    cv2.setNumThreads(1)  # one log per process already uses every core
    plan, out_dir, config = job
    rows: list[dict] = []
    path = out_dir / _file_name(plan)

    def images():
        """(camera, timestamp_ms, rgb) in recording order; collects the truth as it goes."""
        for upper, lower in simulate_sequence(plan.seed, plan.environment, config.frames_per_log):
            lower_ms = upper.timestamp_ms + LOWER_DELAY_MS
            for number, frame, stamp in ((2 * upper.index, upper, upper.timestamp_ms), (2 * upper.index + 1, lower, lower_ms)):
                rows.extend(_truth_rows(plan, frame, number, stamp))
                yield frame.camera, stamp, frame.rgb

    if plan.format == "bhuman":
        settings = bhuman.Settings(head_name=f"Nao{plan.index:02d}", body_name=f"Nao{plan.index:02d}",
                                   player_number=plan.index % 5 + 1, scenario=plan.environment)
        bhuman.write_log(path, _bhuman_frames(images(), config.jpeg_quality), settings=settings)
    else:
        from pipeline.logs.mcap import McapImage, write_mcap

        write_mcap(path, (McapImage(camera=c, timestamp_ns=ms * 1_000_000, rgb=rgb, format="jpeg", quality=config.jpeg_quality)
                          for c, ms, rgb in images()),
                   schema=config.mcap_schema, metadata={"condition": plan.environment, "robot": f"Nao{plan.index:02d}"})
    return rows


def _bhuman_frames(images, quality: int):
    """Thread frames as a robot logs them: camera frames interleaved with Motion frames."""
    motion_payload = bytes(96)  # stands in for JointSensorData; readers must skip it
    for camera, stamp, rgb in images:
        h, w = rgb.shape[:2]
        yield bhuman.ThreadFrame("Upper" if camera == "upper" else "Lower", [
            ("idCameraInfo", bhuman.camera_info_payload(camera, w, h)),
            ("idJPEGImage", bhuman.jpeg_image_payload(rgb, stamp, quality)),
        ])
        for _ in range(MOTION_FRAMES_PER_CAMERA_FRAME // 2 + (camera == "upper")):
            yield bhuman.ThreadFrame("Motion", [("idJointSensorData", motion_payload)])


def _truth_rows(plan: LogPlan, frame, number: int, stamp_ms: int) -> list[dict]:
    nan = float("nan")
    return [
        {
            "frame_id": schema.frame_id(plan.name, frame.camera, number), "source": plan.name,
            "camera": frame.camera, "timestamp_ns": stamp_ms * 1_000_000, "frame_number": number,
            "condition": plan.environment, "cls": o.cls, "x1": o.x1, "y1": o.y1, "x2": o.x2, "y2": o.y2,
            "cx": o.cx if o.cls == "ball" else nan, "cy": o.cy if o.cls == "ball" else nan,
            "r": o.r if o.cls == "ball" else nan, "visible_fraction": o.visible_fraction,
            "cut_by_border": o.cut_by_border, "occluded": o.occluded,
        }
        for o in frame.objects
    ]
