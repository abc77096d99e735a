"""Stage ``proposer``: the network that proposes where balls are on a whole frame
(``pipeline.models.proposer``), trained on the labelled frames of ``proposer.splits`` with the
one training loop and validated on the val split; then the candidates ``detect`` would feed the
patch model, learned and classical side by side, scored on the val and test frames: how many
labelled balls a window presents at a trained scale, per radius bin and per cause of miss.

The frames are the split's frames (``manifest.csv``), whole, with every ball of the final
labels; a frame without balls teaches where none are.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import metrics, schema, store
from pipeline.checkpoints import save_checkpoint
from pipeline.errors import InputError
from pipeline.limits import setting
from pipeline.models import BallProposer, ProposalTask, ProposerConfig
from pipeline.models.checkpoint import PROPOSER
from pipeline.params import build, load_section
from pipeline.patchset import PatchesConfig
from pipeline.proposals import ClassicalProposals, DetectConfig, LearnedProposals
from pipeline.training import FrameData, TrainConfig, fit, seed_everything

SPLITS = (*schema.SPLITS, schema.UNLABELLED)  # unlabelled: frames with pseudo-labels only


@dataclass
class ProposerParams:
    """``proposer`` section of params.yaml (``train`` holds overrides of the ``train`` section)."""

    input_size: list[int] = field(default_factory=lambda: [320, 240])  # (width, height) frames are resized to
    # the frames it learns from (the unlabelled pool: by its pseudo-labels)
    splits: list[str] = setting(factory=lambda: ["train", schema.UNLABELLED], choices=SPLITS, nonempty=True)
    zoom: list[float] = field(default_factory=lambda: [0.3, 1.5])  # augmentation: zoom range (below 1: far balls)
    reg_weight: float = setting(1.0, ge=0)  # L1 of centre offset and log radius against the focal loss
    train: dict = field(default_factory=dict)

    def validate(self) -> list[str]:
        problems = []
        try:
            ProposerConfig(input_size=tuple(self.input_size))
        except (TypeError, ValueError) as exc:
            problems.append(str(exc).removeprefix("invalid proposer config: "))
        if len(self.zoom) != 2 or not 0 < self.zoom[0] <= self.zoom[1]:
            problems.append(f"zoom: [min, max] with 0 < min <= max, got {self.zoom}")
        return problems


def load_config(params_path: str | Path) -> tuple[ProposerParams, TrainConfig]:
    proposer = build(ProposerParams, load_section(params_path, "proposer"), "proposer")
    train = build(TrainConfig, {**load_section(params_path, "train"), **proposer.train}, "train")
    return proposer, train


def frame_circles(labels: pd.DataFrame) -> dict[str, np.ndarray]:
    """Per frame id its labelled balls (K, 3: cx, cy, r in frame pixels)."""
    circles = metrics.label_circles(labels)
    return {str(k): g[["cx", "cy", "r"]].to_numpy(np.float64) for k, g in circles.groupby("frame_id", sort=False)}


def train_proposer(data: FrameData, splits: np.ndarray, params: ProposerParams, train_config: TrainConfig,
                   out: Path, curves: Path | None = None, resume: bool = False, progress: bool = True) -> BallProposer:
    """Fit a proposer on the frames of ``params.splits``, validating on the val frames; written to ``out``."""
    train, val = data.subset(np.isin(splits, params.splits)), data.subset(splits == "val")
    for name, part in (("train", train), ("val", val)):
        if len(part) == 0 or not part.labels_np.any():
            raise InputError(out, f"the proposer's {name} frames ({len(part)}) hold no labelled ball")
    seed_everything(train_config.seed)
    proposer = BallProposer(ProposerConfig(input_size=tuple(params.input_size)))
    task = ProposalTask(params.reg_weight, *params.zoom)
    state_path = Path(out).parent / f".{Path(out).name}.state.pt"
    result = fit(task, proposer, train, val, train_config, state_path=state_path, metrics_csv=curves,
                 resume=resume, progress=progress)
    best = {k: v for k, v in result.best_metrics.items() if k not in ("epoch", "lr")}
    save_checkpoint(out, kind=PROPOSER, extractor_state=proposer.state_dict(), config=proposer.config,
                    metrics=best, extra={"splits": list(params.splits), "train_frames": len(train),
                                         "zoom": list(params.zoom), "reg_weight": params.reg_weight,
                                         "train": asdict(train_config), "epochs_run": result.epochs_run,
                                         "steps_run": result.steps_run})
    result.state_path.unlink(missing_ok=True)
    return proposer.eval()


def coverage(generator, frames, circles: dict[str, np.ndarray], shares: tuple[float, float]) -> dict:
    """How many labelled balls the generator's windows present at a trained scale
    (``metrics.window_coverage``) over (frame id, rgb) pairs, with the windows per frame."""
    radii, outcomes, counts = [], [], []
    for frame_id, rgb in frames:
        windows = generator(rgb)
        counts.append(len(windows))
        balls = circles.get(frame_id, np.zeros((0, 3)))
        outcomes += metrics.window_coverage(windows, balls, shares)
        radii += balls[:, 2].tolist()
    summary = metrics.coverage_summary(np.array(radii), outcomes)
    return {**summary, "frames": len(counts), "windows_per_frame": float(np.mean(counts)) if counts else 0.0,
            "max_windows": int(max(counts, default=0))}


def proposer_stage(frames_dir: Path, labels_path: Path, manifest: Path, out: Path, curves: Path, report: Path,
                   params_path: Path, resume: bool = False, progress: bool = True) -> dict:
    """The stage: train, save, then the coverage of both generators on the val and test frames."""
    params, train_config = load_config(params_path)
    detect = build(DetectConfig, load_section(params_path, "detect"), "detect")
    patches = build(PatchesConfig, load_section(params_path, "patches"), "patches")
    labels = store.read_table(labels_path, schema.LABELS)
    circles = frame_circles(labels)
    splits = store.frame_splits(manifest)
    frames = store.FramesStore(frames_dir)
    known = set(frames.index["frame_id"])
    missing = sorted(set(splits.index) - known)
    if missing:
        raise InputError(manifest, f"{len(missing)} frames are not in {frames_dir} (first: {missing[0]}); "
                                   "re-run the split stage on this frames store")
    ids = splits.index.tolist()

    def pairs(wanted):
        return ((meta["frame_id"], rgb) for meta, rgb in frames.frames(wanted))

    data = FrameData.from_frames(pairs(ids), circles, tuple(params.input_size))
    split_of = splits.loc[data.frame_ids].to_numpy(str)
    proposer = train_proposer(data, split_of, params, train_config, out, curves, resume, progress)
    shares = (patches.ball_share * (1 - patches.share_jitter), patches.ball_share * (1 + patches.share_jitter))
    generators = {"learned": LearnedProposals(proposer, detect.learned_scales, detect.max_candidates,
                                              patches.ball_share),
                  "classical": ClassicalProposals(detect.classical_scales, detect.max_candidates, patches.ball_share)}
    result = {"trained_scales": list(shares), "max_candidates": detect.max_candidates, "splits": {}}
    for split in ("val", "test"):
        wanted = splits.index[splits == split].tolist()
        result["splits"][split] = {name: coverage(g, pairs(wanted), circles, shares) for name, g in generators.items()}
    store.write_json(report, result)
    return result


def coverage_lines(result: dict) -> list[str]:
    """One line per split and generator: coverage overall and per radius bin."""
    lines = []
    for split, by_generator in result["splits"].items():
        for name, c in by_generator.items():
            bins = ", ".join(f"r {k}: {v['coverage']:.3f} of {v['balls']}" for k, v in c["by_radius"].items()
                             if v["balls"])
            lines.append(f"{split} {name}: coverage {c['coverage']:.3f} of {c['balls']} balls "
                         f"({c['windows_per_frame']:.1f} windows a frame; {bins})")
    return lines
