"""MAML over tasks of patches: episodes, the inner loop (meta-training's and adaptation's), meta-training.

Meta-training (Finn et al. 2017). Per meta-iteration ``meta_batch`` tasks (without replacement
where there are enough); per task a support and a disjoint query set drawn from its train-split
patches: the support ``ball_fraction`` balls where the task has enough of them (as adapt's
shots are), the query by default a plain random draw (``query_ball_fraction: null``), so the
objective is the loss at the condition's own share of balls (~10 % in the demo) - a balanced
query would teach an initialisation whose adapted prior is off by that much. From the
shared initialisation θ, ``inner_steps`` plain SGD steps (``inner_lr``) on the detector loss
(BCE + L1 on x, y, r: :class:`pipeline.models.DetectionTask`) of the support set give θ'_t;
the outer loss is the query loss at θ'_t averaged over the tasks, minimised over θ by Adam
(``outer_lr``). The inner steps run through ``torch.func.functional_call`` on a dict of
tensors and ``torch.autograd.grad(create_graph=not first_order)``: second-order MAML by
default (the meta-gradient includes the Hessian-vector terms of the inner steps), first-order
MAML (FOMAML: the inner gradients treated as constants) with ``first_order: true``.
``inner_layers: heads`` adapts only the classifier and regressor in the inner loop (ANIL,
Raghu et al. 2020); the outer step still updates everything.

Normalisation. The detector defaults to GroupNorm, which keeps no running statistics: a
support set of 16 patches, a query set and a deployed robot all normalise alike, and the
functional inner loop has no buffers to carry. When the model config says ``norm: batch``,
every forward of meta-training and adaptation (support, query, and adapt's evaluation) runs in
training mode, i.e. with the statistics of the batch at hand - transductive, as in the
original MAML; the running averages BatchNorm keeps are updated but never used here.

Validation is a fixed protocol: ``val_episodes`` support/query draws per val-split task, made
once from the seed; every ``val_every`` iterations the pre- and post-adaptation query loss on
them. The initialisation kept is the one with the lowest post-adaptation validation loss (the
last one when there is no validation task). Iteration ``i`` draws its tasks and episodes from
a generator seeded with (seed, i), so a run resumed from its state (written atomically every
``checkpoint_every`` iterations) continues exactly as an uninterrupted one; on the CPU the two
end bit-identical.

Learned per-layer inner learning rates (Meta-SGD) are not implemented.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.func import functional_call

from pipeline.bookkeeping import Best, RunBook, cpu_copy
from pipeline.conditions import CONDITION_SOURCES
from pipeline.errors import ParamsError, PipelineError
from pipeline.limits import problems_of, setting
from pipeline.models import DetectionTask, ModelConfig
from pipeline.models.task import Task
from pipeline.optimizer import AdamW
from pipeline.training import PatchData, epoch_rng, select_device

INNER_LAYERS = ("all", "heads")
CSV_COLUMNS = ["iteration", "pre_query_loss", "post_query_loss", "val_pre", "val_post"]
# Settings a resumed run may change: they do not change the maths on the CPU.
_RESUMABLE_CHANGES = ("device", "threads", "progress")

Params = dict[str, torch.Tensor]


@dataclass
class MamlParams:
    """``maml`` section of params.yaml; here, beside ``meta_train``, which reads most of it."""

    init: str = "random"  # random, or a checkpoint (e.g. models/pretext/edge.pt) loaded into the detector
    model: dict = field(default_factory=dict)  # ModelConfig overrides for init random (a checkpoint brings its own)
    # auto: the condition metadata when present, else k-means; or metadata / kmeans
    conditions: str = setting("auto", choices=CONDITION_SOURCES)
    n_conditions: int = setting(4, ge=1)  # k of the k-means fallback
    holdout: list[str] = field(default_factory=list)  # conditions left out of meta-training (for adapt)
    meta_iterations: int = setting(50, ge=1)
    meta_batch: int = setting(3, ge=1)  # tasks per meta-iteration (drawn without replacement where there are enough)
    support: int = setting(16, ge=1)  # patches per support set
    query: int = setting(32, ge=1)  # patches per query set
    # share of balls in a support set (and adapt's shots), where a task has enough
    ball_fraction: float = setting(0.5, ge=0, le=1)
    # the same for query sets; null: the task's own share (as deployed)
    query_ball_fraction: float | None = setting(None, ge=0, le=1)
    inner_steps: int = setting(1, ge=1)  # K
    # default steps of the adapt command from this initialisation (MAML tests with more too)
    adapt_steps: int = setting(5, ge=1)
    inner_lr: float = setting(0.02, ge=0, finite=True)  # SGD step of the inner loop
    # all, or heads (ANIL: classifier + regressor adapt, the extractor is shared)
    inner_layers: str = setting("all", choices=INNER_LAYERS)
    first_order: bool = False  # true: FOMAML (no second-order terms)
    outer_lr: float = setting(1e-3, ge=0, finite=True)  # Adam
    grad_clip: float = setting(10.0, ge=0, finite=True)  # max norm of the meta-gradient; 0 = off
    reg_weight: float = setting(1.0, ge=0, finite=True)  # weight of the (x, y, r) L1 term of the detector loss
    val_every: int = setting(10, ge=0)  # iterations between validations (and the last iteration); 0 = never
    val_episodes: int = setting(2, ge=1)  # fixed support/query draws per validation task
    checkpoint_every: int = setting(10, ge=0)  # iterations between saved meta-training states (and the last one)
    seed: int = setting(0, ge=0)
    device: str = setting("auto", choices=("auto", "cpu", "cuda"))
    threads: int = setting(1, ge=0)  # torch CPU threads; support sets of 16 gain nothing from more; 0 = torch's default

    def validate(self) -> list[str]:
        known = {f.name for f in fields(ModelConfig)}
        return [f"model.{k}: unknown model setting (known: {sorted(known)})" for k in self.model if k not in known]

    def checked(self) -> MamlParams:
        problems = problems_of(self)
        if problems:
            raise ParamsError([f"maml.{p}" for p in problems])
        return self


# --------------------------------------------------------------------------------------------
# Episodes


def draw_balanced(labels: np.ndarray, sizes: tuple[int, ...], fraction: float | None | tuple[float | None, ...],
                  rng: np.random.Generator, what: str = "task") -> list[np.ndarray]:
    """Disjoint index sets of the given sizes from patches with these labels, drawn in turn.

    ``fraction`` (one for all sets, or one per set): the share of balls in a set where enough
    are left (else every ball left, the rest no-ball patches, or balls where those run short);
    None: a plain random draw, i.e. the patches' own share of balls."""
    total = sum(sizes)
    if total > len(labels):
        raise PipelineError(f"{what}: {len(labels)} patches, too few for {' + '.join(map(str, sizes))} = {total} "
                            "(lower maml.support / maml.query or --shots)")
    fractions = fraction if isinstance(fraction, tuple) else (fraction,) * len(sizes)
    balls = list(rng.permutation(np.flatnonzero(labels == 1)))
    others = list(rng.permutation(np.flatnonzero(labels != 1)))
    out = []
    for n, f in zip(sizes, fractions):
        if f is None:
            pool = np.array(balls + others, dtype=np.int64)
            chosen = set(rng.choice(pool, n, replace=False).tolist())
            take_balls = [i for i in balls if i in chosen]
        else:
            want = min(round(f * n), len(balls))
            want = max(want, n - len(others))  # too few no-ball patches: more balls instead
            take_balls = balls[:want]
        k = len(take_balls)
        taken = set(take_balls)
        take_others = others[:n - k]
        balls = [i for i in balls if i not in taken]
        others = others[n - k:]
        out.append(np.sort(np.array(take_balls + take_others, dtype=np.int64)))
    return out


