"""Ball / no-ball training patches cut from frames and any labels table: the patches stage, the
split stage and evaluate's labelled image sets all cut them here, and read them back.

Positives are square crops around each labelled ball, ``positives_per_ball`` of them, each
scaled so the ball takes a jittered share of the patch and placed off-centre by a jittered
offset; the ball's (x, y, r) is stored as fractions of the patch side. Negatives mix random
locations with hard ones: the feet of labelled robots first (where balls are played and
robots' white and black parts look most like one), then high-contrast blobs (line crossings,
the penalty spot, posts), the things a ball detector confuses with a ball. No negative covers
a labelled ball beyond ``max_overlap``.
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
from pipeline.limits import setting
from pipeline.windows import BALL_SHARE, CENTRE_MARGIN, ball_window, crop, hard_candidates, window_inside


@dataclass
class PatchesConfig:
    """``patches`` section of params.yaml."""

    size: int = setting(32, ge=8, le=256)  # patch side in pixels (the model's input)
    ball_share: float = setting(BALL_SHARE, gt=0, le=1)  # ball diameter / patch side, on average (side 1.6 diameters)
    share_jitter: float = setting(0.3, ge=0, lt=1)  # relative spread of that share (uniform, +-)
    # ball centre shift from the patch centre, fraction of the side (+-)
    offset_jitter: float = setting(0.2, ge=0, le=0.5)
    # jittered windows per labelled ball (labels are scarce, crops are free)
    positives_per_ball: int = setting(4, ge=1, le=32)
    # Share of those windows with the ball's centre near an edge (EDGE_BAND of the side from it),
    # as a ball cut by the frame border sits in the window detect gives it (moved inside the frame).
    edge_share: float = setting(0.0, ge=0, le=1)
    negatives_per_frame: int = setting(8, ge=0)
    hard_fraction: float = setting(0.5, ge=0, le=1)  # share of negatives taken at robots' feet and ball-like blobs
    max_overlap: float = setting(0.05, ge=0, lt=1)  # a negative may cover at most this share of a labelled ball's box
    min_ball_radius: float = 2.0  # smaller labelled balls are too small to learn from
    seed: int = 0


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


EDGE_BAND = (CENTRE_MARGIN, 0.3)  # patches.edge_share: the ball centre this far from the window's edge


def ball_overlap(x0: float, y0: float, side: float, boxes: list[tuple[float, float, float, float, float]]) -> float:
    """Largest share of a ball box (x1, y1, x2, y2, area) covered by the window. Plain floats:
    a frame holds a handful of balls, and numpy's per-call cost would dominate."""
    x1w, y1w = x0 + side, y0 + side
    worst = 0.0
    for x1, y1, x2, y2, area in boxes:
        ix = min(x1w, x2) - max(x0, x1)
        iy = min(y1w, y2) - max(y0, y1)
        if ix > 0 and iy > 0:
            worst = max(worst, ix * iy / area)
    return worst


BALL_COLUMNS = ["x1", "y1", "x2", "y2", "cx", "cy", "r"]


def frame_balls(labels: pd.DataFrame) -> dict[str, tuple[np.ndarray, list[str]]]:
    """Per frame id: its ball rows as an (N, 7) array (x1 y1 x2 y2 cx cy r) and their origins.
    Done once per table, so the per-frame work touches no DataFrame (nor does this: one stable
    sort by frame and slices of one array, not a pandas group per frame)."""
    balls = labels.loc[(labels["cls"] == "ball").to_numpy(bool), ["frame_id", "origin", *BALL_COLUMNS]]
    codes, ids = pd.factorize(balls["frame_id"], sort=False)  # frames in order of first appearance
    order = np.argsort(codes, kind="stable")  # a frame's rows keep their order in the table
    values = balls[BALL_COLUMNS].to_numpy(np.float64)[order]
    origins = balls["origin"].to_numpy(object)[order].tolist()
    ends = np.cumsum(np.bincount(codes, minlength=len(ids))).tolist()
    return {str(frame_id): (values[start:end], origins[start:end])
            for frame_id, start, end in zip(ids, [0, *ends[:-1]], ends)}


