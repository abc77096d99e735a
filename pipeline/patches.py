"""Stage ``patches``: ball / no-ball training patches from every frame of the store and the
pseudo-labels, cut as :mod:`pipeline.patchset` cuts them (the split stage and evaluate's
labelled image sets cut theirs the same way), into a folder replaced atomically."""

from __future__ import annotations

from pathlib import Path

from pipeline import store
from pipeline.patchset import PatchesConfig, PatchesResult, cut_patches


def patches_stage(frames_dir: Path, labels_path: Path, out: Path, config: PatchesConfig,
                  progress: bool = True) -> PatchesResult:
    """``out/patches.parquet`` and ``out/contact_sheet.png``, ``out`` replaced atomically; the
    negatives carry the labels table's origin."""
    with store.atomic_dir(out) as tmp:
        return cut_patches(frames_dir, labels_path, tmp, config, progress)