# --------------------------------------------------------------------------------------------
# The inner loop (one function for meta-training and adaptation)


def adaptable_names(model: nn.Module, inner_layers: str = "all") -> list[str]:
    """Parameter names the inner loop adapts: all, or (ANIL) everything outside ``model.extractor``."""
    names = [n for n, p in model.named_parameters() if p.requires_grad]
    if inner_layers == "all":
        return names
    if inner_layers != "heads":
        raise PipelineError(f"inner_layers: must be one of {list(INNER_LAYERS)}, got {inner_layers!r}")
    if not hasattr(model, "extractor"):
        raise PipelineError("inner_layers heads needs a model with an .extractor (the detector)")
    return [n for n in names if not n.startswith("extractor.")]


def inner_loop(model: nn.Module, params: Params, names: list[str], loss_fn: Callable[[object], torch.Tensor],
               inputs: torch.Tensor, steps: int, lr: float, *, first_order: bool = False,
               differentiable: bool = True) -> Params:
    """``steps`` SGD steps of ``loss_fn(model(inputs))`` on the parameters ``names`` of ``params``
    (the model run with ``functional_call`` on them); returns the adapted parameter dict.

    ``differentiable``: the result stays a function of ``params`` (meta-training): with
    ``first_order`` False through the inner gradients too (``create_graph=True``, second order),
    with ``first_order`` True only through the identity path (FOMAML). ``differentiable`` False:
    plain fine-tuning (adaptation, validation); pass leaf tensors that require grad."""
    params = dict(params)
    create_graph = differentiable and not first_order
    for _ in range(steps):
        loss = loss_fn(functional_call(model, params, (inputs,)))
        grads = torch.autograd.grad(loss, [params[n] for n in names], create_graph=create_graph,
                                    allow_unused=True, materialize_grads=True)
        for n, g in zip(names, grads):
            if not create_graph:
                g = g.detach()
            new = params[n] - lr * g
            params[n] = new if differentiable else new.detach().requires_grad_()
    return params


