"""Stage ``patches``: ball / no-ball training patches cut from frames and any labels table.

Positives are square crops around each labelled ball, scaled so the ball takes a jittered
share of the patch and placed off-centre by a jittered offset; the ball's (x, y, r) is stored
as fractions of the patch side. Negatives mix random locations with hard ones: high-contrast
blobs (line crossings, the penalty spot, robot feet, posts), the things a ball detector
confuses with a ball. No negative covers a labelled ball beyond ``max_overlap``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from pipeline import schema, store
from pipeline.errors import InputError


@dataclass
class PatchesConfig:
    """``patches`` section of params.yaml."""

    size: int = 32  # patch side in pixels (the model's input)
    ball_share: float = 0.5  # ball diameter / patch side, on average
    share_jitter: float = 0.3  # relative spread of that share (uniform, +-)
    offset_jitter: float = 0.2  # ball centre shift from the patch centre, fraction of the side (+-)
    negatives_per_frame: int = 4
    hard_fraction: float = 0.5  # share of negatives taken at ball-like blobs
    max_overlap: float = 0.05  # a negative may cover at most this share of a labelled ball's box
    min_ball_radius: float = 2.0  # smaller labelled balls are too small to learn from
    seed: int = 0

    def validate(self) -> list[str]:
        problems = []
        if not 8 <= self.size <= 256:
            problems.append(f"size: must be in 8..256, got {self.size}")
        if not 0 < self.ball_share <= 1:
            problems.append(f"ball_share: must be in (0, 1], got {self.ball_share}")
        if not 0 <= self.share_jitter < 1:
            problems.append(f"share_jitter: must be in [0, 1), got {self.share_jitter}")
        if not 0 <= self.offset_jitter <= 0.5:
            problems.append(f"offset_jitter: must be in [0, 0.5], got {self.offset_jitter}")
        if self.negatives_per_frame < 0:
            problems.append(f"negatives_per_frame: must be >= 0, got {self.negatives_per_frame}")
        if not 0 <= self.hard_fraction <= 1:
            problems.append(f"hard_fraction: must be in 0..1, got {self.hard_fraction}")
        if not 0 <= self.max_overlap < 1:
            problems.append(f"max_overlap: must be in [0, 1), got {self.max_overlap}")
        return problems


def check_labels(labels: pd.DataFrame, index: pd.DataFrame, path: Path) -> None:
    """Every row must name a known frame and a box of positive size inside its image."""
    sizes = index.set_index("frame_id")[["width", "height"]]
    unknown = labels.loc[~labels["frame_id"].isin(sizes.index)]
    if len(unknown):
        row = unknown.index[0]
        raise InputError(path, f"row {row}: frame id {unknown.iloc[0]['frame_id']!r} is not in the frames store "
                               f"({len(unknown)} rows like it); were the labels made from another store?")
    w = sizes.loc[labels["frame_id"], "width"].to_numpy()
    h = sizes.loc[labels["frame_id"], "height"].to_numpy()
    x1, y1, x2, y2 = (labels[c].to_numpy(np.float64) for c in ("x1", "y1", "x2", "y2"))
    bad = ~((x2 > x1) & (y2 > y1))
    if bad.any():
        raise InputError(path, f"row {labels.index[np.argmax(bad)]}: box has non-positive size")
    tol = 1.0
    bad = (x1 < -tol) | (y1 < -tol) | (x2 > w + tol) | (y2 > h + tol)
    if bad.any():
        i = int(np.argmax(bad))
        raise InputError(path, f"row {labels.index[i]}: box ({x1[i]:.1f}, {y1[i]:.1f}, {x2[i]:.1f}, {y2[i]:.1f}) "
                               f"lies outside its {w[i]}x{h[i]} image")


def _crop(rgb: np.ndarray, x0: float, y0: float, side: float, size: int) -> np.ndarray:
    """The square window (x0, y0, side) of the frame resampled to size x size (borders replicated)."""
    scale = size / side
    if scale < 1:  # INTER_AREA is not supported by warpAffine: resize the bounding crop instead
        ix0, iy0 = int(math.floor(x0)), int(math.floor(y0))
        ix1, iy1 = int(math.ceil(x0 + side)), int(math.ceil(y0 + side))
        pad = max(0, -ix0, -iy0, ix1 - rgb.shape[1], iy1 - rgb.shape[0])
        src = cv2.copyMakeBorder(rgb, pad, pad, pad, pad, cv2.BORDER_REPLICATE) if pad else rgb
        piece = src[iy0 + pad: iy1 + pad, ix0 + pad: ix1 + pad]
        return cv2.resize(piece, (size, size), interpolation=cv2.INTER_AREA)
    m = np.array([[scale, 0, -x0 * scale], [0, scale, -y0 * scale]], np.float64)
    return cv2.warpAffine(rgb, m, (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _window_inside(cx: float, cy: float, side: float, width: int, height: int) -> tuple[float, float]:
    """Top-left of a window of ``side`` centred at (cx, cy), moved to lie inside the frame if it fits."""
    x0 = min(max(cx - side / 2, 0.0), max(width - side, 0.0))
    y0 = min(max(cy - side / 2, 0.0), max(height - side, 0.0))
    return x0, y0


def _overlap(x0: float, y0: float, side: float, balls: np.ndarray) -> float:
    """Largest share of a ball box (x1, y1, x2, y2 rows) covered by the window."""
    if len(balls) == 0:
        return 0.0
    ix = np.clip(np.minimum(x0 + side, balls[:, 2]) - np.maximum(x0, balls[:, 0]), 0, None)
    iy = np.clip(np.minimum(y0 + side, balls[:, 3]) - np.maximum(y0, balls[:, 1]), 0, None)
    area = (balls[:, 2] - balls[:, 0]) * (balls[:, 3] - balls[:, 1])
    return float((ix * iy / area).max())


def hard_candidates(rgb: np.ndarray, limit: int = 40) -> np.ndarray:
    """Centres and radii (N, 3) of ball-like blobs: scale-normalised Laplacian extrema of the
    grey image at three scales (line crossings, spots, feet, posts all respond). Works on a
    quarter-size image: the blobs of interest are 5-60 px, and this runs once per frame."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    factor = 4 if min(grey.shape) >= 240 else 2
    small = cv2.resize(grey, (grey.shape[1] // factor, grey.shape[0] // factor),
                       interpolation=cv2.INTER_AREA).astype(np.float32)
    found = []
    kernel = np.ones((5, 5), np.uint8)
    for sigma in (1.0, 2.0, 4.0):
        blur = cv2.GaussianBlur(small, (0, 0), sigma)
        log = np.abs(cv2.Laplacian(blur, cv2.CV_32F)) * (sigma * sigma)
        flat = log.ravel()
        floor = np.partition(flat, int(0.99 * (flat.size - 1)))[int(0.99 * (flat.size - 1))]
        ys, xs = np.nonzero((log == cv2.dilate(log, kernel)) & (log > floor))
        radius = factor * sigma * math.sqrt(2)
        found.extend((float(log[y, x]), factor * (x + 0.5), factor * (y + 0.5), radius) for x, y in zip(xs, ys))
    found.sort(reverse=True)
    return np.array([f[1:] for f in found[:limit]], np.float64).reshape(-1, 3)


BALL_COLUMNS = ["x1", "y1", "x2", "y2", "cx", "cy", "r"]


def frame_balls(labels: pd.DataFrame) -> dict[str, tuple[np.ndarray, list[str]]]:
    """Per frame id: its ball rows as an (N, 7) array (x1 y1 x2 y2 cx cy r) and their origins.
    Done once per table, so the per-frame work touches no DataFrame."""
    balls = labels[labels["cls"] == "ball"]
    return {frame_id: (group[BALL_COLUMNS].to_numpy(np.float64), group["origin"].tolist())
            for frame_id, group in balls.groupby("frame_id", sort=False)}


def cut_frame(meta: dict, rgb: np.ndarray, balls: np.ndarray, origins: list[str], config: PatchesConfig,
              rng: np.random.Generator, origin: str = "pseudo") -> list[dict]:
    """All patches of one frame: positives for its ``balls`` (rows of :data:`BALL_COLUMNS`,
    with the labels' ``origins``), then negatives, which carry ``origin``."""
    height, width = rgb.shape[:2]
    balls = np.asarray(balls, np.float64).reshape(-1, 7)
    ball_boxes = balls[:, :4]
    rows: list[dict] = []
    condition = meta.get("condition")
    base = {"frame_id": meta["frame_id"], "source": meta["source"], "camera": meta["camera"],
            "condition": None if condition is None or pd.isna(condition) else condition, "size": config.size}
    radii = []
    for i, (x1, y1, x2, y2, cx, cy, r) in enumerate(balls):
        if math.isnan(r):  # no circle in the labels: the one inscribed in the box
            cx, cy, r = (x1 + x2) / 2, (y1 + y2) / 2, ((x2 - x1) + (y2 - y1)) / 4
        if r < config.min_ball_radius:
            continue
        share = config.ball_share * (1 + rng.uniform(-config.share_jitter, config.share_jitter))
        side = 2 * r / share
        dx, dy = rng.uniform(-config.offset_jitter, config.offset_jitter, 2) * side
        x0, y0 = _window_inside(cx + dx, cy + dy, side, width, height)
        radii.append(r)
        rows.append({**base, "patch_id": f"{meta['frame_id']}_positive_{i}", "label": 1, "kind": "positive",
                     "x": (cx - x0) / side, "y": (cy - y0) / side, "r": r / side,
                     "cut_by_border": bool(cx - r < 0 or cy - r < 0 or cx + r > width or cy + r > height),
                     "window_x": x0, "window_y": y0, "window_size": side, "origin": origins[i],
                     "pixels": _crop(rgb, x0, y0, side, config.size).tobytes()})
    n_hard = int(round(config.negatives_per_frame * config.hard_fraction))
    candidates = hard_candidates(rgb) if n_hard else np.zeros((0, 3))
    rng.shuffle(candidates)
    made = {"hard": 0, "random": 0}
    want = {"hard": n_hard, "random": config.negatives_per_frame - n_hard}
    for kind in ("hard", "random"):
        tries = 0
        while made[kind] < want[kind] and tries < 20 * max(1, want[kind]):
            tries += 1
            if kind == "hard":
                if tries > len(candidates):
                    break
                cx, cy, r = candidates[tries - 1]
                r = max(r, 3.0)
            else:
                r = float(rng.choice(radii)) if radii else float(rng.uniform(4, 30))
                cx, cy = rng.uniform(0, width), rng.uniform(0, height)
            share = config.ball_share * (1 + rng.uniform(-config.share_jitter, config.share_jitter))
            side = min(2 * r / share, float(min(width, height)))
            dx, dy = rng.uniform(-config.offset_jitter, config.offset_jitter, 2) * side
            x0, y0 = _window_inside(cx + dx, cy + dy, side, width, height)
            if _overlap(x0, y0, side, ball_boxes) > config.max_overlap:
                continue
            rows.append({**base, "patch_id": f"{meta['frame_id']}_{kind}_{made[kind]}", "label": 0, "kind": kind,
                         "x": math.nan, "y": math.nan, "r": math.nan, "cut_by_border": False,
                         "window_x": x0, "window_y": y0, "window_size": side, "origin": origin,
                         "pixels": _crop(rgb, x0, y0, side, config.size).tobytes()})
            made[kind] += 1
        if kind == "hard":  # too few ball-like blobs in this frame: random ones make up the count
            want["random"] += want["hard"] - made["hard"]
    return rows


@dataclass
class PatchesResult:
    counts: dict[str, int]
    frames: int

    def summary(self) -> str:
        parts = ", ".join(f"{n} {k}" for k, n in sorted(self.counts.items()))
        return f"patches: {sum(self.counts.values())} patches ({parts}) from {self.frames} frames"


def cut_patches(frames_dir: Path, labels_path: Path, out: Path, config: PatchesConfig,
                progress: bool = True) -> PatchesResult:
    """Patches of every frame into ``out/patches.parquet`` (+ ``contact_sheet.png``), atomically."""
    frames = store.FramesStore(frames_dir)
    if len(frames) == 0:
        raise InputError(frames_dir, "the frames store holds no frames")
    labels = store.read_table(labels_path, schema.LABELS)
    check_labels(labels, frames.index, Path(labels_path))
    by_frame = frame_balls(labels)
    no_balls = (np.zeros((0, 7)), [])
    origin = labels["origin"].iloc[0] if len(labels) else "pseudo"
    counts: dict[str, int] = {}
    with store.atomic_dir(out) as tmp:
        writer = pq.ParquetWriter(tmp / "patches.parquet", schema.PATCHES, compression="zstd")
        sample: list[dict] = []
        try:
            for meta, rgb in tqdm(frames.frames(), total=len(frames), desc="patches", unit="frame",
                                  disable=None if progress else True):
                # One generator per frame, seeded by (seed, frame id): a frame's patches do not
                # depend on which other frames are in the store.
                seed = np.random.SeedSequence([config.seed, *meta["frame_id"].encode()])
                balls, origins = by_frame.get(meta["frame_id"], no_balls)
                rows = cut_frame(meta, rgb, balls, origins, config, np.random.default_rng(seed), origin)
                for row in rows:
                    counts[row["kind"]] = counts.get(row["kind"], 0) + 1
                if rows:
                    writer.write_table(pa.Table.from_pylist(rows, schema=schema.PATCHES))
                    sample.extend(r for r in rows if len(sample) < 4000)
        finally:
            writer.close()
        contact_sheet(sample, tmp / "contact_sheet.png", config.seed)
    return PatchesResult(counts, len(frames))


def read_patches(directory: Path) -> pd.DataFrame:
    return store.read_table(Path(directory) / "patches.parquet", schema.PATCHES)


def patch_pixels(row) -> np.ndarray:
    return np.frombuffer(row["pixels"], np.uint8).reshape(row["size"], row["size"], 3)


def contact_sheet(rows: list[dict], path: Path, seed: int, per_kind: int = 24, zoom: int = 3) -> None:
    """A grid of random positives (circle drawn) and negatives for a person to check at a glance."""
    rng = np.random.default_rng(seed)
    lines = []
    for kind in ("positive", "hard", "random"):
        mine = [r for r in rows if r["kind"] == kind]
        picked = [mine[i] for i in sorted(rng.choice(len(mine), min(per_kind, len(mine)), replace=False))] if mine else []
        tiles = []
        for r in picked:
            tile = cv2.resize(patch_pixels(r), None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST)
            if r["label"] == 1:
                s = r["size"] * zoom
                cv2.circle(tile, (int(r["x"] * s), int(r["y"] * s)), max(1, int(r["r"] * s)), (255, 0, 0), 1)
            tiles.append(tile)
        if tiles:
            side = tiles[0].shape[0]
            row = np.zeros((side, per_kind * (side + 2), 3), np.uint8)
            for i, t in enumerate(tiles):
                row[:, i * (side + 2): i * (side + 2) + side] = t
            lines.append(row)
    sheet = np.concatenate([np.pad(l, ((2, 2), (0, 0), (0, 0))) for l in lines]) if lines else np.zeros((8, 8, 3), np.uint8)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    with store.atomic_file(path) as f:
        f.write(buf.tobytes())
