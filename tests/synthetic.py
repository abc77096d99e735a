"""Test data shared by the stage tests: a split stage's folder made from synthetic patches."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import schema, store


def synthetic_splits(out: Path, n: int = 64, size: int = 32, seed: int = 0) -> Path:
    """A split stage's folder: balls (a white disc with a dark spot on green) and no-balls (plain
    green, some with a white line), dealt into train / val / test, with both classes in each."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    rows = []
    for i in range(n):
        img = np.zeros((size, size, 3), np.float32) + np.array([40, 140, 50]) * rng.uniform(0.7, 1.3)
        label = i % 2
        x = y = r = np.nan
        if label:
            cx, cy, rr = *rng.uniform(10, 22, 2), rng.uniform(5, 9)
            d2 = (xx - cx) ** 2 + (yy - cy) ** 2
            img[d2 < rr ** 2] = 235
            img[d2 < (rr / 3) ** 2] = 20
            x, y, r = cx / size, cy / size, rr / size
        elif i % 4 == 0:
            col = int(rng.integers(4, size - 6))
            img[:, col:col + 3] = 230
        img += rng.normal(0, 6, img.shape)
        rows.append({"patch_id": f"p{i:04d}", "frame_id": f"f{i // 4:04d}", "source": f"s{i % 3}", "camera": "upper",
                     "condition": "indoor", "label": label, "kind": "positive" if label else "random",
                     "x": x, "y": y, "r": r, "cut_by_border": False, "window_x": 0.0, "window_y": 0.0,
                     "window_size": float(size), "origin": "pseudo", "size": size,
                     "pixels": np.clip(img, 0, 255).astype(np.uint8).tobytes(),
                     "split": ("train", "train", "train", "train", "val", "val", "test", "test")[(i // 2) % 8]})
    df = pd.DataFrame(rows)
    out.mkdir(parents=True, exist_ok=True)
    store.write_table(out / "patches.parquet", df, schema.PATCHES)
    df.assign(group=df["source"])[["patch_id", "frame_id", "group", "condition", "label", "split"]].to_csv(
        out / "manifest.csv", index=False)
    return out


def train_steps(task, images, labels, steps: int = 20, lr: float = 1e-3) -> tuple[list[float], dict]:
    """AdamW steps of ``task``'s model (on a fresh extractor, seed 0) on one fixed batch: the
    losses and the last metrics, for "a few steps reduce the loss" tests."""
    import torch

    from pipeline.models import FeatureExtractor

    torch.manual_seed(0)
    model = task.build(FeatureExtractor())
    targets = task.targets(images, labels)
    opt = torch.optim.AdamW(model.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        loss, metrics = task.loss(model(images), targets)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(metrics["loss"])
    return losses, metrics