def episode_loss(model: nn.Module, params: Params, names: list[str], task: Task, support, query, steps: int,
                 lr: float, *, first_order: bool = False, differentiable: bool = True
                 ) -> tuple[torch.Tensor, torch.Tensor, Params]:
    """(query loss before adaptation (no graph), query loss after ``steps`` inner steps on the
    support set (a function of ``params`` when ``differentiable``), adapted parameters).
    ``support`` / ``query``: (images, labels) as ``PatchData.batch`` gives them."""
    (xs, ls), (xq, lq) = support, query
    ts, tq = task.targets(xs, ls), task.targets(xq, lq)
    with torch.no_grad():
        pre = task.loss(functional_call(model, params, (xq,)), tq)[0]
    adapted = inner_loop(model, params, names, lambda out: task.loss(out, ts)[0], xs, steps, lr,
                         first_order=first_order, differentiable=differentiable)
    if differentiable:
        post = task.loss(functional_call(model, adapted, (xq,)), tq)[0]
    else:
        with torch.no_grad():
            post = task.loss(functional_call(model, adapted, (xq,)), tq)[0]
    return pre, post, adapted


def leaf_params(model: nn.Module) -> Params:
    """Detached copies of the model's parameters that require grad (the start of an adaptation)."""
    return {n: p.detach().clone().requires_grad_() for n, p in model.named_parameters()}


# --------------------------------------------------------------------------------------------
# Meta-training


@dataclass
class MetaResult:
    history: list[dict]
    best_iteration: int  # 1-based; the last iteration when there is no validation
    best_val_post: float  # nan without validation
    iterations_run: int  # by this call (0 when a finished run was resumed)
    state_path: Path | None
    seconds: float

    @property
    def final(self) -> dict:
        return self.history[-1] if self.history else {}


def _val_episodes(tasks: Mapping[str, PatchData], params: MamlParams) -> list[tuple[str, np.ndarray, np.ndarray]]:
    rng = epoch_rng(params.seed, 0, 3)
    out = []
    for name, data in tasks.items():
        for _ in range(params.val_episodes):
            s, q = draw_balanced(data.labels_np, (params.support, params.query),
                                 (params.ball_fraction, params.query_ball_fraction), rng, f"validation task {name!r}")
            out.append((name, s, q))
    return out


def validate_tasks(model, task, names, val_tasks, episodes, params: MamlParams) -> tuple[float, float]:
    """Mean (pre, post) adaptation query loss over the fixed validation episodes."""
    pres, posts = [], []
    for name, s, q in episodes:
        data = val_tasks[name]
        pre, post, _ = episode_loss(model, leaf_params(model), names, task, data.batch(s), data.batch(q),
                                    params.inner_steps, params.inner_lr, differentiable=False)
        pres.append(pre.item())
        posts.append(post.item())
    return float(np.mean(pres)), float(np.mean(posts))


def _fingerprint(params: MamlParams, extra: dict) -> dict:
    settings = {k: v for k, v in asdict(params).items() if k not in _RESUMABLE_CHANGES}
    return json.loads(json.dumps({"maml": settings, **extra}))


