"""Checkpoint files: the models package builds a checkpoint's dict (pure PyTorch, no files), and
this writes it, atomically, with the store's writer."""

from __future__ import annotations

from pathlib import Path

import torch

from pipeline.models.checkpoint import checkpoint_dict
from pipeline.store import atomic_file


def save_checkpoint(path: str | Path, **checkpoint) -> None:
    """Write a checkpoint (the keyword arguments of :func:`pipeline.models.checkpoint.checkpoint_dict`)
    atomically: a crash leaves the old file or none, never half a file."""
    data = checkpoint_dict(**checkpoint)
    with atomic_file(path) as f:
        torch.save(data, f)
