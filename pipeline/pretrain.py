"""Stage ``pretrain@<task>``: self-supervised pretraining of the feature extractor on one pretext task.

Input: the split stage's folder (``patches.parquet`` in the PATCHES schema and ``manifest.csv``
with patch_id, ..., label, split). The task trains on the train split and the unlabelled pool
(frames nobody reviewed, cut around their pseudo-labels) and validates on val (the triplet task's
classes are the ball / no-ball labels; the other tasks ignore labels).
Output: the checkpoint (pipeline.models format, kind = task name: extractor + pretext head),
the per-epoch curves CSV, a dvclive folder, and a PNG of inputs, targets and predictions.

Settings: the ``pretext`` section of params.yaml names the tasks (one DVC stage each) and holds
each task's keyword arguments; a task's mapping may hold ``train:`` overrides of the ``train``
section, e.g. ``triplet: {margin: 0.2, train: {epochs: 8}}``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from pipeline.checkpoints import save_checkpoint
from pipeline.errors import ParamsError, PipelineError
from pipeline.limits import problems_of
from pipeline.models import FeatureExtractor, ModelConfig, split_state
from pipeline.params import build, build_checked, load_section
from pipeline.pretext import TASKS
from pipeline.study import PretextParams, label_free_pool, load_splits
from pipeline.training import FitResult, PatchData, TrainConfig, fit, seed_everything, select_device

log = logging.getLogger(__name__)

@dataclass
class PretrainConfig:
    """Everything one pretext run needs, resolved from params (see :func:`load_config`)."""

    task: str
    task_params: dict = field(default_factory=dict)
    train: TrainConfig = field(default_factory=TrainConfig)
    model: ModelConfig = field(default_factory=ModelConfig)

    def validate(self) -> list[str]:
        return [f"train.{p}" for p in problems_of(self.train)] + self.task_problems()

    def task_problems(self) -> list[str]:
        """The task's own problems (validate() without the train settings')."""
        if self.task not in TASKS:
            return [f"task: unknown task {self.task!r} (known: {sorted(TASKS)})"]
        try:
            TASKS[self.task](**self.task_params)
        except (TypeError, ValueError) as e:
            return [f"{self.task}: bad task settings {self.task_params} ({e})"]
        return []

    def build_task(self):
        return TASKS[self.task](**self.task_params)

    def to_dict(self) -> dict:
        return {"task": self.task, "task_params": self.task_params, "train": asdict(self.train),
                "model": self.model.to_dict()}


def load_config(params_path: str | Path, task: str, train_overrides: dict | None = None) -> PretrainConfig:
    """The ``pretext`` and ``train`` sections of ``params_path`` resolved for ``task``; every
    problem reported at once as a ParamsError."""
    pretext = build(PretextParams, load_section(params_path, "pretext"), "pretext")
    if task not in TASKS:
        raise ParamsError(f"unknown pretext task {task!r} (known: {sorted(TASKS)})")
    task_section = getattr(pretext, task, None)
    task_section = dict(task_section) if isinstance(task_section, dict) else {}
    overrides = task_section.pop("train", {}) or {}
    if not isinstance(overrides, dict):
        raise ParamsError(f"pretext.{task}.train: must be a mapping of train settings, got {overrides!r}")
    values = {**load_section(params_path, "train"), **overrides,
              **{k: v for k, v in (train_overrides or {}).items() if v is not None}}
    train, problems = build_checked(TrainConfig, values, "train")
    config = PretrainConfig(task=task, task_params=task_section, train=train, model=pretext.model_config())
    problems += [f"pretext.{p}" for p in config.task_problems()]  # build_checked listed the train ones
    if problems:
        raise ParamsError(problems)
    return config


@dataclass
class PretrainResult:
    task: str
    fit: FitResult
    train_patches: int
    val_patches: int
    seconds: float

    def summary(self) -> str:
        f = self.fit
        stop = ", stopped early" if f.stopped_early else ""
        return (f"pretrain {self.task}: {f.epochs_run} epochs on {self.train_patches} patches "
                f"(val {self.val_patches}) in {self.seconds:.0f} s{stop}; best val loss {f.best_val_loss:.5f} "
                f"at epoch {f.best_epoch}")


def default_state_path(out_checkpoint: Path) -> Path:
    return out_checkpoint.with_name(out_checkpoint.stem + ".state.pt")


def pretrain(splits_dir: str | Path, task_name: str, out_checkpoint: str | Path, metrics_csv: str | Path,
             figure_png: str | Path, config: PretrainConfig, resume: bool = False, progress: bool = True, *,
             live_dir: str | Path | None = None, state_path: str | Path | None = None,
             keep_state: bool = False, data: PatchData | None = None) -> PretrainResult:
    """Train ``task_name`` on the train split and the unlabelled pool, validate on val; write
    checkpoint, CSV and figure.

    The per-epoch training state (``state_path``, default ``<checkpoint stem>.state.pt`` beside
    the checkpoint) is what ``resume`` continues from; it is deleted after a successful run
    unless ``keep_state``, so a later ``--resume`` only ever continues an interrupted run.
    ``data`` skips reading ``splits_dir`` (tests, notebooks).
    """
    started = time.perf_counter()
    if config.task != task_name:
        config = replace(config, task=task_name)
    problems = config.validate()
    if problems:
        raise ParamsError(problems)
    out_checkpoint = Path(out_checkpoint)
    state_path = Path(state_path) if state_path else default_state_path(out_checkpoint)
    data = data if data is not None else load_splits(splits_dir)
    if data.size != config.model.patch_size:
        config = replace(config, model=replace(config.model, patch_size=data.size))
    train, val = label_free_pool(data), data.split("val")
    task = config.build_task()
    for name, part in (("train", train), ("val", val)):
        if len(part) == 0:
            raise PipelineError(f"pretrain {task_name}: the {name} split of {splits_dir} is empty")
        if task_name == "triplet" and len(np.unique(part.labels_np)) < 2:
            raise PipelineError(f"pretrain triplet: the {name} split needs ball and no-ball patches")

    seed_everything(config.train.seed)
    model = task.build(FeatureExtractor(config.model))
    device = select_device(config.train.device)
    train, val = train.to(device), val.to(device)
    result = fit(task, model, train, val, config.train, state_path=state_path, metrics_csv=metrics_csv,
                 live_dir=live_dir, resume=resume, progress=progress)

    extractor_state, heads_state = split_state(model)
    best = {k: v for k, v in result.best_metrics.items() if k not in ("epoch", "seconds", "lr")}
    save_checkpoint(out_checkpoint, kind=task.name, extractor_state=extractor_state, heads_state=heads_state,
                    config=config.model, metrics=best,
                    extra={"task_params": config.task_params, "train": asdict(config.train),
                           "best_epoch": result.best_epoch, "epochs_run": result.epochs_run,
                           "stopped_early": result.stopped_early, "train_patches": len(train),
                           "val_patches": len(val)})
    figure(task, model, val, figure_png, seed=config.train.seed)
    if not keep_state:
        state_path.unlink(missing_ok=True)
    return PretrainResult(task_name, result, len(train), len(val), time.perf_counter() - started)


# --------------------------------------------------------------------------------------------
# The figure


def _pick(labels: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Up to ``n`` indices, half balls and half not where possible, in a seeded order."""
    rng = np.random.default_rng(seed)
    balls, others = np.flatnonzero(labels == 1), np.flatnonzero(labels != 1)
    k = min(len(balls), n // 2)
    chosen = np.concatenate([rng.permutation(balls)[:k], rng.permutation(others)[:n - k]])
    return np.sort(chosen)


def _image(t: torch.Tensor) -> np.ndarray:
    """[C, S, S] in 0..1 -> [S, S, 3] (grey for one channel) for imshow."""
    a = t.detach().float().cpu().clamp(0, 1).permute(1, 2, 0).numpy()
    return np.repeat(a, 3, axis=2) if a.shape[2] == 1 else a


def figure(task, model: torch.nn.Module, data: PatchData, path: str | Path, seed: int = 0, n: int = 8) -> None:
    """Inputs, targets and predictions of a few validation patches (the triplet task: a 2-D PCA
    of the validation embeddings coloured by class, beside a few of its patches)."""
    from pipeline.plots import plt, save

    model.eval()
    labels = data.labels_np
    if task.name == "triplet":
        index = _pick(labels, min(len(data), 2000), seed)
        with torch.no_grad():
            emb = torch.cat([model(data.batch(index[i:i + 512])[0]).float().cpu()
                             for i in range(0, len(index), 512)]).numpy()
        centred = emb - emb.mean(0)
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        xy = centred @ vt[:2].T
        fig, ax = plt.subplots(figsize=(5.5, 5))
        for value, name, colour in ((0, "no ball", "tab:green"), (1, "ball", "tab:red")):
            m = labels[index] == value
            ax.scatter(xy[m, 0], xy[m, 1], s=6, alpha=0.6, c=colour, label=f"{name} ({int(m.sum())})")
        ax.set_xlabel("PC 1")
        ax.set_ylabel("PC 2")
        ax.set_title("triplet embedding of the validation patches (PCA)")
        ax.legend()
        save(fig, path)
        return

    index = _pick(labels, min(n, len(data)), seed)
    images, batch_labels = data.batch(index)
    with torch.no_grad():
        outputs = model(images)
    targets = task.targets(images, batch_labels)
    rows: list[tuple[str, list[np.ndarray]]] = [("original", [_image(im.float() / 255) for im in images])]
    if "rgb" in targets:
        from pipeline.pretext import grayscale

        gray = grayscale(images) / 255
        rows += [("input (gray)", [_image(g) for g in gray]), ("colorised", [_image(o) for o in outputs])]
    else:
        key = next(iter(targets))
        rows += [(f"target ({key})", [_image(t) for t in targets[key]]), ("predicted", [_image(o) for o in outputs])]
    fig, axes = plt.subplots(len(rows), len(index), figsize=(1.3 * len(index), 1.4 * len(rows)), squeeze=False)
    for r, (title, ims) in enumerate(rows):
        for c, im in enumerate(ims):
            ax = axes[r][c]
            ax.imshow(im, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(title, fontsize=8)
            if r == 0:
                ax.set_title("ball" if labels[index[c]] == 1 else "no ball", fontsize=7)
    fig.suptitle(f"{task.name}: validation patches", fontsize=9)
    save(fig, path)
