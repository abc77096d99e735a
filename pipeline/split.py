"""Stage ``split``: labelled patches into train / val / test, grouped so no recording leaks.

Neighbouring frames of one log look alike; if they landed in two splits the test score would
measure memory, not generalisation. So whole groups (a log, an image sequence) go to one split,
and groups are dealt out per condition so that every split sees every lighting condition with
the ball / no-ball ratio of the whole. The manifest (patch id -> split) is the versioned
artefact teammates share through the DVC remote.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
import pandas as pd

from pipeline import schema, store
from pipeline.errors import InputError, PipelineError
from pipeline.limits import setting
from pipeline.patchset import PatchesConfig, cut_patches, read_patches

SPLITS = schema.SPLITS
UNLABELLED = schema.UNLABELLED
GROUPINGS = ("source", "sequence", "frame")


@dataclass
class SplitConfig:
    """``split`` section of params.yaml."""

    fractions: dict[str, float] = field(default_factory=lambda: {"train": 0.7, "val": 0.15, "test": 0.15})
    # source: a log / video / folder; sequence: image-name prefix; frame: none
    group_by: str = setting("source", choices=GROUPINGS)
    seed: int = 0

    def validate(self) -> list[str]:
        if set(self.fractions) != set(SPLITS):
            return [f"fractions: needs exactly {list(SPLITS)}, got {list(self.fractions)}"]
        if any(v <= 0 for v in self.fractions.values()) or abs(sum(self.fractions.values()) - 1) > 1e-6:
            return [f"fractions: must be positive and sum to 1, got {self.fractions}"]
        return []


_TRAILING_NUMBER = re.compile(r"[-_ .]*\d+$")


def group_keys(index: pd.DataFrame, group_by: str) -> pd.Series:
    """The leak-free unit of each frame. ``sequence``: an image folder's file name without its
    trailing frame number (``eliza_ball_line_0042`` -> ``eliza_ball_line``), a log's source."""
    if group_by == "frame":
        return index["frame_id"].copy()
    if group_by == "source":
        return index["source"].copy()
    names = index["original_name"].where(index["original_name"].notna(), None)
    keys = [src if not isinstance(name, str) or not name else
            f"{src}/{_TRAILING_NUMBER.sub('', PurePosixPath(name).stem) or PurePosixPath(name).stem}"
            for src, name in zip(index["source"], names)]
    return pd.Series(keys, index=index.index)


def assign(groups: pd.DataFrame, fractions: dict[str, float], seed: int) -> dict[str, str]:
    """Group -> split. ``groups`` has columns group, condition, positives, negatives.

    Per condition, groups in a seeded random order (largest first): each split first gets one
    group, then every group goes to the split furthest below its target share, positives and
    negatives weighed alike. Equal logs of a condition: 3 -> 1/1/1, 6 -> 4/1/1, 10 -> 7/2/1."""
    rng = np.random.default_rng(seed)
    out: dict[str, str] = {}
    for _, stratum in groups.groupby("condition", sort=True):
        stratum = stratum.iloc[rng.permutation(len(stratum))]
        stratum = stratum.assign(size=stratum["positives"] + stratum["negatives"]).sort_values(
            "size", ascending=False, kind="stable")
        totals = np.maximum(np.array([stratum["positives"].sum(), stratum["negatives"].sum()], float), 1)
        have = {s: np.zeros(2) for s in SPLITS}
        empty = list(SPLITS)
        for row in stratum.itertuples():
            candidates = empty or list(SPLITS)
            best = max(candidates, key=lambda s: (float(np.mean(fractions[s] - have[s] / totals)), fractions[s]))
            out[row.group] = best
            have[best] += (row.positives, row.negatives)
            if best in empty:
                empty.remove(best)
    return out


@dataclass
class SplitResult:
    manifest: pd.DataFrame
    summary: dict

    def text(self) -> str:
        parts = [f"{s} {v['patches']} ({v['positives']} ball, {v['groups']} groups)"
                 for s, v in self.summary["splits"].items()]
        return f"split by {self.summary['group_by']}: " + ", ".join(parts)


