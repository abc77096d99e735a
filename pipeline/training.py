"""The one training loop of the project: pretext pretraining, detector fine-tuning and the MAML
stage's bookkeeping all train a ``Task`` (pipeline.models.task) through :func:`fit`.

What the loop guarantees:

* Data: :class:`PatchData` holds the patches once, as one uint8 tensor [N, 3, S, S] (moved to the
  GPU when there is one, so batches never cross the bus); a batch is an index into it, and
  augmentation runs on the batch tensor.
* Reproducibility: the model is initialised from ``seed``; epoch ``e``'s data order comes from a
  numpy Generator seeded with (seed, e) and its augmentation from a torch Generator seeded the
  same way, so no RNG stream runs across epochs and a resumed run sees exactly the batches an
  uninterrupted one would. On the CPU a resumed run ends bit-identical to an uninterrupted one.
* A training state is written atomically after every epoch (model, optimizer, scheduler, AMP
  scaler, global RNG states, epoch, best validation loss and its weights, early-stopping
  counter, history); ``resume=True`` continues from it.
* Early stopping on the validation loss (``early_stopping`` epochs without improvement); the
  model returned holds the best epoch's weights, or the last epoch's (``keep: last``: a small
  validation set is a noisy judge of which epoch is best).
* A NaN / inf loss stops training with a PipelineError naming the epoch and batch.
* Per epoch: a CSV row (epoch, train_loss, val_loss, task metrics, lr; no wall-clock time, so a
  re-run writes the same file), written atomically, and the same values through dvclive
  (``plots/metrics/*.tsv`` + ``metrics.json``).

The state, resume, fingerprint, history, dvclive and progress bar are ``pipeline.bookkeeping``'s,
the same for MAML's meta-training.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import random
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
import pandas as pd
import torch
from torch import nn

from pipeline.bookkeeping import Best, RunBook, cpu_copy, rng_states, set_rng_states, torch_threads
from pipeline.errors import InputError, ParamsError, PipelineError
from pipeline.kernels import fused_layers
from pipeline.limits import problems_of, setting
from pipeline.models.task import Task
from pipeline.optimizer import AdamW

log = logging.getLogger(__name__)

SCHEDULES = ("cosine", "constant")
DEVICES = ("auto", "cpu", "cuda")
KEEP = ("best", "last")
BUDGET_EPOCHS = 20  # with train.steps: passes over small data are grouped into about this many epochs
# Settings a resumed run may change: they do not change the maths on the CPU.
_RESUMABLE_CHANGES = ("device", "threads", "early_stopping", "keep")


@dataclass
class TrainConfig:
    """``train`` section of params.yaml (a stage may override single values)."""

    epochs: int = setting(10, ge=1)
    steps: int = setting(0, ge=0)  # > 0: a budget of optimizer steps instead of epochs (the same for every data size)
    batch_size: int = setting(256, ge=1)
    lr: float = setting(3e-3, ge=0, finite=True)
    weight_decay: float = setting(1e-4, ge=0, finite=True)
    schedule: str = setting("cosine", choices=SCHEDULES)  # cosine (to 0 after the warmup) or constant
    warmup_epochs: float = 0.5  # linear warmup from 0, in epochs (fractions allowed)
    early_stopping: int = setting(0, ge=0)  # epochs without a better validation loss before stopping; 0 = off
    keep: str = setting("best", choices=KEEP)  # weights returned: the best validation loss's epoch, or the last epoch's
    seed: int = setting(0, ge=0)
    device: str = setting("auto", choices=DEVICES)  # auto = CUDA when present, else CPU
    amp: bool = True  # float16 autocast + GradScaler; CUDA only (ignored on the CPU)
    threads: int = setting(0, ge=0)  # torch CPU threads; 0 = torch's default
    fused_kernels: bool = True  # CPU: separable layers and decoder swapped for pipeline.kernels' twins where they build
    max_batches_per_epoch: int = setting(0, ge=0)  # 0 = every batch; caps train and validation batches per epoch

    def validate(self) -> list[str]:
        if not 0 <= self.warmup_epochs <= self.epochs:
            return [f"warmup_epochs: must be in 0..epochs ({self.epochs}), got {self.warmup_epochs}"]
        return []

    def run_epochs(self, steps_per_epoch: int) -> int:
        """The epochs a run takes: ``epochs``, or with a step budget the whole epochs nearest to
        ``steps`` optimizer steps (at least one), so a tenth of the data trains as long as all of it."""
        if not self.steps:
            return self.epochs
        return max(1, round(self.steps / max(1, steps_per_epoch)))

    def checked(self) -> TrainConfig:
        problems = problems_of(self)
        if problems:
            raise ParamsError([f"train.{p}" for p in problems])
        return self


def select_device(name: str = "auto") -> torch.device:
    """``auto``: CUDA when present, else the CPU; ``cuda`` without a GPU is an error, not a fallback."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise PipelineError("train.device: cuda was asked for, but torch sees no CUDA GPU (use auto or cpu)")
    if name not in DEVICES:
        raise PipelineError(f"train.device: must be one of {list(DEVICES)}, got {name!r}")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    """Seed python's, numpy's and torch's global generators (model initialisation draws from torch's)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def epoch_rng(seed: int, epoch: int, stream: int = 0) -> np.random.Generator:
    """The data-order generator of one epoch: a pure function of (seed, epoch), so resuming at
    epoch ``e`` reproduces the order without replaying epochs 0..e-1."""
    return np.random.default_rng([seed, epoch, stream])


def epoch_generator(seed: int, epoch: int) -> torch.Generator:
    """The augmentation generator of one epoch (CPU; augment moves its draws to the device)."""
    return torch.Generator().manual_seed(int(epoch_rng(seed, epoch, 1).integers(2**62)))


# --------------------------------------------------------------------------------------------
# Data


class _InMemory:
    """What :class:`PatchData` and :class:`FrameData` share: dataclass fields that are either
    tensors on one device, ``images`` [N, ...] first, or per-item numpy metadata, and one way
    from an index to them, so a subset or a batch means the same rows in both.
    ``TARGETS``: the key of each label tensor in a batch -> its field."""

    TARGETS: ClassVar[dict[str, str]] = {}

    def __len__(self) -> int:
        return self.images.shape[0]

    @property
    def device(self) -> torch.device:
        return self.images.device

    def subset(self, index):
        """The items at ``index`` (integer positions or a boolean mask), as the same type."""
        index = np.asarray(index)
        if index.dtype == bool:
            index = np.flatnonzero(index)
        t = torch.from_numpy(index.astype(np.int64)).to(self.device)
        return self._map(lambda v: v[t], lambda v: v[index])

    def to(self, device: torch.device | str):
        return self._map(lambda v: v.to(device), lambda v: v)

    def concat(self, other):
        """These items, then ``other``'s (same type; on this data's device)."""
        values = {f.name: (getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self)}
        return type(self)(**{k: torch.cat([a, b.to(a.device)]) if isinstance(a, torch.Tensor)
                             else np.concatenate([a, b]) for k, (a, b) in values.items()})

    def _map(self, tensor: Callable, array: Callable):
        """A copy with ``tensor`` applied to every tensor field and ``array`` to the numpy ones."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        return type(self)(**{k: tensor(v) if isinstance(v, torch.Tensor) else array(v) for k, v in values.items()})

    def batch(self, index: np.ndarray | torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(uint8 images, {target: tensor}) of the items at ``index``, on the data's device."""
        if not isinstance(index, torch.Tensor):
            index = torch.from_numpy(np.asarray(index, dtype=np.int64))
        index = index.to(self.device, non_blocking=True)
        return self.images[index], {key: getattr(self, name)[index] for key, name in self.TARGETS.items()}


@dataclass
class PatchData(_InMemory):
    """Patches held in memory: ``images`` uint8 [N, 3, S, S] (channels_last), ``labels`` int64 [N] (1 ball),
    ``xyr`` float32 [N, 3] (fractions of the side, NaN where no ball), plus per-patch numpy
    metadata (ids, conditions, split). Index it with an array to get a subset."""

    images: torch.Tensor
    labels: torch.Tensor
    xyr: torch.Tensor
    patch_ids: np.ndarray
    conditions: np.ndarray
    splits: np.ndarray  # "train" / "val" / "test", or "" where unknown
    TARGETS: ClassVar[dict[str, str]] = {"label": "labels", "xyr": "xyr"}

    @property
    def size(self) -> int:
        return int(self.images.shape[-1])

    @property
    def labels_np(self) -> np.ndarray:
        return self.labels.cpu().numpy()

    @classmethod
    def from_table(cls, patches: pd.DataFrame, splits: pd.Series | np.ndarray | None = None,
                   path: str | Path = "patches") -> PatchData:
        """From a PATCHES table (pipeline.schema): the pixel bytes of all rows joined once and
        viewed as one [N, S, S, 3] array (no per-row decode), then transposed to NCHW."""
        n = len(patches)
        sizes = patches["size"].to_numpy() if n else np.zeros(0, np.int32)
        if n and (sizes != sizes[0]).any():
            raise InputError(path, f"patches of several sizes {sorted(set(sizes.tolist()))}; one model takes one size")
        size = int(sizes[0]) if n else 32
        raw = b"".join(patches["pixels"].tolist())
        if len(raw) != n * size * size * 3:
            raise InputError(path, f"pixel bytes do not match {n} patches of {size}x{size}x3 "
                                   f"({len(raw)} bytes); the table is damaged")
        hwc = np.frombuffer(raw, np.uint8).reshape(n, size, size, 3)
        # NCHW view of the NHWC buffer = channels_last, the layout the model computes in (indexing keeps it).
        images = torch.from_numpy(hwc.copy()).permute(0, 3, 1, 2)
        xyr = patches[["x", "y", "r"]].to_numpy(np.float32) if n else np.zeros((0, 3), np.float32)
        cond = patches["condition"].fillna("unknown").astype(str).to_numpy() if n else np.zeros(0, str)
        split = np.asarray(splits, dtype=object).astype(str) if splits is not None else np.full(n, "", dtype=object)
        return cls(images=images, labels=torch.from_numpy(np.array(patches["label"], dtype=np.int64)),
                   xyr=torch.from_numpy(np.array(xyr, dtype=np.float32)), patch_ids=patches["patch_id"].to_numpy(str),
                   conditions=cond, splits=np.asarray(split, dtype=str))

    def split(self, name: str) -> PatchData:
        return self.subset(self.splits == name)


@dataclass
class FrameData(_InMemory):
    """Whole frames held in memory for the proposer, with the interface :func:`fit` drives:
    ``images`` uint8 [N, 3, H, W] (every frame resized to one size), ``balls`` float32 [N, M, 3]
    (cx, cy, r in the resized frame's pixels; NaN rows pad frames with fewer balls), ids."""

    images: torch.Tensor
    balls: torch.Tensor
    frame_ids: np.ndarray
    TARGETS: ClassVar[dict[str, str]] = {"balls": "balls"}

    @property
    def labels_np(self) -> np.ndarray:
        """1 for a frame with a ball, 0 without (what batches are drawn over)."""
        return torch.isfinite(self.balls[..., 0]).any(1).long().cpu().numpy()

    @classmethod
    def from_frames(cls, frames, circles: dict[str, np.ndarray], size: tuple[int, int]) -> FrameData:
        """From (frame id, rgb) pairs and each frame's ball circles (K, 3: cx, cy, r in its own
        pixels), resized to ``size`` (width, height) with area averaging."""
        import cv2

        width, height = size
        images, ids, balls = [], [], []
        for frame_id, rgb in frames:
            h, w = rgb.shape[:2]
            images.append(cv2.resize(np.ascontiguousarray(rgb), (width, height), interpolation=cv2.INTER_AREA))
            sx, sy = width / w, height / h
            c = np.asarray(circles.get(frame_id, np.zeros((0, 3))), np.float32).reshape(-1, 3)
            balls.append(c * np.array([sx, sy, (sx + sy) / 2], np.float32))
            ids.append(frame_id)
        most = max([len(b) for b in balls] + [1])
        padded = np.full((len(balls), most, 3), np.nan, np.float32)
        for i, b in enumerate(balls):
            padded[i, :len(b)] = b
        stacked = np.stack(images) if images else np.zeros((0, height, width, 3), np.uint8)
        # NCHW view of the NHWC stack = channels_last, as PatchData holds its patches.
        return cls(torch.from_numpy(stacked).permute(0, 3, 1, 2), torch.from_numpy(padded),
                   np.asarray(ids, dtype=str))


def make_optimizer(model: nn.Module, config: TrainConfig) -> AdamW:
    """The loop's AdamW (``pipeline.optimizer``: torch's fused kernel, one pass over every
    parameter tensor per step; deterministic, so resuming stays bit-identical)."""
    return AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)


