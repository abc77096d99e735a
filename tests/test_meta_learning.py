"""MAML over tasks: evidence that it works, not only that it runs (a meta-learned initialisation
adapts better than joint training, the meta-gradient matches finite differences), and the episodes' draws."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn
from torch.func import functional_call

from pipeline.errors import PipelineError
from pipeline.meta_learning import (
    MamlParams,
    adaptable_names,
    draw_balanced,
    episode_loss,
    inner_loop,
    leaf_params,
    meta_train,
)
from pipeline.models import BallDetector, DetectionTask, ModelConfig
from pipeline.training import PatchData, seed_everything

TINY = {"channels": [4, 4, 4], "backbone_layers": 1, "classifier_hidden": [8], "regressor_hidden": [8]}


# --------------------------------------------------------------------------------------------
# A family of tasks with a known answer: uniform-colour patches, "ball" iff the colour lies on
# the positive side of a task-specific direction w_t in RGB space. Averaged over tasks the
# rule cancels out, so a jointly trained model learns nothing that helps a new task; a
# meta-learned initialisation can.


class ColourNet(nn.Module):
    """Mean colour -> MLP -> ball logit; (x, y, r) a constant (the family has no positions)."""

    def __init__(self, hidden: int = 32):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(3, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.classifier = nn.Linear(hidden, 1)

    def forward(self, images):
        x = images.float().mean((2, 3)) / 64 - 2
        return self.classifier(self.body(x))[:, 0], torch.full((len(x), 3), 0.5)


def colour_family(n_tasks: int, seed: int, n: int = 200) -> dict[str, PatchData]:
    rng = np.random.default_rng(seed)
    tasks = {}
    for t in range(n_tasks):
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        colours = rng.integers(0, 256, (n, 3))
        labels = ((colours / 255 - 0.5) @ w > 0).astype(np.int64)
        images = torch.from_numpy(np.broadcast_to(colours[:, :, None, None], (n, 3, 2, 2)).astype(np.uint8))
        xyr = torch.full((n, 3), float("nan"))
        xyr[torch.from_numpy(labels) == 1] = 0.5
        tasks[f"s{seed}t{t}"] = PatchData(images, torch.from_numpy(labels), xyr, np.array([f"p{i}" for i in range(n)]),
                                          np.full(n, f"s{seed}t{t}"), np.full(n, "train"))
    return tasks


def held_out_query_loss(model, tasks, task, steps, lr, episodes=4):
    """Mean query loss after ``steps`` inner steps, over fixed support/query draws of ``tasks``."""
    rng = np.random.default_rng(5)
    posts = []
    for data in tasks.values():
        for _ in range(episodes):
            s, q = draw_balanced(data.labels_np, (16, 32), 0.5, rng)
            _, post, _ = episode_loss(model, leaf_params(model), adaptable_names(model), task, data.batch(s),
                                      data.batch(q), steps, lr, differentiable=False)
            posts.append(post.item())
    return float(np.mean(posts))


def test_maml_init_adapts_better_than_joint_training_and_random(capsys):
    params = MamlParams(meta_iterations=100, meta_batch=4, support=16, query=32, inner_steps=3, inner_lr=0.3,
                        outer_lr=3e-3, reg_weight=0.0, val_every=0)
    train, held_out = colour_family(20, seed=1), colour_family(10, seed=2)
    task = DetectionTask(reg_weight=0.0)
    seed_everything(0)
    random_init = ColourNet()
    maml_init, joint_init = ColourNet(), ColourNet()
    maml_init.load_state_dict(random_init.state_dict())
    joint_init.load_state_dict(random_init.state_dict())

    meta_train(maml_init, train, {}, params)

    # Joint (multi-task, non-meta) training: the same number of patches seen, the same optimizer.
    pool_images = torch.cat([d.images for d in train.values()])
    pool_labels = {"label": torch.cat([d.labels for d in train.values()]),
                   "xyr": torch.cat([d.xyr for d in train.values()])}
    optimizer = torch.optim.Adam(joint_init.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    for _ in range(params.meta_iterations * params.meta_batch):
        index = torch.from_numpy(rng.integers(0, len(pool_images), 48))
        images = pool_images[index]
        loss, _ = task.loss(joint_init(images), task.targets(images, {k: v[index] for k, v in pool_labels.items()}))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    losses = {name: held_out_query_loss(model, held_out, task, params.inner_steps, params.inner_lr)
              for name, model in (("maml", maml_init), ("joint", joint_init), ("random", random_init))}
    with capsys.disabled():
        print(f"\nheld-out query loss after {params.inner_steps} steps: "
              + ", ".join(f"{k} {v:.4f}" for k, v in losses.items()))
    assert losses["maml"] < 0.6 * losses["joint"] and losses["maml"] < 0.6 * losses["random"], losses


# --------------------------------------------------------------------------------------------
# The meta-gradient against finite differences


class SmoothNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.hidden = nn.Linear(3, 5)
        self.out = nn.Linear(5, 1)

    def forward(self, x):
        return self.out(torch.tanh(self.hidden(x)))[:, 0]


def _meta_objective(model, names, xs, ys, xq, yq, first_order=False):
    def loss(out, y):
        return ((out - y) ** 2).mean()

    def objective(params):
        adapted = inner_loop(model, params, names, lambda out: loss(out, ys), xs, 2, 0.4, first_order=first_order)
        return loss(functional_call(model, adapted, (xq,)), yq)

    return objective


def _flat(grads):
    return torch.cat([g.reshape(-1) for g in grads])


def test_second_order_meta_gradient_matches_finite_differences(capsys):
    torch.manual_seed(0)
    model = SmoothNet().double()
    xs, xq = torch.randn(8, 3, dtype=torch.float64), torch.randn(12, 3, dtype=torch.float64)
    w = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    ys, yq = torch.sin(xs @ w), torch.sin(xq @ w)
    names = adaptable_names(model)
    params = leaf_params(model)
    second = _flat(torch.autograd.grad(_meta_objective(model, names, xs, ys, xq, yq)(params), list(params.values())))
    first = _flat(torch.autograd.grad(_meta_objective(model, names, xs, ys, xq, yq, first_order=True)(params),
                                      list(params.values())))
    objective = _meta_objective(model, names, xs, ys, xq, yq)
    eps, fd = 1e-6, []
    for name, value in params.items():
        for i in range(value.numel()):
            plus, minus = dict(params), dict(params)
            step = torch.zeros_like(value).view(-1)
            step[i] = eps
            plus[name] = (value.detach() + step.view_as(value)).requires_grad_()
            minus[name] = (value.detach() - step.view_as(value)).requires_grad_()
            fd.append((objective(plus).item() - objective(minus).item()) / (2 * eps))
    fd = torch.tensor(fd, dtype=torch.float64)
    error = float((second - fd).norm() / fd.norm())
    first_order_gap = float((first - fd).norm() / fd.norm())
    with capsys.disabled():
        print(f"\nmeta-gradient vs central differences ({fd.numel()} parameters): second-order relative error "
              f"{error:.2e}, first-order {first_order_gap:.2e}")
    assert error < 1e-5
    assert first_order_gap > 1e-2  # the second-order term is really there (and matters)


class DoubleDetectionTask(DetectionTask):
    """The detector loss with float64 targets (DetectionTask casts them to float32, which would
    round the loss to float32 and swamp a finite difference)."""

    def targets(self, images, labels):
        targets = super().targets(images, labels)
        return {**targets, "label": targets["label"].double(), "xyr": targets["xyr"].double()}


def test_detector_meta_gradient_matches_a_directional_difference():
    """The same check through the real detector (separable convs, GroupNorm, pools) and its loss."""
    torch.manual_seed(1)
    model = BallDetector(ModelConfig.from_dict({**TINY, "patch_size": 8})).double()
    task = DoubleDetectionTask()
    images = torch.rand(12, 3, 8, 8, dtype=torch.float64) * 255
    labels = {"label": torch.arange(12) % 2, "xyr": torch.rand(12, 3, dtype=torch.float64) * 0.5 + 0.25}
    support = images[:4], {k: v[:4] for k, v in labels.items()}
    query = images[4:], {k: v[4:] for k, v in labels.items()}
    names = adaptable_names(model)

    def objective(params):
        return episode_loss(model, params, names, task, support, query, 2, 0.1)[1]

    params = leaf_params(model)
    grads = torch.autograd.grad(objective(params), list(params.values()))
    direction = {n: torch.randn_like(p) for n, p in params.items()}
    analytic = sum((g * direction[n]).sum() for n, g in zip(params, grads)).item()
    eps = 1e-6
    shifted = [objective({n: (p.detach() + s * eps * direction[n]).requires_grad_() for n, p in params.items()}).item()
               for s in (1, -1)]
    numeric = (shifted[0] - shifted[1]) / (2 * eps)
    assert analytic == pytest.approx(numeric, rel=1e-5)


# --------------------------------------------------------------------------------------------
# Episodes


def test_balanced_draws():
    labels = np.array([1] * 10 + [0] * 90)
    support, query = draw_balanced(labels, (8, 16), 0.5, np.random.default_rng(0))
    assert labels[support].sum() == 4 and labels[query].sum() == 6  # drawn in turn: the query gets the 6 left
    assert not set(support) & set(query) and len(support) == 8 and len(query) == 16
    (only,) = draw_balanced(np.array([1] * 20 + [0] * 20), (16,), 0.5, np.random.default_rng(0))
    assert np.array([1] * 20 + [0] * 20)[only].sum() == 8
    (filled,) = draw_balanced(np.array([1] * 12 + [0] * 2), (10,), 0.5, np.random.default_rng(0))
    assert len(filled) == 10 and len(set(filled)) == 10
    natural = [draw_balanced(labels, (8, 16), (0.5, None), np.random.default_rng(i))[1] for i in range(50)]
    assert 0.5 < np.mean([labels[q].sum() for q in natural]) < 2  # the query keeps the share left: 16 * 6/92
    with pytest.raises(PipelineError, match="too few for 8 \\+ 16 = 24"):
        draw_balanced(labels[:20], (8, 16), 0.5, np.random.default_rng(0), "task 'x'")
