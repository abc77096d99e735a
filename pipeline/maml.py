"""Stage ``maml`` and command ``adapt``: MAML over deployment conditions, and few-shot adaptation.

Tasks are deployment conditions (:mod:`pipeline.conditions`: the patches' metadata, or colour
clusters of their frames), meta-trained on the train split and the unlabelled pool (frames nobody
reviewed, with their pseudo-labels).

Meta-training, its validation, and the inner loop adapt runs too: :mod:`pipeline.meta_learning`.

Output: ``models/pretext/maml.pt`` in the pretext checkpoints' format (kind ``maml``: the
detector's extractor + heads, and the inner-loop settings in ``extra``), the curves CSV
(iteration, pre_query_loss, post_query_loss, val_pre, val_post; the val cells are
empty between validations), a PNG of the curves and, optionally, a JSON report with the task
list and its sizes.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from torch import nn
from torch.func import functional_call

from pipeline.bookkeeping import torch_threads
from pipeline.checkpoints import save_checkpoint
from pipeline.conditions import TaskInfo, assign_conditions, task_table, tasks_by_condition
from pipeline.errors import InputError, ParamsError, PipelineError
from pipeline.meta_learning import (
    MamlParams,
    MetaResult,
    Params,
    adaptable_names,
    draw_balanced,
    inner_loop,
    leaf_params,
    meta_train,
)
from pipeline.models import (
    BallDetector,
    DetectionTask,
    ModelConfig,
    load_checkpoint,
    load_into_detector,
    split_state,
)
from pipeline.models.task import Task
from pipeline.patchset import read_patches
from pipeline.store import write_json
from pipeline.study import label_free_pool, load_splits
from pipeline.training import PatchData, seed_everything, select_device

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------
# The stage


def load_config(params_path: str | Path, overrides: dict | None = None) -> MamlParams:
    """The ``maml`` section of ``params_path`` (+ overrides, None = not given), checked. Its
    ``model`` overrides the study's model (``pretext.model``), so that meta-learning from random
    starts from the detector every other initialisation has."""
    from pipeline.params import load_section, stage_config

    params = stage_config(MamlParams, params_path, "maml", overrides)  # build ran validate()
    try:
        study_model = load_section(params_path, "pretext").get("model")
    except ParamsError:  # not a mapping: the pretext stages report it
        study_model = None
    params.model = {**(study_model if isinstance(study_model, dict) else {}), **params.model}
    return params


def build_detector(params: MamlParams, patch_size: int) -> tuple[BallDetector, dict]:
    """(seeded detector, init report): random, or a checkpoint's weights in a detector of its config."""
    seed_everything(params.seed)
    if params.init == "random":
        try:
            config = ModelConfig(**{**params.model, "patch_size": patch_size})
        except (TypeError, ValueError) as e:
            raise ParamsError(f"maml.model: {e}") from None
        return BallDetector(config), {"init": "random"}
    checkpoint = load_checkpoint(params.init)
    config = checkpoint.config
    if config.patch_size != patch_size:
        raise InputError(params.init, f"checkpoint for {config.patch_size}-pixel patches, the data has {patch_size}")
    if params.model and any(getattr(config, k) != v for k, v in params.model.items()):
        log.warning("maml.model %s ignored: the initialisation %s brings its own config", params.model, params.init)
    detector = BallDetector(config)
    report = load_into_detector(detector, checkpoint)
    log.info("maml init %s (%s): %s", params.init, checkpoint.kind, report.summary())
    return detector, {"init": str(params.init), "init_kind": checkpoint.kind, "transfer": report.summary(),
                      "transferred": len(report.transferred), "missing": len(report.missing)}


@dataclass
class MamlStageResult:
    tasks: list[TaskInfo]
    condition_source: str
    meta: MetaResult
    init: dict
    seconds: float

    def report(self) -> dict:
        final = self.meta.final
        best = next((r for r in self.meta.history if r["iteration"] == self.meta.best_iteration), final)
        return {"condition_source": self.condition_source, "tasks": [t.to_dict() for t in self.tasks],
                "init": self.init, "iterations": len(self.meta.history), "best_iteration": self.meta.best_iteration,
                "val_pre": best.get("val_pre"), "val_post": best.get("val_post"),
                "train_pre_final": final.get("pre_query_loss"), "train_post_final": final.get("post_query_loss")}

    def summary(self) -> str:
        r = self.report()
        tasks = ", ".join(f"{t.name} ({t.patches.get('train', 0)} patches, {t.balls.get('train', 0)} balls"
                          f"{', held out' if t.role == 'holdout' else ''})" for t in self.tasks)
        val = (f"; val query loss {r['val_pre']:.4f} -> {r['val_post']:.4f} after adaptation"
               if r["val_post"] is not None else "")
        return (f"maml: {r['iterations']} meta-iterations over {self.condition_source} tasks [{tasks}] in "
                f"{self.seconds:.0f} s{val} (kept iteration {r['best_iteration']})")