def lr_factor(step: int, steps_per_epoch: int, config: TrainConfig) -> float:
    """Multiplier of ``config.lr`` at optimizer step ``step``: linear warmup, then cosine to 0 or flat."""
    epochs = config.run_epochs(steps_per_epoch)
    warmup = min(config.warmup_epochs, epochs) * steps_per_epoch
    if step < warmup:
        return (step + 1) / warmup
    if config.schedule == "constant":
        return 1.0
    total = epochs * steps_per_epoch
    progress = min(1.0, (step - warmup) / max(1.0, total - warmup))
    return 0.5 * (1 + math.cos(math.pi * progress))


# --------------------------------------------------------------------------------------------
# The loop


@dataclass
class FitResult:
    best_epoch: int  # 1-based epoch whose weights the model holds (train.keep: best or last); 0 when none ran
    best_val_loss: float  # that epoch's validation loss
    epochs_run: int
    steps_run: int  # optimizer steps of the whole run (resumed epochs included)
    stopped_early: bool
    history: list[dict]
    state_path: Path  # the per-epoch training state (resume from it)
    best_state: dict[str, torch.Tensor] = field(repr=False, default_factory=dict)  # the best epoch's weights

    @property
    def best_metrics(self) -> dict[str, float]:
        for row in self.history:
            if row["epoch"] == self.best_epoch:
                return {k: float(v) for k, v in row.items() if isinstance(v, (int, float))}
        return {}