def split_patches(patches: pd.DataFrame, index: pd.DataFrame, config: SplitConfig,
                  unreviewed: set[str] | frozenset[str] = frozenset()) -> SplitResult:
    """The manifest (one row per patch: patch id, frame id, group, condition, label, split) and a summary.

    The groups of reviewed frames are dealt out to train / val / test. Patches of ``unreviewed``
    frames (pseudo-labels only) form the ``unlabelled`` pool where their group is train or holds
    no reviewed frame, and are left out where it is val or test (pretraining never sees the
    images of a recording it is tested on)."""
    keys = dict(zip(index["frame_id"], group_keys(index, config.group_by)))
    all_meta = patches[["patch_id", "frame_id", "condition", "label"]].copy()
    all_meta["condition"] = all_meta["condition"].fillna("unknown")
    all_meta["group"] = all_meta["frame_id"].map(keys)
    pooled = all_meta["frame_id"].isin(unreviewed).to_numpy()
    meta = all_meta[~pooled].copy()
    if meta.empty:
        raise PipelineError("split: no patches of reviewed frames; the refined set must review some frames")
    conditions = meta.groupby("group")["condition"].agg(lambda c: c.value_counts().index[0])
    counts = meta.groupby("group")["label"].agg(positives="sum", count="size")
    groups = pd.DataFrame({"group": counts.index, "condition": conditions.loc[counts.index].to_numpy(),
                           "positives": counts["positives"].to_numpy(),
                           "negatives": (counts["count"] - counts["positives"]).to_numpy()})
    if len(groups) < len(SPLITS):
        raise PipelineError(f"split: only {len(groups)} groups by {config.group_by!r} ({list(groups['group'])}); "
                            "three splits need at least three. Use split.group_by sequence (image folders) or frame "
                            "(independent stills), or give more logs")
    split_of = assign(groups, config.fractions, config.seed)
    meta["split"] = meta["group"].map(split_of)
    pool = all_meta[pooled].copy()
    pool["split"] = pool["group"].map(split_of).fillna(UNLABELLED).replace("train", UNLABELLED)
    left_out = pool[pool["split"] != UNLABELLED]
    manifest = pd.concat([meta, pool[pool["split"] == UNLABELLED]])[
        ["patch_id", "frame_id", "group", "condition", "label", "split"]].sort_values(
        "patch_id", kind="stable").reset_index(drop=True)
    summary = {"group_by": config.group_by, "seed": config.seed, "fractions": config.fractions, "splits": {}}
    for s in SPLITS:
        part = manifest[manifest["split"] == s]
        if part.empty or part["label"].nunique() < 2:
            raise PipelineError(f"split: the {s} split would hold {len(part)} patches without both ball and no-ball; "
                                f"there are too few groups ({len(groups)}) for fractions {config.fractions}")
    for s in (*SPLITS, UNLABELLED):
        part = manifest[manifest["split"] == s]
        if part.empty:
            continue
        summary["splits"][s] = {
            "patches": len(part), "positives": int(part["label"].sum()), "groups": int(part["group"].nunique()),
            "frames": int(part["frame_id"].nunique()), "share": round(len(part) / len(manifest), 4),
            "per_condition": {c: int(n) for c, n in part["condition"].value_counts().sort_index().items()}}
    if len(left_out):
        summary["unreviewed_left_out"] = {"patches": len(left_out), "frames": int(left_out["frame_id"].nunique())}
    return SplitResult(manifest, summary)


def split(frames_dir: Path, labels_dir: Path, out: Path, patches_config: PatchesConfig,
          config: SplitConfig, progress: bool = True) -> SplitResult:
    """Cut patches from the final labels (the frames they cover only), split them, and write
    ``out/{patches.parquet, manifest.csv, summary.json, contact_sheet.png}`` atomically."""
    labels_dir = Path(labels_dir)
    covered = store.read_table(labels_dir / "frames.parquet", schema.LABELLED_FRAMES)
    if covered.empty:
        raise InputError(labels_dir / "frames.parquet", "no labelled frames: the refined set reviewed none")
    index = store.FramesStore(frames_dir).index
    stale = sorted(set(covered["frame_id"]) - set(index["frame_id"]))
    if stale:
        raise InputError(labels_dir / "frames.parquet", f"{len(stale)} frames are not in the frames store "
                                                        f"{frames_dir}, e.g. {stale[:3]}: labels of another store?")
    origins = dict(zip(covered["frame_id"], covered["status"].map({"reviewed": "refined", "unreviewed": "pseudo"})))
    unreviewed = frozenset(covered.loc[covered["status"] == "unreviewed", "frame_id"])
    with store.atomic_dir(out) as tmp:
        cut_patches(frames_dir, labels_dir / "labels.parquet", tmp, patches_config, progress, frame_origins=origins)
        patches = read_patches(tmp)
        result = split_patches(patches, index, config, unreviewed)
        if len(result.manifest) < len(patches):  # unreviewed frames of val / test recordings
            kept = patches[patches["patch_id"].isin(result.manifest["patch_id"])]
            store.write_table(tmp / "patches.parquet", kept.reset_index(drop=True), schema.PATCHES)
        result.manifest.to_csv(tmp / "manifest.csv", index=False)
        store.write_json(tmp / "summary.json", result.summary)
    return result
