"""Command ``import-spqr``: a model in SPQR's three-file layout (their published one, or ours from
``export``) as an initialisation checkpoint, so that ``finetune.inits`` can start from it."""

from __future__ import annotations

from pathlib import Path

from pipeline.checkpoints import save_checkpoint
from pipeline.labelers.base import file_hash
from pipeline.models import BallDetector, split_state
from pipeline.targets import read_spqr_folder

KIND = "spqr"


def import_spqr(folder: str | Path, out: str | Path) -> BallDetector:
    """The model of ``folder`` (checked against its files in ONNX Runtime) written to ``out`` as a
    checkpoint of kind ``spqr``: the detector with both heads, and the files' hash."""
    detector = read_spqr_folder(folder)
    extractor, heads = split_state(detector)
    save_checkpoint(out, kind=KIND, extractor_state=extractor, heads_state=heads, config=detector.config,
                    extra={"source": str(folder), "source_hash": file_hash(Path(folder))})
    return detector