def _fingerprint(task: Task, config: TrainConfig) -> dict:
    """What a resumed run must share with the saved one: the task, its settings and the training
    settings that change the maths."""
    settings = {k: v for k, v in asdict(config).items() if k not in _RESUMABLE_CHANGES}
    params = {k: v for k, v in vars(task).items() if isinstance(v, (int, float, str, bool))}
    return {"task": task.name, "task_params": params, "train": settings}


def _mean(totals: dict[str, float], count: int) -> dict[str, float]:
    return {k: v / max(count, 1) for k, v in totals.items()}


def _nonfinite(what: str, epoch: int, batch: int, batches: int, value: float, lr: float) -> PipelineError:
    return PipelineError(
        f"training diverged: {what} loss is {value} at epoch {epoch}, batch {batch} of {batches} (lr {lr:.3g}). "
        "Lower train.lr, check the input patches, or turn train.amp off; the last good epoch's state is kept "
        "for --resume")


def evaluate(task: Task, model: nn.Module, data: PatchData | FrameData, config: TrainConfig, *, epoch: int = 0,
             amp: bool = False) -> dict[str, float]:
    """Mean task metrics over ``data`` (eval mode, no augmentation, fixed batches every epoch)."""
    model.eval()
    batches = list(task.batches(data.labels_np, config.batch_size, epoch_rng(config.seed, 0, 2)))
    if config.max_batches_per_epoch:
        batches = batches[:config.max_batches_per_epoch]
    totals: dict[str, float] = {}
    count = 0
    with torch.no_grad(), torch.autocast(data.device.type, enabled=amp):
        for i, index in enumerate(batches, 1):
            images, labels = data.batch(index)
            loss, metrics = task.loss(model(images), task.targets(images, labels))
            if not math.isfinite(metrics["loss"]):
                raise _nonfinite("validation", epoch, i, len(batches), metrics["loss"], float("nan"))
            for k, v in metrics.items():
                totals[k] = totals.get(k, 0.0) + v * len(index)
            count += len(index)
    return _mean(totals, count)


