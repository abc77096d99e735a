"""Meta-learning tasks from deployment conditions: k-means on frame colours, and metadata first."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.conditions import assign_conditions, cluster_conditions, kmeans, task_table
from pipeline.errors import PipelineError
from pipeline.training import PatchData


def _blob_table(frames_per_cluster=(6, 6, 6), patches_per_frame=3, seed=0) -> tuple[pd.DataFrame, np.ndarray]:
    """A patches table whose frames come from three colour casts; (table, planted cluster per patch)."""
    rng = np.random.default_rng(seed)
    casts = [(200, 60, 60), (60, 200, 60), (40, 40, 90)]
    rows, planted = [], []
    for c, n in enumerate(frames_per_cluster):
        for f in range(n):
            for p in range(patches_per_frame):
                pixels = np.clip(rng.normal(casts[c], 15, (8, 8, 3)), 0, 255).astype(np.uint8)
                rows.append({"patch_id": f"c{c}f{f}p{p}", "frame_id": f"c{c}f{f}", "source": "s", "camera": "upper",
                             "condition": None, "label": int(p == 0), "kind": "positive" if p == 0 else "random",
                             "x": 0.5 if p == 0 else np.nan, "y": 0.5 if p == 0 else np.nan,
                             "r": 0.2 if p == 0 else np.nan, "cut_by_border": False, "window_x": 0.0,
                             "window_y": 0.0, "window_size": 8.0, "origin": "refined", "size": 8,
                             "pixels": pixels.tobytes()})
                planted.append(c)
    return pd.DataFrame(rows), np.array(planted)


def test_kmeans_recovers_planted_clusters_deterministically():
    rng = np.random.default_rng(0)
    centres = np.array([[0, 0], [5, 5], [0, 6]])
    points = np.concatenate([rng.normal(c, 0.5, (30, 2)) for c in centres])
    truth = np.repeat([0, 1, 2], 30)
    labels, _ = kmeans(points, 3, seed=3)
    assert all(len(set(labels[truth == j])) == 1 for j in range(3)) and len(set(labels)) == 3
    assert np.array_equal(labels, kmeans(points, 3, seed=3)[0])

    table, planted = _blob_table()
    names = cluster_conditions(table, 3, seed=0)
    assert {frozenset(names[planted == j]) for j in range(3)} == {frozenset({f"cluster_{k}"}) for k in range(3)}
    # Named in order of lightness: the dark blue cast is cluster_0 whatever the seed.
    assert set(names[planted == 2]) == {"cluster_0"}
    assert np.array_equal(names, cluster_conditions(table, 3, seed=5))
    with pytest.raises(PipelineError, match="cannot make 30 clusters"):
        kmeans(points[:20], 30)


def test_tasks_from_metadata_or_the_kmeans_fallback():
    table, planted = _blob_table()
    data = PatchData.from_table(table, np.where(np.arange(len(table)) % 3 == 2, "val", "train"))
    assert (data.conditions == "unknown").all()
    clustered, source = assign_conditions(data, "auto", 3, 0, table=lambda: table)
    assert source == "kmeans" and len(set(clustered.conditions)) == 3
    with pytest.raises(PipelineError, match="carry 0 condition"):
        assign_conditions(data, "metadata", 3, 0)

    tagged = table.assign(condition=np.array(["indoor", "dusk", "outdoor_sun"])[planted])
    data = PatchData.from_table(tagged, np.where(np.arange(len(table)) % 3 == 2, "val", "train"))
    same, source = assign_conditions(data, "auto", 3, 0, table=None)
    assert source == "metadata" and same is data
    tasks = {t.name: t for t in task_table(same, holdout=["dusk"])}
    assert sorted(tasks) == ["dusk", "indoor", "outdoor_sun"]
    assert tasks["indoor"].patches == {"train": 12, "val": 6} and tasks["indoor"].balls == {"train": 6, "val": 0}
    assert tasks["dusk"].role == "holdout" and tasks["indoor"].role == "meta-train"
