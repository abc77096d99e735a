"""The one checkpoint format of the project, and weight transfer into the detector.

A checkpoint is a ``torch.save`` dict readable with ``weights_only=True`` (tensors and plain
values only, nothing executed on load):

    format "ssl-ball-checkpoint", version, kind (pretext task name, "maml", "detector",
    "proposer", ...), config (ModelConfig.to_dict(); ProposerConfig's for kind "proposer"),
    extractor (state dict of the FeatureExtractor; of the whole BallProposer for a proposer),
    heads (state dict of everything else in the trained module, keys relative to it, or None),
    metrics (name -> float), extra (plain values: epoch, seed, params, ...).

Pretext heads (decoders, embedding layers) are stored too, so a run can be resumed or
inspected; transferring into the detector simply reports them as unexpected.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from pipeline.errors import InputError
from pipeline.models.detector import BallDetector, ModelConfig
from pipeline.models.proposer import BallProposer, ProposerConfig

FORMAT = "ssl-ball-checkpoint"
VERSION = 1
PROPOSER = "proposer"  # the kind of a proposer checkpoint

StateDict = dict[str, torch.Tensor]


@dataclass
class Checkpoint:
    kind: str
    config: ModelConfig | ProposerConfig
    extractor_state: StateDict
    heads_state: StateDict | None = None
    metrics: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    path: Path | None = None


def _portable(state: StateDict) -> StateDict:
    """Detached, CPU, contiguous copies: loadable anywhere, independent of the live model."""
    return {k: v.detach().to("cpu", copy=True).contiguous() for k, v in state.items()}


def split_state(module: nn.Module) -> tuple[StateDict, StateDict]:
    """(extractor state, state of everything else) of a module with an ``extractor`` attribute."""
    state = module.state_dict()
    extractor = {k.removeprefix("extractor."): v for k, v in state.items() if k.startswith("extractor.")}
    heads = {k: v for k, v in state.items() if not k.startswith("extractor.")}
    return extractor, heads


def checkpoint_dict(*, kind: str, extractor_state: StateDict, heads_state: StateDict | None = None,
                    config: ModelConfig | ProposerConfig, metrics: dict | None = None,
                    extra: dict | None = None) -> dict:
    """The checkpoint as the dict ``torch.save`` writes (``pipeline.checkpoints`` writes the file).

    ``extra`` must hold JSON types only: anything else would make ``weights_only`` loading fail.
    """
    json.dumps(extra or {})  # TypeError now rather than an unreadable checkpoint later
    return {
        "format": FORMAT,
        "version": VERSION,
        "kind": kind,
        "config": config.to_dict(),
        "extractor": _portable(extractor_state),
        "heads": None if heads_state is None else _portable(heads_state),
        "metrics": {k: float(v) for k, v in (metrics or {}).items()},
        "extra": dict(extra or {}),
    }


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint (on CPU); anything that is not one of ours raises InputError."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such checkpoint file")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises a zoo of types for foreign files
        raise InputError(path, f"not a checkpoint of this pipeline ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise InputError(path, f"not a checkpoint of this pipeline (no {FORMAT!r} format marker)")
    if data.get("version") != VERSION:
        raise InputError(path, f"checkpoint version {data.get('version')!r}; this code reads version {VERSION}")
    try:
        config = (ProposerConfig if data["kind"] == PROPOSER else ModelConfig).from_dict(data["config"])
        extractor = data["extractor"]
        heads = data["heads"]
        if not isinstance(extractor, dict) or not (heads is None or isinstance(heads, dict)):
            raise ValueError("extractor / heads are not state dicts")
        return Checkpoint(kind=str(data["kind"]), config=config, extractor_state=extractor, heads_state=heads,
                          metrics=dict(data["metrics"]), extra=dict(data["extra"]), path=path)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"malformed checkpoint: {e}") from None


def load_proposer(path: str | Path) -> tuple[BallProposer, Checkpoint]:
    """The proposer of a proposer checkpoint, in eval mode, and the checkpoint."""
    checkpoint = load_checkpoint(path)
    if checkpoint.kind != PROPOSER:
        raise InputError(checkpoint.path, f"a {checkpoint.kind!r} checkpoint, not a proposer's "
                                          "(the proposer stage writes models/proposer.pt)")
    proposer = BallProposer(checkpoint.config)
    try:
        proposer.load_state_dict(checkpoint.extractor_state)
    except RuntimeError as e:
        raise InputError(checkpoint.path, f"its weights do not fit its proposer config: {e}") from None
    return proposer.eval(), checkpoint


@dataclass
class TransferReport:
    """What ``load_into_detector`` copied, by detector state-dict key."""

    transferred: list[str]
    missing: list[str]  # detector tensors the checkpoint has nothing for: left at their initial values
    mismatched: list[str]  # same key, other shape (e.g. another patch size): left at their initial values
    unexpected: list[str]  # checkpoint tensors the detector has no place for (a pretext decoder)

    def summary(self) -> str:
        return (f"transferred {len(self.transferred)} tensors; not transferred: {len(self.missing)} missing, "
                f"{len(self.mismatched)} shape mismatch; {len(self.unexpected)} checkpoint tensors unused")


def load_into_detector(detector: BallDetector, checkpoint: Checkpoint | str | Path) -> TransferReport:
    """Copy the checkpoint's extractor (and heads, where they match) into ``detector`` in place."""
    if not isinstance(checkpoint, Checkpoint):
        checkpoint = load_checkpoint(checkpoint)
    source = {f"extractor.{k}": v for k, v in checkpoint.extractor_state.items()}
    source.update(checkpoint.heads_state or {})
    target = detector.state_dict()
    transferred, mismatched = [], []
    with torch.no_grad():
        for key, value in target.items():
            if key not in source:
                continue
            if source[key].shape != value.shape:
                mismatched.append(key)
                continue
            value.copy_(source[key])
            transferred.append(key)
    return TransferReport(
        transferred=transferred,
        missing=[k for k in target if k not in source],
        mismatched=mismatched,
        unexpected=[k for k in source if k not in target],
    )
