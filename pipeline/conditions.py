"""Meta-learning tasks from deployment conditions: each patch's condition, and the task list with its sizes.

Tasks are deployment conditions. The ``condition`` column of the patches (the simulator's
environment, a log's scenario) gives them when every patch carries one and there are at least
two; otherwise frames are clustered by colour: per frame the mean and standard deviation of
L*, a*, b* over the pixels of its patches (OpenCV's float Lab), standardised, then seeded
k-means (numpy, k-means++ starts, best of several) into ``n_conditions`` tasks named
``cluster_0..`` in order of mean lightness. Every patch of a frame joins its frame's task.

Stage ``maml`` meta-trains over these tasks; its settings ``maml.conditions`` and
``maml.n_conditions`` choose the source and k.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np
import pandas as pd

from pipeline.errors import PipelineError
from pipeline.training import PatchData

CONDITION_SOURCES = ("auto", "metadata", "kmeans")


def kmeans(points: np.ndarray, k: int, seed: int = 0, restarts: int = 10, iterations: int = 100
           ) -> tuple[np.ndarray, np.ndarray]:
    """(labels [N], centres [k, D]) of Lloyd's k-means with k-means++ starts; the best of
    ``restarts`` by inertia. Deterministic for a seed."""
    points = np.asarray(points, dtype=np.float64)
    n = len(points)
    if not 1 <= k <= n:
        raise PipelineError(f"k-means: cannot make {k} clusters of {n} frames (lower maml.n_conditions)")
    rng = np.random.default_rng(seed)
    best = (math.inf, None, None)
    for _ in range(restarts):
        centres = points[[rng.integers(n)]]
        for _ in range(1, k):  # k-means++: the next centre with probability ~ squared distance
            d2 = ((points[:, None] - centres[None]) ** 2).sum(-1).min(1)
            p = d2 / d2.sum() if d2.sum() > 0 else np.full(n, 1 / n)
            centres = np.vstack([centres, points[rng.choice(n, p=p)]])
        for _ in range(iterations):
            labels = ((points[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
            moved = np.array([points[labels == j].mean(0) if (labels == j).any() else centres[j] for j in range(k)])
            if np.allclose(moved, centres):
                break
            centres = moved
        labels = ((points[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
        inertia = float(((points - centres[labels]) ** 2).sum())
        if inertia < best[0] - 1e-12:
            best = (inertia, labels, centres)
    return best[1], best[2]


def frame_colour_stats(table: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """(frame ids [F], features [F, 6]): mean and std of L*, a*, b* over the pixels of each frame's patches."""
    import cv2

    size = int(table["size"].iloc[0])
    pixels = np.frombuffer(b"".join(table["pixels"].tolist()), np.uint8).reshape(len(table), size * size, 3)
    lab = cv2.cvtColor(pixels.astype(np.float32) / 255, cv2.COLOR_RGB2Lab)  # L 0..100, a/b about -127..127
    frames, inverse = np.unique(table["frame_id"].astype(str).to_numpy(), return_inverse=True)
    feats = np.zeros((len(frames), 6))
    for f in range(len(frames)):
        px = lab[inverse == f].reshape(-1, 3).astype(np.float64)
        feats[f] = np.concatenate([px.mean(0), px.std(0)])
    return frames, feats


def cluster_conditions(table: pd.DataFrame, k: int, seed: int = 0) -> np.ndarray:
    """Per patch of ``table``: ``cluster_j`` of its frame's colour statistics (j in order of mean L*)."""
    frames, feats = frame_colour_stats(table)
    std = feats.std(0)
    z = (feats - feats.mean(0)) / np.where(std > 0, std, 1)
    labels, centres = kmeans(z, k, seed)
    order = np.argsort(np.argsort(centres[:, 0], kind="stable"), kind="stable")  # rank by lightness
    name_of = dict(zip(frames, (f"cluster_{order[j]}" for j in labels)))
    return table["frame_id"].astype(str).map(name_of).to_numpy(str)


def assign_conditions(data: PatchData, source: str, n_conditions: int, seed: int,
                      table: Callable[[], pd.DataFrame] | pd.DataFrame | None = None) -> tuple[PatchData, str]:
    """(data with its task names in ``conditions``, "metadata" or "kmeans"). ``table``: the
    patches table (or a function reading it) the k-means fallback needs for frame ids; rows
    in the order of ``data``."""
    known = set(data.conditions.tolist()) - {"unknown"}
    has_metadata = len(known) >= 2 and not (data.conditions == "unknown").any()
    if source == "metadata" and not has_metadata:
        raise PipelineError(f"maml.conditions is metadata, but the patches carry {len(known)} condition(s) "
                            f"{sorted(known)}{' and some none' if (data.conditions == 'unknown').any() else ''}; "
                            "need >= 2 on every patch (or use conditions: kmeans / auto)")
    if source == "metadata" or (source == "auto" and has_metadata):
        return data, "metadata"
    if table is None:
        raise PipelineError("k-means conditions need the patches table (frame ids)")
    table = table() if callable(table) else table
    if len(table) != len(data):
        raise PipelineError(f"patches table has {len(table)} rows, data {len(data)}")
    conditions = cluster_conditions(table, n_conditions, seed)
    return replace(data, conditions=conditions), "kmeans"


@dataclass
class TaskInfo:
    """One task (condition) and its sizes, per split."""

    name: str
    patches: dict[str, int]  # split -> patches
    balls: dict[str, int]  # split -> ball patches
    role: str  # meta-train, or holdout

    def to_dict(self) -> dict:
        return asdict(self)


def task_table(data: PatchData, holdout: list[str] | tuple = ()) -> list[TaskInfo]:
    """Every condition of ``data`` with its patch and ball counts per split."""
    labels = data.labels_np
    out = []
    for name in sorted(set(data.conditions.tolist())):
        mine = data.conditions == name
        splits = sorted(set(data.splits[mine].tolist()))
        out.append(TaskInfo(name, {s: int((mine & (data.splits == s)).sum()) for s in splits},
                            {s: int((mine & (data.splits == s) & (labels == 1)).sum()) for s in splits},
                            "holdout" if name in holdout else "meta-train"))
    return out


def tasks_by_condition(data: PatchData) -> dict[str, PatchData]:
    return {name: data.subset(data.conditions == name) for name in sorted(set(data.conditions.tolist()))}
