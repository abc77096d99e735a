"""MAML over deployment conditions and few-shot adaptation: evidence that it works, not only that it runs."""

from __future__ import annotations

import csv
import json

import numpy as np
import pandas as pd
import pytest
import torch
from torch import nn
from torch.func import functional_call

from pipeline import schema, store
from pipeline.errors import InputError, ParamsError, PipelineError
from pipeline.limits import problems_of
from pipeline.maml import (
    CSV_COLUMNS,
    MamlParams,
    adapt,
    adaptable_names,
    draw_balanced,
    episode_loss,
    inner_loop,
    leaf_params,
    maml_stage,
    meta_train,
)
from pipeline.models import BallDetector, DetectionTask, ModelConfig, load_checkpoint, load_into_detector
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


# --------------------------------------------------------------------------------------------
# The stage and adapt on synthetic detector patches (8x8): per condition a background and a
# ball colour, and no-ball patches holding a disc of another condition's ball colour.

CONDITIONS = {"indoor": ((90, 150, 90), (250, 250, 250)), "dusk": ((40, 60, 40), (220, 120, 40)),
              "outdoor_sun": ((160, 210, 120), (240, 60, 200)), "white_balance": ((90, 110, 200), (40, 230, 250))}


def detector_table(per_condition: int = 96, seed: int = 0) -> tuple[pd.DataFrame, np.ndarray]:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:8, 0:8] + 0.5
    rows, splits = [], []
    names = list(CONDITIONS)
    for c, (name, (background, ball)) in enumerate(CONDITIONS.items()):
        distractor = CONDITIONS[names[(c + 1) % len(names)]][1]
        for i in range(per_condition):
            label = int(i % 3 == 0)
            img = np.clip(rng.normal(background, 12, (8, 8, 3)), 0, 255)
            cx, cy, r = rng.uniform(2.5, 5.5), rng.uniform(2.5, 5.5), rng.uniform(1.5, 2.5)
            img[(xx - cx) ** 2 + (yy - cy) ** 2 < r * r] = ball if label else distractor
            frame = f"{name}_f{i // 4}"
            rows.append({"patch_id": f"{name}_{i}", "frame_id": frame, "source": name, "camera": "upper",
                         "condition": name, "label": label, "kind": "positive" if label else "hard",
                         "x": cx / 8 if label else np.nan, "y": cy / 8 if label else np.nan,
                         "r": r / 8 if label else np.nan, "cut_by_border": False, "window_x": 0.0, "window_y": 0.0,
                         "window_size": 8.0, "origin": "refined", "size": 8, "pixels": img.astype(np.uint8).tobytes()})
            splits.append(("train", "train", "val", "test")[(i // 4) % 4])  # whole frames per split
    return pd.DataFrame(rows), np.array(splits)


def write_splits(directory, table, splits):
    directory.mkdir(parents=True, exist_ok=True)
    store.write_table(directory / "patches.parquet", table, schema.PATCHES)
    table[["patch_id", "frame_id", "condition", "label"]].assign(group=table["source"], split=splits).to_csv(
        directory / "manifest.csv", index=False)
    return directory


def stage_params(**kw) -> MamlParams:
    values = dict(model=dict(TINY), meta_iterations=12, meta_batch=2, support=8, query=8, inner_steps=2,
                  inner_lr=0.1, outer_lr=3e-3, val_every=4, val_episodes=1, checkpoint_every=3,
                  holdout=["white_balance"])
    return MamlParams(**{**values, **kw})


@pytest.fixture(scope="module")
def splits_dir(tmp_path_factory):
    table, splits = detector_table()
    return write_splits(tmp_path_factory.mktemp("splits"), table, splits)


def test_stage_writes_the_initialisation_curves_and_report(splits_dir, tmp_path):
    out = tmp_path / "maml.pt"
    result = maml_stage(splits_dir, out, tmp_path / "curves.csv", tmp_path / "curves.png", stage_params(),
                        report_json=tmp_path / "report.json", progress=False)
    checkpoint = load_checkpoint(out)
    assert checkpoint.kind == "maml" and checkpoint.extra["inner_steps"] == 2 and checkpoint.extra["inner_lr"] == 0.1
    assert checkpoint.extra["holdout"] == ["white_balance"] and checkpoint.config.patch_size == 8
    report = load_into_detector(BallDetector(checkpoint.config), checkpoint)
    assert not report.missing and not report.mismatched and not report.unexpected
    rows = list(csv.DictReader(open(tmp_path / "curves.csv")))
    assert list(rows[0]) == CSV_COLUMNS and len(rows) == 12
    assert [r["iteration"] for r in rows if r["val_post"]] == ["4", "8", "12"]
    assert (tmp_path / "curves.png").stat().st_size > 1000 and not (tmp_path / "maml.state.pt").exists()
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["condition_source"] == "metadata"
    roles = {t["name"]: (t["role"], t["patches"]["train"], t["balls"]["train"]) for t in saved["tasks"]}
    assert roles["white_balance"] == ("holdout", 48, 16) and roles["indoor"] == ("meta-train", 48, 16)
    assert "white_balance" in result.summary() and "held out" in result.summary()


def test_meta_training_is_deterministic_and_resumes_exactly(splits_dir, tmp_path, monkeypatch):
    class Interrupt(Exception):
        pass

    def stop_at_7(row):
        if row["iteration"] == 7:
            raise Interrupt

    params = stage_params(first_order=True, inner_layers="heads")
    whole = [maml_stage(splits_dir, tmp_path / f"{n}.pt", tmp_path / f"{n}.csv", None, params, progress=False)
             for n in ("a", "b")]
    assert whole[0].meta.history[-1]["post_query_loss"] == whole[1].meta.history[-1]["post_query_loss"]
    a, b = load_checkpoint(tmp_path / "a.pt"), load_checkpoint(tmp_path / "b.pt")
    assert all(torch.equal(v, b.extractor_state[k]) for k, v in a.extractor_state.items())

    # Interrupted after iteration 7 (state saved at 6), resumed: the same initialisation.
    import pipeline.maml as maml_mod

    original = maml_mod.meta_train
    monkeypatch.setattr(maml_mod, "meta_train", lambda *a, **k: original(*a, **k, on_iteration_end=stop_at_7))
    with pytest.raises(Interrupt):
        maml_stage(splits_dir, tmp_path / "c.pt", tmp_path / "c.csv", None, params, progress=False)
    monkeypatch.setattr(maml_mod, "meta_train", original)
    assert len(pd.read_csv(tmp_path / "c.csv")) == 7 and (tmp_path / "c.state.pt").exists()
    resumed = maml_stage(splits_dir, tmp_path / "c.pt", tmp_path / "c.csv", None, params, resume=True,
                         progress=False)
    assert resumed.meta.iterations_run == 6
    c = load_checkpoint(tmp_path / "c.pt")
    assert all(torch.equal(v, c.extractor_state[k]) for k, v in a.extractor_state.items())
    assert all(torch.equal(v, c.heads_state[k]) for k, v in a.heads_state.items())
    # No wall-clock column: a resumed run writes the very bytes an uninterrupted one does.
    assert (tmp_path / "a.csv").read_bytes() == (tmp_path / "c.csv").read_bytes()


def test_adapt_improves_a_condition_held_out_of_meta_training(splits_dir, tmp_path, capsys):
    init = tmp_path / "maml.pt"
    maml_stage(splits_dir, init, tmp_path / "curves.csv", None, stage_params(meta_iterations=30), progress=False)
    result = adapt(init, splits_dir, tmp_path / "adapted.pt", condition="white_balance", shots=16, steps=10,
                   lr=0.3)
    with capsys.disabled():
        print("\n" + result.summary())
    assert result.shots == 16 and result.shot_balls == 8 and result.eval_patches == 48 and result.eval_balls == 16
    assert result.after["loss"] < 0.6 * result.before["loss"] and result.after["f1"] > result.before["f1"] + 0.3
    adapted = load_checkpoint(tmp_path / "adapted.pt")
    assert adapted.kind == "adapted" and adapted.extra["condition"] == "white_balance"
    assert adapted.metrics["after_loss"] == pytest.approx(result.after["loss"])
    assert len(adapted.extra["shot_patch_ids"]) == 16
    assert all(pid.startswith("white_balance_") for pid in adapted.extra["shot_patch_ids"])

    # A plain patches folder: every patch is the condition; the shots' frames are held out.
    table, _ = detector_table()
    plain = tmp_path / "plain"
    plain.mkdir()
    store.write_table(plain / "patches.parquet", table[table["condition"] == "dusk"], schema.PATCHES)
    other = adapt(init, plain, tmp_path / "plain.pt", shots=8, steps=3)
    assert other.condition == "dusk" and other.eval_patches + other.shots <= 96 and other.eval_patches >= 96 - 8 * 4


def test_bad_inputs_give_clear_errors(splits_dir, tmp_path):
    init = tmp_path / "maml.pt"
    maml_stage(splits_dir, init, tmp_path / "c.csv", None, stage_params(meta_iterations=1), progress=False)
    with pytest.raises(InputError, match=r"no condition 'mars' \(known: \['dusk', 'indoor'"):
        adapt(init, splits_dir, tmp_path / "x.pt", condition="mars")
    with pytest.raises(PipelineError, match="48 patches, too few for 64"):
        adapt(init, splits_dir, tmp_path / "x.pt", condition="dusk", shots=64)
    with pytest.raises(InputError, match="neither a split folder"):
        adapt(init, tmp_path, tmp_path / "x.pt")
    with pytest.raises(InputError, match="no such checkpoint"):
        adapt(tmp_path / "missing.pt", splits_dir, tmp_path / "x.pt", condition="dusk")
    with pytest.raises(PipelineError, match="too few for support 40 \\+ query 16"):
        maml_stage(splits_dir, tmp_path / "m.pt", tmp_path / "m.csv", None, stage_params(support=40, query=16),
                   progress=False)
    with pytest.raises(ParamsError, match=r"maml.holdout: unknown condition\(s\) \['mars'\]"):
        maml_stage(splits_dir, tmp_path / "m.pt", tmp_path / "m.csv", None, stage_params(holdout=["mars"]),
                   progress=False)
    problems = problems_of(MamlParams(inner_layers="some", meta_batch=0, ball_fraction=2, model={"depth": 3}))
    assert len(problems) == 4
    with pytest.raises(ParamsError, match="maml.inner_layers"):
        MamlParams(inner_layers="some").checked()