def meta_train(model: nn.Module, train_tasks: Mapping[str, PatchData], val_tasks: Mapping[str, PatchData],
               params: MamlParams, *, task: Task | None = None, state_path: str | Path | None = None,
               metrics_csv: str | Path | None = None, live_dir: str | Path | None = None, resume: bool = False,
               progress: bool = False, fingerprint_extra: dict | None = None,
               on_iteration_end: Callable[[dict], None] | None = None) -> MetaResult:
    """Meta-train ``model``'s parameters (in place) over ``train_tasks`` (name -> patches of that
    task's train split); validate on ``val_tasks``. Returns with the kept initialisation (lowest
    validation post-adaptation loss, else the last) loaded into ``model``.

    ``task``: loss and targets (default ``DetectionTask(params.reg_weight)``); ``model`` any
    module whose outputs ``task.loss`` takes. ``state_path``: the meta-training state (every
    ``checkpoint_every`` iterations), ``resume`` continues from it when its settings match.
    ``on_iteration_end``: called with each row after its state is saved (tests interrupt with it).
    """
    params.checked()
    started = time.perf_counter()
    task = task or DetectionTask(params.reg_weight)
    if not train_tasks:
        raise PipelineError("meta-training needs at least one task")
    for name, data in train_tasks.items():
        if len(data) < params.support + params.query:
            raise PipelineError(f"task {name!r}: {len(data)} train patches, too few for support {params.support} "
                                f"+ query {params.query} (lower maml.support / maml.query)")
    val_tasks = {n: d for n, d in val_tasks.items() if len(d) >= params.support + params.query}
    device = select_device(params.device)
    train_tasks = {n: d.to(device) for n, d in train_tasks.items()}
    val_tasks = {n: d.to(device) for n, d in val_tasks.items()}
    model.to(device).train()  # BatchNorm, where configured: batch statistics throughout (transductive)
    names = adaptable_names(model, params.inner_layers)
    task_names = sorted(train_tasks)
    episodes = _val_episodes(val_tasks, params)
    optimizer = AdamW(model.parameters(), lr=params.outer_lr)  # Adam: no weight decay
    book = RunBook("maml", _fingerprint(params, {"tasks": {n: len(d) for n, d in sorted(train_tasks.items())},
                                                 **(fingerprint_extra or {})}),
                   state_path, row="iteration", metrics_csv=metrics_csv, csv_columns=CSV_COLUMNS,
                   live_dir=live_dir, kind="maml")
    best = Best(weights=cpu_copy(model.state_dict()))
    start = 0
    state = book.resume(resume)
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        start = state["iteration"]
        best = Best(state["best_val"], state["best_iteration"], state["best_model"])

    with book.running(params.meta_iterations, start, "it", progress):
        for it in range(start + 1, params.meta_iterations + 1):
            rng = epoch_rng(params.seed, it)
            batch = rng.choice(len(task_names), params.meta_batch, replace=params.meta_batch > len(task_names))
            optimizer.zero_grad()
            params_now = dict(model.named_parameters())
            pres, posts = [], []
            for t in batch:
                data = train_tasks[task_names[t]]
                s, q = draw_balanced(data.labels_np, (params.support, params.query),
                                     (params.ball_fraction, params.query_ball_fraction), rng, f"task {task_names[t]!r}")
                pre, post, _ = episode_loss(model, params_now, names, task, data.batch(s), data.batch(q),
                                            params.inner_steps, params.inner_lr, first_order=params.first_order)
                if not math.isfinite(post.item()):
                    raise PipelineError(f"meta-training diverged: query loss {post.item()} at iteration {it} "
                                        f"(task {task_names[t]!r}); lower maml.inner_lr or maml.outer_lr")
                (post / len(batch)).backward()  # accumulate: one task's graph alive at a time
                pres.append(pre.item())
                posts.append(post.item())
            if params.grad_clip:
                nn.utils.clip_grad_norm_(model.parameters(), params.grad_clip)
            optimizer.step()
            row = {"iteration": it, "pre_query_loss": float(np.mean(pres)), "post_query_loss": float(np.mean(posts))}
            last = it == params.meta_iterations
            if episodes and params.val_every and (it % params.val_every == 0 or last):
                row["val_pre"], row["val_post"] = validate_tasks(model, task, names, val_tasks, episodes, params)
                best.offer(row["val_post"], it, model)
            book.record(row)
            if last or (params.checkpoint_every and it % params.checkpoint_every == 0):
                book.save(model, optimizer=optimizer.state_dict(), iteration=it, best_val=best.value,
                          best_iteration=best.index, best_model=best.weights)
            book.advance(pre=f"{row['pre_query_loss']:.3f}", post=f"{row['post_query_loss']:.3f}")
            if on_iteration_end is not None:
                on_iteration_end(row)
    history = book.history
    if not episodes or not math.isfinite(best.value):
        best = Best(math.inf, len(history), cpu_copy(model.state_dict()))
    model.load_state_dict(best.weights)
    return MetaResult(history, best.index, best.value if math.isfinite(best.value) else math.nan,
                      len(history) - start, book.state_path, time.perf_counter() - started)