def frame_robots(labels: pd.DataFrame) -> dict[str, np.ndarray]:
    """Per frame id: its robot boxes (N, 4: x1 y1 x2 y2), in table order."""
    robots = labels.loc[(labels["cls"] == "robot").to_numpy(bool), ["frame_id", "x1", "y1", "x2", "y2"]]
    return {str(k): g[["x1", "y1", "x2", "y2"]].to_numpy(np.float64)
            for k, g in robots.groupby("frame_id", sort=False)}


def feet_candidates(robots: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Blobs (N, 3: cx, cy, r) at the feet of robot boxes: the lower part of the box, off its axis
    by up to 0.3 of its width, radius 0.1-0.25 of its width (a ball beside the robot's size)."""
    robots = np.asarray(robots, np.float64).reshape(-1, 4)
    width = robots[:, 2] - robots[:, 0]
    u = rng.uniform(size=(len(robots), 3))
    r = np.maximum(width * (0.1 + 0.15 * u[:, 0]), 3.0)
    cx = (robots[:, 0] + robots[:, 2]) / 2 + (u[:, 1] - 0.5) * 0.6 * width
    cy = robots[:, 3] - u[:, 2] * 2.5 * r
    return np.stack([cx, cy, r], 1)


def cut_frame(meta: dict, rgb: np.ndarray, balls: np.ndarray, origins: list[str], config: PatchesConfig,
              rng: np.random.Generator, origin: str = "pseudo", robots: np.ndarray | None = None) -> list[dict]:
    """All patches of one frame: positives for its ``balls`` (rows of :data:`BALL_COLUMNS`,
    with the labels' ``origins``), then negatives, which carry ``origin``; hard negatives at
    the feet of ``robots`` (boxes, N x 4) first."""
    height, width = rgb.shape[:2]
    balls = np.asarray(balls, np.float64).reshape(-1, 7)
    ball_boxes = [(x1, y1, x2, y2, (x2 - x1) * (y2 - y1)) for x1, y1, x2, y2 in balls[:, :4].tolist()]
    rows: list[dict] = []
    condition = meta.get("condition")
    base = {"frame_id": meta["frame_id"], "source": meta["source"], "camera": meta["camera"],
            "condition": None if condition is None or pd.isna(condition) else condition, "size": config.size}
    n_hard = int(round(config.negatives_per_frame * config.hard_fraction))
    # Before the crops (it uses no random numbers): it reads the whole frame, which then sits in
    # the cache for the crops instead of coming from memory twice.
    candidates = hard_candidates(rgb) if n_hard else np.zeros((0, 3))
    radii = []
    for i, (x1, y1, x2, y2, cx, cy, r) in enumerate(balls):
        if math.isnan(r):  # no circle in the labels: the one inscribed in the box
            cx, cy, r = (x1 + x2) / 2, (y1 + y2) / 2, ((x2 - x1) + (y2 - y1)) / 4
        if r < config.min_ball_radius:
            continue
        radii.append(r)
        for k in range(config.positives_per_ball):
            share = config.ball_share * (1 + rng.uniform(-config.share_jitter, config.share_jitter))
            side = 2 * r / share
            dx, dy = rng.uniform(-config.offset_jitter, config.offset_jitter, 2) * side
            if config.edge_share and rng.uniform() < config.edge_share:  # no draws when off: same patches
                edge, depth = rng.integers(4), rng.uniform(*EDGE_BAND)
                shift = (0.5 - depth) * side * (1 if edge % 2 == 0 else -1)  # left / top: window moves on
                dx, dy = (shift, dy) if edge < 2 else (dx, shift)
            x0, y0 = ball_window(cx, cy, side, width, height, (dx, dy))
            rows.append({**base, "patch_id": f"{meta['frame_id']}_positive_{i * config.positives_per_ball + k}",
                         "label": 1, "kind": "positive", "x": (cx - x0) / side, "y": (cy - y0) / side, "r": r / side,
                         "cut_by_border": bool(cx - r < 0 or cy - r < 0 or cx + r > width or cy + r > height),
                         "window_x": x0, "window_y": y0, "window_size": side, "origin": origins[i],
                         "pixels": crop(rgb, x0, y0, side, config.size).tobytes()})
    rng.shuffle(candidates)
    if n_hard and robots is not None and len(robots):
        candidates = np.concatenate([feet_candidates(robots, rng), candidates])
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
                r = float(radii[rng.integers(len(radii))]) if radii else float(rng.uniform(4, 30))  # = rng.choice
                cx, cy = rng.uniform(0, width), rng.uniform(0, height)
            share = config.ball_share * (1 + rng.uniform(-config.share_jitter, config.share_jitter))
            side = min(2 * r / share, float(min(width, height)))
            dx, dy = rng.uniform(-config.offset_jitter, config.offset_jitter, 2) * side
            x0, y0 = window_inside(cx + dx, cy + dy, side, width, height)
            if ball_overlap(x0, y0, side, ball_boxes) > config.max_overlap:
                continue
            rows.append({**base, "patch_id": f"{meta['frame_id']}_{kind}_{made[kind]}", "label": 0, "kind": kind,
                         "x": math.nan, "y": math.nan, "r": math.nan, "cut_by_border": False,
                         "window_x": x0, "window_y": y0, "window_size": side, "origin": origin,
                         "pixels": crop(rgb, x0, y0, side, config.size).tobytes()})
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


def cut_patches(frames_dir: Path, labels_path: Path, directory: Path, config: PatchesConfig,
                progress: bool = True, frame_origins: dict[str, str] | None = None) -> PatchesResult:
    """Patches into ``directory/patches.parquet`` (+ ``contact_sheet.png``); ``directory`` exists
    (the caller's temporary folder: whoever publishes it decides how).

    ``frame_origins``: cut only these frames (frame id -> origin of their labels, which their
    negatives carry), e.g. the frames people reviewed; None: every frame, origin from the table."""
    frames = store.FramesStore(frames_dir)
    if len(frames) == 0:
        raise InputError(frames_dir, "the frames store holds no frames")
    labels = store.read_table(labels_path, schema.LABELS)
    check_labels(labels, frames.index, Path(labels_path))
    by_frame = frame_balls(labels)
    robots = frame_robots(labels)
    no_balls = (np.zeros((0, 7)), [])
    default_origin = labels["origin"].iloc[0] if len(labels) else "pseudo"
    ids = None if frame_origins is None else [f for f in frames.index["frame_id"] if f in frame_origins]
    counts: dict[str, int] = {}
    directory = Path(directory)
    writer = pq.ParquetWriter(directory / "patches.parquet", schema.PATCHES, compression="zstd")
    sample: list[dict] = []
    try:
        for meta, rgb in tqdm(frames.frames(ids), total=len(frames) if ids is None else len(ids),
                              desc="patches", unit="frame", disable=None if progress else True):
            origin = default_origin if frame_origins is None else frame_origins[meta["frame_id"]]
            # One generator per frame, seeded by (seed, frame id): a frame's patches do not
            # depend on which other frames are in the store.
            seed = np.random.SeedSequence([config.seed, *meta["frame_id"].encode()])
            balls, origins = by_frame.get(meta["frame_id"], no_balls)
            rows = cut_frame(meta, rgb, balls, origins, config, np.random.default_rng(seed), origin,
                             robots.get(meta["frame_id"]))
            for row in rows:
                counts[row["kind"]] = counts.get(row["kind"], 0) + 1
            if rows:
                writer.write_table(pa.Table.from_pylist(rows, schema=schema.PATCHES))
                sample.extend(r for r in rows if len(sample) < 4000)
    finally:
        writer.close()
    contact_sheet(sample, directory / "contact_sheet.png", config.seed)
    return PatchesResult(counts, len(frames) if ids is None else len(ids))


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
        picked = ([mine[i] for i in sorted(rng.choice(len(mine), min(per_kind, len(mine)), replace=False))]
                  if mine else [])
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
    sheet = (np.concatenate([np.pad(l, ((2, 2), (0, 0), (0, 0))) for l in lines]) if lines
             else np.zeros((8, 8, 3), np.uint8))
    ok, buf = cv2.imencode(".png", cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    with store.atomic_file(path) as f:
        f.write(buf.tobytes())