def maml_stage(splits_dir: str | Path, out_checkpoint: str | Path, metrics_csv: str | Path,
               figure_png: str | Path | None, params: MamlParams, *, report_json: str | Path | None = None,
               resume: bool = False, progress: bool = True, live_dir: str | Path | None = None,
               state_path: str | Path | None = None, keep_state: bool = False,
               data: PatchData | None = None, table: pd.DataFrame | None = None) -> MamlStageResult:
    """Stage ``maml``: tasks from the split folder, meta-training, checkpoint + CSV + PNG (+ JSON).

    The meta-training state (default ``<checkpoint stem>.state.pt``) is deleted after a
    successful run unless ``keep_state``. ``data`` / ``table`` skip reading ``splits_dir``."""
    started = time.perf_counter()
    params.checked()
    out_checkpoint = Path(out_checkpoint)
    state_path = Path(state_path) if state_path else out_checkpoint.with_name(out_checkpoint.stem + ".state.pt")
    data = data if data is not None else load_splits(splits_dir)
    if len(data) == 0:
        raise PipelineError(f"maml: no patches in {splits_dir}")
    data, source = assign_conditions(data, params.conditions, params.n_conditions, params.seed,
                                     table if table is not None else lambda: read_patches(splits_dir))
    known = sorted(set(data.conditions.tolist()))
    unknown = [h for h in params.holdout if h not in known]
    if unknown:
        raise ParamsError(f"maml.holdout: unknown condition(s) {unknown} (the data has {known})")
    tasks = task_table(data, params.holdout)
    kept = data.subset(~np.isin(data.conditions, params.holdout))
    train_tasks = {n: d for n, d in tasks_by_condition(label_free_pool(kept)).items()}
    val_tasks = tasks_by_condition(kept.split("val"))
    if not train_tasks:
        raise PipelineError(f"maml: no train-split patches outside the held-out conditions {params.holdout}")
    if len(train_tasks) < 2:
        log.warning("maml: a single meta-training task (%s): MAML degenerates to fine-tuning", list(train_tasks))
    for name in set(val_tasks) - {n for n, d in val_tasks.items() if len(d) >= params.support + params.query}:
        log.warning("maml: validation task %r has %d patches, fewer than support + query: not validated on",
                    name, len(val_tasks[name]))
    for t in tasks:
        log.info("maml task %s (%s): patches %s, balls %s", t.name, t.role, t.patches, t.balls)

    with torch_threads(params.threads):
        model, init = build_detector(params, data.size)
        meta = meta_train(model, train_tasks, val_tasks, params, state_path=state_path, metrics_csv=metrics_csv,
                          live_dir=live_dir, resume=resume, progress=progress,
                          fingerprint_extra={"init": init, "model": model.config.to_dict()})
    result = MamlStageResult(tasks, source, meta, init, time.perf_counter() - started)
    report = result.report()
    extractor_state, heads_state = split_state(model)
    save_checkpoint(out_checkpoint, kind="maml", extractor_state=extractor_state, heads_state=heads_state,
                    config=model.config,
                    metrics={k: report[k] for k in ("val_pre", "val_post", "train_pre_final", "train_post_final")
                             if report[k] is not None},
                    extra={"inner_lr": params.inner_lr, "inner_steps": params.inner_steps,
                           "adapt_steps": params.adapt_steps,
                           "inner_layers": params.inner_layers, "first_order": params.first_order,
                           "support": params.support, "query": params.query, "condition_source": source,
                           "tasks": [t.to_dict() for t in tasks], "holdout": list(params.holdout), **init,
                           "best_iteration": meta.best_iteration, "iterations": len(meta.history),
                           "params": asdict(params)})
    if figure_png is not None:
        figure(meta.history, figure_png, title=f"MAML ({'first' if params.first_order else 'second'} order, "
                                               f"K={params.inner_steps}, inner {params.inner_layers})")
    if report_json is not None:
        write_json(report_json, report)
    if not keep_state:
        state_path.unlink(missing_ok=True)
    return result