@dataclass
class _Optimization:
    """Optimizer, LR schedule and AMP scaler of one run: what one step and the saved state need.
    Step ``k`` (from 0) runs at ``base_lr * schedule(k)``."""

    optimizer: AdamW
    schedule: Callable[[int], float]
    scaler: torch.amp.GradScaler
    step_count: int = 0

    def __post_init__(self):
        self.base_lr = self.optimizer.lr
        self.optimizer.lr = self.base_lr * self.schedule(self.step_count)

    def state(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "step_count": self.step_count,
                "scaler": self.scaler.state_dict()}

    def load(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.step_count = state["step_count"]
        self.optimizer.lr = self.base_lr * self.schedule(self.step_count)
        self.scaler.load_state_dict(state["scaler"])

    @property
    def lr(self) -> float:
        return self.optimizer.lr

    def step(self, loss: torch.Tensor) -> None:
        self.optimizer.zero_grad()
        self.scaler.scale(loss).backward()
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.step_count += 1
        self.optimizer.lr = self.base_lr * self.schedule(self.step_count)


def _train_epoch(task: Task, model: nn.Module, train: PatchData | FrameData, config: TrainConfig, epoch: int,
                 opt: _Optimization, amp: bool, book: RunBook) -> tuple[dict[str, float], float]:
    """One epoch of optimizer steps (1-based ``epoch``): (mean training metrics, the LR of its last step)."""
    model.train()
    batches = _epoch_batches(task, train, config, epoch - 1)
    generator = epoch_generator(config.seed, epoch - 1)
    totals: dict[str, float] = {}
    count = 0
    lr = opt.lr
    for i, index in enumerate(batches, 1):
        lr = opt.lr
        images, labels = train.batch(index)
        images, labels = task.augment(images, labels, generator)
        with torch.autocast(train.device.type, enabled=amp):
            loss, metrics = task.loss(model(images), task.targets(images, labels))
        if not math.isfinite(metrics["loss"]):
            raise _nonfinite("training", epoch, i, len(batches), metrics["loss"], lr)
        opt.step(loss)
        for k, v in metrics.items():
            totals[k] = totals.get(k, 0.0) + v * len(index)
        count += len(index)
        book.advance(epoch=epoch, loss=f"{metrics['loss']:.4f}")
    return _mean(totals, count), lr


def fit(task: Task, model: nn.Module, train: PatchData | FrameData, val: PatchData | FrameData, config: TrainConfig, *,
        state_path: str | Path, metrics_csv: str | Path | None = None, live_dir: str | Path | None = None,
        resume: bool = False, progress: bool = True, position: int = 0,
        on_epoch_end: Callable[[dict], None] | None = None) -> FitResult:
    """Train ``model`` (built by ``task.build``) on ``train``, validating on ``val`` every epoch.

    ``state_path``: the training state, rewritten atomically after every epoch. ``resume``:
    continue from it when it exists and was made with the same maths-relevant settings (a
    fresh start, with a warning, otherwise). ``metrics_csv`` / ``live_dir``: per-epoch CSV /
    dvclive folder. ``position``: the progress bar's line (runs side by side). ``on_epoch_end``
    is called with each epoch's row after its state is saved (tests use it to interrupt).
    Returns with the best epoch's weights loaded into ``model``. The caller seeds the model's
    initialisation (``seed_everything(config.seed)`` before ``task.build``).
    """
    # Settings, device, data.
    config.checked()
    device = select_device(config.device)
    amp = config.amp and device.type == "cuda"
    if len(train) == 0 or len(val) == 0:
        raise PipelineError(f"training needs data in both splits; got {len(train)} train, {len(val)} val")
    train, val = train.to(device), val.to(device)
    model.to(device, memory_format=torch.channels_last)  # the batches' layout; faster on a CPU (docs/experiments.md)

    # The budget and the optimization.
    steps_per_epoch = len(_epoch_batches(task, train, config, 0))
    epochs = config.run_epochs(steps_per_epoch)
    optimizer = make_optimizer(model, config)
    opt = _Optimization(optimizer, lambda s: lr_factor(s, steps_per_epoch, config),
                        torch.amp.GradScaler(device.type, enabled=amp))

    # Bookkeeping: continue from the saved state when it is this run's.
    book = RunBook(task.name, _fingerprint(task, config), state_path, metrics_csv=metrics_csv, live_dir=live_dir)
    best = Best(weights=cpu_copy(model.state_dict()))
    epoch, bad_epochs, stopped = 0, 0, False
    state = book.resume(resume)
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load(state)
        set_rng_states(state["rng"])
        epoch, bad_epochs, stopped = state["epoch"], state["bad_epochs"], state["stopped"]
        best = Best(state["best_val_loss"], state["best_epoch"], state["best_model"])

    # Epochs: train, validate, keep the best, save the state.
    with book.running(epochs * steps_per_epoch, epoch * steps_per_epoch, "batch", progress, f"train {task.name}",
                      position), \
            torch_threads(config.threads), fused_layers(model, config.fused_kernels and device.type == "cpu"):
        while epoch < epochs and not stopped:
            epoch += 1
            train_metrics, lr = _train_epoch(task, model, train, config, epoch, opt, amp, book)
            val_metrics = evaluate(task, model, val, config, epoch=epoch, amp=amp)
            row = {"epoch": epoch, "train_loss": train_metrics.pop("loss"), "val_loss": val_metrics.pop("loss")}
            row.update({f"train_{k}": v for k, v in train_metrics.items()})
            row.update({f"val_{k}": v for k, v in val_metrics.items()})
            row["lr"] = lr  # no wall-clock time in the history: a re-run must write the same file
            bad_epochs = 0 if best.offer(row["val_loss"], epoch, model) else bad_epochs + 1
            stopped = bool(config.early_stopping) and bad_epochs >= config.early_stopping
            book.record(row)
            book.save(model, **opt.state(), rng=rng_states(), epoch=epoch, best_val_loss=best.value,
                      best_epoch=best.index, bad_epochs=bad_epochs, best_model=best.weights, stopped=stopped)
            book.show(epoch=epoch, train=f"{row['train_loss']:.4f}", val=f"{row['val_loss']:.4f}")
            log.debug("%s epoch %d: train %.5f val %.5f", task.name, epoch, row["train_loss"], row["val_loss"])
            if stopped:
                log.info("%s: early stop after epoch %d (best %d)", task.name, epoch, best.index)
            if on_epoch_end is not None:
                on_epoch_end(row)

    # The weights to return: the best epoch's, or the last one's.
    history = book.history
    if config.keep == "last" and history:
        best = Best(history[-1]["val_loss"], history[-1]["epoch"], cpu_copy(model.state_dict()))
    model.load_state_dict(best.weights)
    return FitResult(best_epoch=best.index, best_val_loss=best.value, epochs_run=len(history),
                     steps_run=len(history) * steps_per_epoch, stopped_early=stopped,
                     history=history, state_path=book.state_path, best_state=best.weights)


def _epoch_batches(task: Task, data: PatchData, config: TrainConfig, epoch: int) -> list[np.ndarray]:
    """One epoch's index batches: one pass over the data; with a step budget as many passes as
    keep the run to about ``BUDGET_EPOCHS`` epochs, so a small label fraction is not validated
    (and checkpointed) after every few steps."""
    rng = epoch_rng(config.seed, epoch)
    batches = list(task.batches(data.labels_np, config.batch_size, rng))
    if config.steps and batches:
        for _ in range(math.ceil(config.steps / (BUDGET_EPOCHS * len(batches))) - 1):
            batches += task.batches(data.labels_np, config.batch_size, rng)
    if config.max_batches_per_epoch:
        batches = batches[:config.max_batches_per_epoch]
    return batches
