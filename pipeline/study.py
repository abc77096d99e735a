"""What the study's training and evaluation stages share about their data and runs: the split
stage's folder as patches in memory (:func:`load_splits`), the ``pretext`` section (the pretext
tasks and the detector config that pretraining and fine-tuning both build), the name of one
fine-tuned run, by which finetune writes a model and evaluate finds it, and the settings of the
deployed model's hard-negative rounds (which ``pipeline.hard_negatives`` mines for finetune).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import pandas as pd
from torch import nn

from pipeline import schema
from pipeline.errors import InputError, ParamsError
from pipeline.limits import setting
from pipeline.models import ModelConfig
from pipeline.patchset import read_patches
from pipeline.pretext import TASKS
from pipeline.training import PatchData

MANIFEST_COLUMNS = ("patch_id", "split")
# Frames nobody reviewed (``refine.keep_unreviewed``) are cut around their pseudo-labels into the
# unlabelled pool: the pretext tasks and MAML learn from it, fine-tuning beside the refined train
# split with ``finetune.pseudo_labels``; val and test never hold it.
LABEL_FREE_SPLITS = ("train", schema.UNLABELLED)


@dataclass
class PretextParams:
    """``pretext`` section of params.yaml."""

    tasks: list[str] = setting(factory=lambda: ["colorization", "edge", "triplet"], choices=TASKS)
    model: dict = field(default_factory=dict)  # ModelConfig overrides shared by all tasks, e.g. {norm: group}
    colorization: dict = field(default_factory=dict)  # task keyword arguments (+ optional train: overrides)
    edge: dict = field(default_factory=dict)
    triplet: dict = field(default_factory=lambda: {"embedding_dim": 64, "margin": 0.2})

    def validate(self) -> list[str]:
        known = {f.name for f in fields(ModelConfig)}
        return [f"model.{k}: unknown model setting (known: {sorted(known)})" for k in self.model if k not in known]

    def model_config(self) -> ModelConfig:
        """The detector's config from ``model`` (pretext tasks and fine-tuning share it)."""
        try:
            return ModelConfig(**self.model)
        except (TypeError, ValueError) as e:
            raise ParamsError(f"pretext.model: {e}") from None


def label_free_pool(data: PatchData) -> PatchData:
    """The patches the pretext tasks and MAML learn from: the train split and the unlabelled pool."""
    return data.subset(np.isin(data.splits, LABEL_FREE_SPLITS))


def load_splits(splits_dir: str | Path) -> PatchData:
    """All patches of a split folder with their split (train / val / test, or unlabelled) from its manifest."""
    splits_dir = Path(splits_dir)
    manifest_path = splits_dir / "manifest.csv"
    if not manifest_path.is_file():
        raise InputError(manifest_path, "no manifest; point --splits at the split stage's output folder")
    try:
        manifest = pd.read_csv(manifest_path, dtype={"patch_id": str, "split": str})
    except (ValueError, pd.errors.ParserError) as e:
        raise InputError(manifest_path, f"not a readable CSV ({e})") from None
    missing = [c for c in MANIFEST_COLUMNS if c not in manifest.columns]
    if missing:
        raise InputError(manifest_path, f"missing columns {missing}")
    patches = read_patches(splits_dir)
    split_of = dict(zip(manifest["patch_id"], manifest["split"]))
    splits = patches["patch_id"].map(split_of)
    if splits.isna().any():
        unknown = patches.loc[splits.isna(), "patch_id"].head(3).tolist()
        raise InputError(manifest_path, f"{int(splits.isna().sum())} patches have no split (e.g. {unknown})")
    return PatchData.from_table(patches, splits.to_numpy(), splits_dir / "patches.parquet")


def run_name(init: str, seed: int, fraction: float) -> str:
    """``<init>-<seed>-<fraction>``: the file stem of one fine-tuned model and its curves."""
    return f"{init}-{seed}-{fraction:g}"


@dataclass
class HardNegativesConfig:
    """``finetune.hard_negatives`` of params.yaml: the deployed model's mining rounds."""

    rounds: int = setting(0, ge=0)  # 0: none
    threshold: float = setting(0.3, gt=0, lt=1)  # detections at least this sure are mined
    per_frame: int = setting(4, ge=1)  # the strongest wrong detections kept per frame


#: (detector, round) -> the hard negatives it finds on the training frames
Miner = Callable[[nn.Module, int], PatchData]