def figure(history: list[dict], path: str | Path, title: str = "MAML") -> None:
    """Pre- and post-adaptation query loss per meta-iteration (train tasks: thin lines and a
    running mean; validation tasks: markers)."""
    from pipeline.plots import plt, save

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    it = np.array([r["iteration"] for r in history])
    for key, colour, label in (("pre_query_loss", "tab:grey", "before adaptation"),
                               ("post_query_loss", "tab:blue", "after adaptation")):
        y = np.array([r[key] for r in history])
        ax.plot(it, y, color=colour, alpha=0.3, linewidth=0.8)
        w = max(1, min(10, len(y) // 5))
        if len(y):
            smooth = np.convolve(y, np.ones(w) / w, mode="valid")
            ax.plot(it[w - 1:], smooth, color=colour, label=f"train tasks, {label}")
    val = [r for r in history if "val_post" in r]
    if val:
        ax.plot([r["iteration"] for r in val], [r["val_pre"] for r in val], "s--", color="tab:grey", ms=4,
                label="val tasks, before")
        ax.plot([r["iteration"] for r in val], [r["val_post"] for r in val], "o--", color="tab:orange", ms=4,
                label="val tasks, after")
    ax.set_xlabel("meta-iteration")
    ax.set_ylabel("query loss (BCE + L1)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    save(fig, path)


# --------------------------------------------------------------------------------------------
# Command adapt


def f1_score(logits: torch.Tensor, labels: torch.Tensor) -> float:
    """F1 of the ball class at probability 0.5 (logit 0); 0 when there is neither a ball nor a detection."""
    pred, truth = logits > 0, labels > 0.5
    tp = int((pred & truth).sum())
    fp, fn = int((pred & ~truth).sum()), int((~pred & truth).sum())
    return 2 * tp / (2 * tp + fp + fn) if tp else 0.0


def evaluate_detector(model: nn.Module, params: Params, data: PatchData, task: Task, batch_size: int = 256
                      ) -> dict[str, float]:
    """Loss (patch-weighted mean over batches), accuracy and ball F1 of ``model`` run on ``params``."""
    logits, totals, count = [], 0.0, 0
    with torch.no_grad():
        for start in range(0, len(data), batch_size):
            index = np.arange(start, min(start + batch_size, len(data)))
            images, labels = data.batch(index)
            out = functional_call(model, params, (images,))
            loss, _ = task.loss(out, task.targets(images, labels))
            totals += loss.item() * len(index)
            count += len(index)
            logits.append(out[0])
    logits_all = torch.cat(logits)
    return {"loss": totals / max(count, 1), "f1": f1_score(logits_all, data.labels),
            "accuracy": float(((logits_all > 0) == (data.labels > 0)).float().mean())}


@dataclass
class AdaptResult:
    condition: str
    shots: int
    shot_balls: int
    eval_patches: int
    eval_balls: int
    steps: int
    lr: float
    inner_layers: str
    before: dict
    after: dict
    init: str
    out: str

    def to_dict(self) -> dict:
        return asdict(self)

    def summary(self) -> str:
        b, a = self.before, self.after
        return (f"adapt {self.condition}: {self.steps} steps (lr {self.lr:g}, {self.inner_layers}) on {self.shots} "
                f"patches ({self.shot_balls} balls); held-out {self.eval_patches} patches ({self.eval_balls} balls): "
                f"loss {b['loss']:.4f} -> {a['loss']:.4f}, F1 {b['f1']:.3f} -> {a['f1']:.3f}, "
                f"accuracy {b['accuracy']:.3f} -> {a['accuracy']:.3f}; wrote {self.out}")


def condition_data(source: str | Path, condition: str | None = None) -> tuple[PatchData, PatchData, str]:
    """(pool to draw the shots from, held-out evaluation data, condition name) of one condition.

    A split folder (manifest.csv present): the condition's patches, shots from its train split
    (all of it when it has none), evaluation on its val + test splits (the rest when those are
    empty), so whole logs separate shots from evaluation. Any other patches folder: all patches
    are the condition; evaluation on the patches of frames other than the shots' (the caller
    removes those) - returned here as the same pool twice."""
    source = Path(source)
    if (source / "manifest.csv").is_file():
        data = load_splits(source)
        known = sorted(set(data.conditions.tolist()))
        if condition is None:
            if len(known) != 1:
                raise PipelineError(f"{source} holds conditions {known}: pick one with --condition")
            condition = known[0]
        if condition not in known:
            raise InputError(source / "patches.parquet", f"no condition {condition!r} (known: {known})")
        mine = data.subset(data.conditions == condition)
        pool = mine.split("train") if (mine.splits == "train").any() else mine
        held = mine.subset(np.isin(mine.splits, ["val", "test"]))
        return pool, held, condition
    if not (source / "patches.parquet").is_file():
        raise InputError(source, "neither a split folder (manifest.csv) nor a patches folder (patches.parquet)")
    table = read_patches(source)
    data = PatchData.from_table(table, None, source / "patches.parquet")
    data = replace(data, splits=table["frame_id"].astype(str).to_numpy(str))  # frame ids, to hold out whole frames
    name = condition or (sorted(set(data.conditions.tolist())) + ["unknown"])[0]
    return data, data, name


def adapt(init: str | Path, source: str | Path, out_checkpoint: str | Path, *, condition: str | None = None,
          shots: int = 16, steps: int | None = None, lr: float | None = None, inner_layers: str | None = None,
          ball_fraction: float = 0.5, seed: int = 0, device: str = "auto", reg_weight: float = 1.0,
          threads: int = 1, data: tuple[PatchData, PatchData, str] | None = None) -> AdaptResult:
    """Meta-adaptation: ``steps`` SGD steps (the inner loop of meta-training) from the
    initialisation ``init`` on ``shots`` labelled patches of one condition (half balls where
    possible), then loss / F1 / accuracy on a held-out part of that condition before and after;
    writes the adapted detector (kind ``adapted``).

    ``steps`` / ``lr`` / ``inner_layers`` default to the settings stored in a ``maml`` checkpoint
    (``adapt_steps``, ``inner_lr``, ``inner_layers``; else 5 / 0.05 / all). ``data``: (pool, held-out, name) instead of
    ``source`` (tests)."""
    if shots < 1:
        raise PipelineError(f"--shots must be >= 1, got {shots}")
    checkpoint = load_checkpoint(init)
    extra = checkpoint.extra if checkpoint.kind == "maml" else {}
    steps = int(steps if steps is not None else extra.get("adapt_steps", extra.get("inner_steps", 5)))
    lr = float(lr if lr is not None else extra.get("inner_lr", 0.05))
    inner_layers = inner_layers or extra.get("inner_layers", "all")
    if steps < 0 or not (math.isfinite(lr) and lr >= 0):
        raise PipelineError(f"adapt: steps must be >= 0 and lr a finite number >= 0, got {steps}, {lr}")
    pool, held, name = data if data is not None else condition_data(source, condition)
    if condition is not None and name != condition:
        raise PipelineError(f"adapt: asked for condition {condition!r}, the data is {name!r}")
    rng = np.random.default_rng(seed)
    (shot_index,) = draw_balanced(pool.labels_np, (shots,), ball_fraction, rng, f"condition {name!r}")
    support = pool.subset(shot_index)
    if held is pool:  # a plain patches folder: hold out every frame the shots came from
        held = pool.subset(~np.isin(pool.splits, np.unique(support.splits)))
    if len(held) == 0:
        raise PipelineError(f"adapt: condition {name!r} has no held-out patches to evaluate on "
                            f"({len(pool)} patches, {shots} shots)")
    task = DetectionTask(reg_weight)
    dev = select_device(device)
    with torch_threads(threads):
        seed_everything(seed)
        model = BallDetector(checkpoint.config)
        report = load_into_detector(model, checkpoint)
        log.info("adapt init %s (%s): %s", init, checkpoint.kind, report.summary())
        model.to(dev).train()  # BatchNorm, where configured: batch statistics (transductive, as meta-training)
        support, held = support.to(dev), held.to(dev)
        start = leaf_params(model)
        names = adaptable_names(model, inner_layers)
        before = evaluate_detector(model, start, held, task)
        xs, ls = support.batch(np.arange(len(support)))
        ts = task.targets(xs, ls)
        adapted = inner_loop(model, start, names, lambda out: task.loss(out, ts)[0], xs, steps, lr,
                             differentiable=False)
        after = evaluate_detector(model, adapted, held, task)
        with torch.no_grad():
            for n, p in model.named_parameters():
                p.copy_(adapted[n])
    result = AdaptResult(condition=name, shots=len(support), shot_balls=int(support.labels.sum()),
                         eval_patches=len(held), eval_balls=int(held.labels.sum()), steps=steps, lr=lr,
                         inner_layers=inner_layers, before=before, after=after, init=str(init),
                         out=str(out_checkpoint))
    extractor_state, heads_state = split_state(model)
    save_checkpoint(out_checkpoint, kind="adapted", extractor_state=extractor_state, heads_state=heads_state,
                    config=model.config, metrics={**{f"before_{k}": v for k, v in before.items()},
                                                  **{f"after_{k}": v for k, v in after.items()}},
                    extra={"init": str(init), "init_kind": checkpoint.kind, "condition": name, "shots": len(support),
                           "steps": steps, "lr": lr, "inner_layers": inner_layers, "seed": seed,
                           "shot_patch_ids": support.patch_ids.tolist()})
    return result
