"""Stage ``finetune@<init>``: the ball detector trained on the labelled train split from one
initialisation, for every seed of ``finetune.seeds`` and labelled fraction of
``finetune.label_fractions``; with
``finetune.pseudo_labels`` the unlabelled pool's pseudo-labelled patches train beside them.

Every initialisation gets the same detector, loss, training loop and budget; only the weights it
starts from differ: ``random`` (the run's seed), or the feature extractor (and heads, where a
checkpoint has them) of ``models/pretext/<init>.pt``: a pretext task or MAML. Label efficiency:
each fraction trains on a nested, class-stratified subset of the train split (the subset for
0.1 lies inside the one for 0.25), drawn from the run's seed and the same for every
initialisation, so initialisations are compared on identical data. Validation always uses
the whole val split. Stage ``final`` (``python -m pipeline final``): the deployed model, the
initialisation and seed the evaluate stage chose, trained once more on every split of
``finetune.final_splits``, then its hard-negative rounds.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from pathlib import Path

import numpy as np

from pipeline import schema
from pipeline.checkpoints import save_checkpoint
from pipeline.errors import InputError
from pipeline.limits import setting
from pipeline.models import BallDetector, ModelConfig, split_state
from pipeline.models.checkpoint import load_checkpoint, load_into_detector
from pipeline.models.task import DetectionTask
from pipeline.params import build, load_section
from pipeline.study import HardNegativesConfig, Miner, PretextParams, load_splits, run_name
from pipeline.training import PatchData, TrainConfig, fit, seed_everything, select_device
from pipeline.workers import side_by_side, thread_share

RANDOM = "random"
FINAL = "final"
SPLITS = schema.SPLITS


@dataclass
class FinetuneConfig:
    """``finetune`` section of params.yaml (``train`` holds overrides of the ``train`` section)."""

    inits: list[str] = setting(factory=lambda: [RANDOM, "colorization", "edge", "triplet", "maml"], nonempty=True)
    seeds: list[int] = setting(factory=lambda: [0, 1, 2], nonempty=True)
    label_fractions: list[float] = setting(factory=lambda: [1.0], gt=0, le=1, nonempty=True)
    reg_weight: float = setting(10.0, ge=0)  # weight of the (x, y, r) L1 term against the BCE
    ball_weight: float = setting(1.0, gt=0)  # weight of ball patches in the BCE (no-ball patches: 1)
    final_splits: list[str] = field(default_factory=lambda: ["train", "val", "test"])  # the deployed model learns these
    # The unlabelled pool's pseudo-labelled patches train beside the refined ones (self-training):
    # with a few refined frames among many, fine-tuning on those alone overfits them.
    pseudo_labels: bool = True
    # Label fractions fine-tuned side by side on the CPU, each in its own process with its share of
    # train.threads (pipeline.workers); the bytes are the same for any value.
    workers: int = setting(1, ge=1)
    hard_negatives: HardNegativesConfig = field(default_factory=HardNegativesConfig)  # the deployed model's rounds
    train: dict = field(default_factory=dict)

    def validate(self) -> list[str]:
        problems = []
        if len(set(self.inits)) != len(self.inits):
            problems.append(f"inits: need distinct names, got {self.inits}")
        if "train" not in self.final_splits or not set(self.final_splits) <= set(SPLITS):
            problems.append(f"final_splits: the train split and any of val, test; got {self.final_splits}")
        return problems


def load_config(params_path: str | Path) -> tuple[FinetuneConfig, TrainConfig, ModelConfig]:
    finetune = build(FinetuneConfig, load_section(params_path, "finetune"), "finetune")
    train = build(TrainConfig, {**load_section(params_path, "train"), **finetune.train}, "train")
    pretext = build(PretextParams, load_section(params_path, "pretext"), "pretext")
    return finetune, train, pretext.model_config()


def chosen_run(results_json: str | Path) -> tuple[str, int]:
    """(init, seed) of the model the evaluate stage chose on validation (``results.json``)."""
    results_json = Path(results_json)
    try:
        best = json.loads(results_json.read_text())["best"]
        init, run = str(best["init"]), str(best["run"])
        seed = int(run[len(init) + 1:].split("-")[0])
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        raise InputError(results_json, f"no chosen run (best.init / best.run) in it ({type(exc).__name__}: {exc}); "
                                       "run the evaluate stage first") from None
    return init, seed


def nested_subsets(labels: np.ndarray, fractions: list[float], seed: int) -> dict[float, np.ndarray]:
    """Index sets of the train split per fraction: per class a seeded order, of which each
    fraction takes the first ceil(fraction x n), so smaller sets lie inside larger ones."""
    rng = np.random.default_rng([seed, 7919])
    orders = [rng.permutation(np.flatnonzero(labels == c)) for c in np.unique(labels)]
    return {f: np.sort(np.concatenate([o[:max(1, math.ceil(f * len(o)))] for o in orders])) for f in fractions}


def initial_detector(init: str, seed: int, model_config: ModelConfig, pretext_dir: Path) -> tuple[BallDetector, dict]:
    """The detector to fine-tune and what it started from (for the checkpoint and the report)."""
    seed_everything(seed)
    if init == RANDOM:
        return BallDetector(model_config), {"init": RANDOM}
    path = Path(pretext_dir) / f"{init}.pt"
    if not path.is_file():
        raise InputError(path, f"no checkpoint for initialisation {init!r}: run its stage (pretrain@{init} or "
                               "maml) first, or drop it from finetune.inits")
    checkpoint = load_checkpoint(path)
    detector = BallDetector(checkpoint.config)
    report = load_into_detector(detector, checkpoint)
    if not any(k.startswith("extractor.") for k in report.transferred):
        raise InputError(path, f"its feature extractor does not fit the detector: {report.summary()}")
    return detector, {"init": init, "checkpoint": str(path), "kind": checkpoint.kind,
                      "transferred": len(report.transferred), "not_transferred": len(report.missing)}


@dataclass
class FinetuneRun:
    name: str
    fraction: float
    train_patches: int
    best_epoch: int
    best_val_loss: float
    seconds: float
    hard_negatives: list[int] = field(default_factory=list)  # mined per round


def finetune(splits_dir: Path, init: str, seeds: Sequence[int], out_dir: Path, curves_dir: Path,
             config: FinetuneConfig, train_config: TrainConfig, model_config: ModelConfig,
             pretext_dir: Path = Path("models/pretext"), resume: bool = False, progress: bool = True,
             data: PatchData | None = None, final: bool = False, miner: Miner | None = None) -> list[FinetuneRun]:
    """Fine-tune from ``init`` with each of ``seeds`` at every label fraction: ``out_dir/<run>.pt``
    and ``curves_dir/<run>.csv`` per run (``run_name``), ``config.workers`` runs side by side on
    the CPU (``pipeline.workers``: the same bytes as one after another; one process start-up for
    all of them). ``final``: one seed, one model, ``final.pt``, on every patch of
    ``config.final_splits`` (the deployed model, after the study chose the initialisation and
    seed), then ``config.hard_negatives.rounds`` rounds: the model trained again from ``init`` on
    those patches plus every hard negative ``miner`` found on the frames
    (``pipeline.hard_negatives``; needed when rounds > 0)."""
    rounds = config.hard_negatives.rounds if final else 0
    if rounds and miner is None:
        raise ValueError("finetune.hard_negatives.rounds > 0 needs a miner of the training frames")
    if final and len(seeds) != 1:
        raise ValueError(f"the final model has one seed, got {list(seeds)}")
    data = data if data is not None else load_splits(splits_dir)
    if data.size != model_config.patch_size:
        model_config = ModelConfig(**{**model_config.to_dict(), "patch_size": data.size})
    device = select_device(train_config.device)
    # The final model learns from final_splits; the val split still reports its loss per epoch but
    # may no longer be held out (train.keep last: no choice of epoch on data the model has seen).
    train = data.subset(np.isin(data.splits, config.final_splits)) if final else data.split("train")
    val = data.split("val")
    # With config.pseudo_labels every run adds the whole pool to its refined patches (fractions
    # subset the refined train split only); val stays refined.
    pool = data.subset((data.splits == schema.UNLABELLED) & config.pseudo_labels)
    for name, part in (("train", train), ("val", val)):
        if len(part) == 0 or len(np.unique(part.labels_np)) < 2:
            raise InputError(splits_dir, f"the {name} split needs ball and no-ball patches")
    runs = [(seed, fraction, index) for seed in seeds
            for fraction, index in ({1.0: np.arange(len(train))} if final
                                    else nested_subsets(train.labels_np, config.label_fractions, seed)).items()]
    workers = config.workers if device.type == "cpu" else 1
    workers = min(workers, len(runs))
    run = partial(_fine_tune, init=init, train=train, pool=pool, val=val, out_dir=Path(out_dir),
                  curves_dir=Path(curves_dir), config=config, train_config=train_config,
                  threads=thread_share(train_config.threads, workers) if workers > 1 else train_config.threads,
                  model_config=model_config, pretext_dir=Path(pretext_dir), resume=resume, progress=progress,
                  rounds=rounds, miner=miner)
    jobs = [(FINAL if final else run_name(init, seed, fraction), seed, fraction, index, i % workers)
            for i, (seed, fraction, index) in enumerate(runs)]
    return side_by_side(run, jobs, workers)


def _fine_tune(name: str, seed: int, fraction: float, index: np.ndarray, position: int, *, init: str,
               train: PatchData, pool: PatchData, val: PatchData, out_dir: Path, curves_dir: Path,
               config: FinetuneConfig, train_config: TrainConfig, threads: int, model_config: ModelConfig,
               pretext_dir: Path, resume: bool, progress: bool, rounds: int, miner: Miner | None) -> FinetuneRun:
    """One run of :func:`finetune` (here or in a worker process): the labelled patches
    ``train[index]`` and the pool, with ``seed``; ``threads`` replaces ``train.threads`` (a share
    when runs go side by side) without entering the checkpoint."""
    started = time.perf_counter()
    n_labelled, n_pool = len(index), len(pool)
    train = train.subset(index).concat(pool)
    train_config = TrainConfig(**{**asdict(train_config), "seed": seed})
    device = select_device(train_config.device)
    task = DetectionTask(reg_weight=config.reg_weight, ball_weight=config.ball_weight)
    run_config = replace(train_config, threads=threads)
    train, val = train.to(device), val.to(device)
    detector, origin = initial_detector(init, seed, model_config, pretext_dir)
    # The training state lives beside the output folder, not in it: dvc repro deletes a stage's
    # outputs before it runs, which would throw away what --resume needs after a kill.
    state_path = out_dir.parent / f".{out_dir.name}.{name}.state.pt"
    result = fit(task, detector, train, val, run_config, state_path=state_path, metrics_csv=curves_dir / f"{name}.csv",
                 resume=resume, progress=progress, position=position)
    states, mined = [result.state_path], []
    for round_ in range(1, rounds + 1):
        negatives = miner(detector, round_)
        mined.append(len(negatives))
        train = train.concat(negatives.to(device))
        detector, _ = initial_detector(init, seed, model_config, pretext_dir)
        result = fit(task, detector, train, val, run_config,
                     state_path=state_path.with_name(f"{state_path.name}.hard{round_}"),
                     metrics_csv=curves_dir / f"{name}-hard{round_}.csv", resume=resume, progress=progress,
                     position=position)
        states.append(result.state_path)
    extractor_state, heads_state = split_state(detector)
    best = {k: v for k, v in result.best_metrics.items() if k not in ("epoch", "seconds", "lr")}
    save_checkpoint(out_dir / f"{name}.pt", kind="detector", extractor_state=extractor_state,
                    heads_state=heads_state, config=detector.config, metrics=best,
                    extra={"init": origin, "seed": seed, "label_fraction": fraction, "train_patches": n_labelled,
                           "pseudo_labelled_patches": n_pool,
                           "splits": list(config.final_splits) if name == FINAL else ["train"],
                           "reg_weight": config.reg_weight, "ball_weight": config.ball_weight,
                           "train": asdict(train_config),
                           "best_epoch": result.best_epoch, "epochs_run": result.epochs_run,
                           "steps_run": result.steps_run,
                           **({"hard_negatives": {**asdict(config.hard_negatives), "mined": mined}}
                              if rounds else {})})
    for state in states:
        state.unlink(missing_ok=True)
    return FinetuneRun(name, fraction, len(train), result.best_epoch, result.best_val_loss,
                       time.perf_counter() - started, mined)
