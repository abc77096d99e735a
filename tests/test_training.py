"""The one training loop: learning, exact resume, early stopping, the NaN guard, data loading."""

from __future__ import annotations

import csv

import numpy as np
import pandas as pd
import pytest
import torch

from pipeline.errors import PipelineError
from pipeline.limits import problems_of
from pipeline.models import DetectionTask, FeatureExtractor, ModelConfig
from pipeline.patchset import patch_pixels
from pipeline.pretext import TASKS
from pipeline.training import (
    PatchData,
    TrainConfig,
    evaluate,
    fit,
    lr_factor,
    seed_everything,
    select_device,
)

SMALL = ModelConfig(channels=(4, 8, 8), backbone_layers=3, classifier_hidden=(16,), regressor_hidden=(16,))



def tiny_data(n: int = 32, seed: int = 0) -> PatchData:
    """Smooth random tinted patches; odd ones carry a bright disc (a "ball") with its x, y, r."""
    g = torch.Generator().manual_seed(seed)
    low = torch.randint(0, 256, (n, 1, 8, 8), generator=g).float()
    images = torch.nn.functional.interpolate(low, size=32, mode="bilinear", align_corners=False)
    images = images * torch.tensor([0.4, 1.0, 0.5]).view(1, 3, 1, 1)
    labels = torch.arange(n) % 2
    yy, xx = torch.meshgrid(torch.arange(32) + 0.5, torch.arange(32) + 0.5, indexing="ij")
    xyr = torch.full((n, 3), float("nan"))
    for i in range(1, n, 2):
        cx, cy, r = (torch.rand(3, generator=g) * torch.tensor([12, 12, 4]) + torch.tensor([10, 10, 5])).tolist()
        images[i][:, (xx - cx) ** 2 + (yy - cy) ** 2 < r * r] = 240
        xyr[i] = torch.tensor([cx / 32, cy / 32, r / 32])
    images = images.round().clamp(0, 255).to(torch.uint8)
    ids = np.array([f"p{i}" for i in range(n)])
    return PatchData(images, labels, xyr, ids, np.full(n, "indoor"), np.full(n, "train"))


def make_task(name: str):
    return DetectionTask() if name == "detector" else TASKS[name]()


def run(name, config, tmp_path, data=None, val=None, **kwargs):
    seed_everything(config.seed)
    task = make_task(name)
    model = task.build(FeatureExtractor(SMALL))
    data = data or tiny_data()
    result = fit(task, model, data, val or data, config, state_path=tmp_path / "state.pt",
                 metrics_csv=tmp_path / "curves.csv", progress=False, **kwargs)
    return model, result


@pytest.mark.parametrize("name", ["detector", *sorted(TASKS)])
def test_fit_reduces_the_loss(name, tmp_path):
    data = tiny_data(16)
    config = TrainConfig(epochs=12, batch_size=16, lr=1e-2, schedule="constant", warmup_epochs=0)
    seed_everything(0)
    task = make_task(name)
    before = evaluate(task, task.build(FeatureExtractor(SMALL)), data, config)["loss"]
    _, result = run(name, config, tmp_path, data)
    assert result.best_val_loss < 0.8 * before, (before, [h["val_loss"] for h in result.history])
    assert result.epochs_run == 12 and 1 <= result.best_epoch <= 12
    rows = list(csv.DictReader(open(tmp_path / "curves.csv")))
    assert [int(r["epoch"]) for r in rows] == list(range(1, 13))
    assert {"epoch", "train_loss", "val_loss", "lr"} <= set(rows[0])
    assert "seconds" not in rows[0]  # no wall-clock time: a re-run writes the same file (dvc.lock stays put)
    if name == "triplet":
        assert "train_active_triplets" in rows[0]


class Interrupt(Exception):
    pass


def _stop_after(epoch):
    def hook(row):
        if row["epoch"] == epoch:
            raise Interrupt
    return hook


@pytest.mark.parametrize("name", ["detector", "triplet"])
def test_resume_after_interruption_is_bit_identical(name, tmp_path):
    config = TrainConfig(epochs=4, batch_size=8, lr=3e-3, warmup_epochs=1, max_batches_per_epoch=3, seed=7)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    whole, whole_result = run(name, config, tmp_path / "a", live_dir=tmp_path / "a" / "live")

    with pytest.raises(Interrupt):
        run(name, config, tmp_path / "b", on_epoch_end=_stop_after(2), live_dir=tmp_path / "b" / "live")
    assert len(pd.read_csv(tmp_path / "b" / "curves.csv")) == 2
    resumed, resumed_result = run(name, config, tmp_path / "b", resume=True, live_dir=tmp_path / "b" / "live")

    assert resumed_result.epochs_run == 4 and resumed_result.best_epoch == whole_result.best_epoch
    a, b = whole.state_dict(), resumed.state_dict()
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "a" / "curves.csv").read_bytes() == (tmp_path / "b" / "curves.csv").read_bytes()
    # dvclive's TSVs hold each epoch once (the history is replayed, not appended to).
    for d in ("a", "b"):
        tsv = pd.read_csv(tmp_path / d / "live" / "plots" / "metrics" / "val_loss.tsv", sep="\t")
        assert tsv["step"].tolist() == [0, 1, 2, 3]
    np.testing.assert_array_equal(
        pd.read_csv(tmp_path / "a/live/plots/metrics/val_loss.tsv", sep="\t")["val_loss"],
        pd.read_csv(tmp_path / "b/live/plots/metrics/val_loss.tsv", sep="\t")["val_loss"])


def test_resume_of_a_finished_run_trains_nothing_more(tmp_path):
    config = TrainConfig(epochs=2, batch_size=8, max_batches_per_epoch=2)
    first, _ = run("edge", config, tmp_path)
    again, result = run("edge", config, tmp_path, resume=True)
    assert result.epochs_run == 2
    assert all(torch.equal(v, again.state_dict()[k]) for k, v in first.state_dict().items())


def test_resume_with_other_settings_starts_afresh(tmp_path, caplog):
    run("edge", TrainConfig(epochs=2, batch_size=8, max_batches_per_epoch=2), tmp_path, on_epoch_end=None)
    changed = TrainConfig(epochs=2, batch_size=8, max_batches_per_epoch=2, lr=1e-4)
    _, result = run("edge", changed, tmp_path, resume=True)
    assert result.epochs_run == 2 and "other settings" in caplog.text


def test_early_stopping_keeps_the_best_epoch(tmp_path):
    # lr 0: the validation loss never improves on epoch 1, so training stops after 1 + patience epochs.
    config = TrainConfig(epochs=10, batch_size=8, lr=0.0, early_stopping=2, max_batches_per_epoch=2)
    _, result = run("colorization", config, tmp_path)
    assert result.stopped_early and result.epochs_run == 3 and result.best_epoch == 1


def test_nan_guard_names_epoch_and_batch(tmp_path):
    seed_everything(0)
    task = TASKS["edge"]()
    model = task.build(FeatureExtractor(SMALL))
    with torch.no_grad():
        model.decoder.net[0].weight.fill_(float("nan"))
    data = tiny_data()
    with pytest.raises(PipelineError, match=r"epoch 1, batch 1 of \d+"):
        fit(task, model, data, data, TrainConfig(epochs=2, batch_size=8), state_path=tmp_path / "s.pt", progress=False)


def test_nan_guard_midway(tmp_path):
    class Poisoned(type(TASKS["edge"]())):
        calls = 0

        def loss(self, outputs, targets):
            Poisoned.calls += 1
            loss, metrics = super().loss(outputs, targets)
            if Poisoned.calls == 3:
                loss = loss * float("inf")
                metrics = {**metrics, "loss": loss.item()}
            return loss, metrics

    task = Poisoned()
    model = task.build(FeatureExtractor(SMALL))
    data = tiny_data()
    with pytest.raises(PipelineError, match=r"training loss is (inf|nan) at epoch 1, batch 3"):
        fit(task, model, data, data, TrainConfig(epochs=1, batch_size=8), state_path=tmp_path / "s.pt", progress=False)


def test_patch_data_from_table_matches_per_row_decode():
    rng = np.random.default_rng(0)
    n, size = 5, 8
    pixels = [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(n)]
    table = pd.DataFrame({"patch_id": [f"p{i}" for i in range(n)], "label": [1, 0, 1, 0, 0],
                          "x": [0.5, np.nan, 0.4, np.nan, np.nan], "y": [0.5, np.nan, 0.6, np.nan, np.nan],
                          "r": [0.2, np.nan, 0.1, np.nan, np.nan], "condition": ["a", None, "b", "a", "a"],
                          "size": size, "pixels": [p.tobytes() for p in pixels]})
    data = PatchData.from_table(table, np.array(["train", "val", "train", "test", "val"]))
    assert data.images.shape == (n, 3, size, size) and data.images.dtype == torch.uint8
    for i, row in table.iterrows():
        np.testing.assert_array_equal(data.images[i].permute(1, 2, 0).numpy(), patch_pixels(row))
    assert torch.isnan(data.xyr[1]).all() and data.xyr[0].tolist() == pytest.approx([0.5, 0.5, 0.2])
    assert data.conditions[1] == "unknown"
    val = data.split("val")
    assert list(val.patch_ids) == ["p1", "p4"] and val.labels.tolist() == [0, 0]
    images, labels = data.batch(np.array([2, 0]))
    assert torch.equal(images[1], data.images[0]) and labels["label"].tolist() == [1, 1]


def test_config_validation_and_device():
    problems = problems_of(TrainConfig(epochs=0, schedule="step", device="tpu", lr=-1))
    assert len(problems) == 5 and any("schedule" in p for p in problems)
    with pytest.raises(PipelineError, match="train.epochs"):
        TrainConfig(epochs=0).checked()
    assert select_device("cpu").type == "cpu"
    if not torch.cuda.is_available():
        assert select_device("auto").type == "cpu"
        with pytest.raises(PipelineError, match="no CUDA"):
            select_device("cuda")


def test_schedule_warms_up_then_decays():
    config = TrainConfig(epochs=4, warmup_epochs=1, schedule="cosine")
    factors = [lr_factor(s, 10, config) for s in range(40)]
    assert factors[0] == pytest.approx(0.1) and factors[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(factors[9:], factors[10:])) and factors[-1] < 0.01
    assert lr_factor(25, 10, TrainConfig(epochs=4, warmup_epochs=0, schedule="constant")) == 1.0


def test_step_budget_trains_every_data_size_as_long(tmp_path):
    """train.steps: a quarter of the data gets the optimizer steps of all of it, and the cosine
    reaches its end at the run's last step."""
    config = TrainConfig(epochs=1, steps=24, batch_size=8, warmup_epochs=0, early_stopping=0)
    assert config.run_epochs(4) == 6 and config.run_epochs(1) == 24 and config.run_epochs(100) == 1
    assert TrainConfig(epochs=3).run_epochs(7) == 3
    runs = {n: run("detector", config, tmp_path / str(n), data=tiny_data(n))[1] for n in (32, 8)}
    assert {n: r.steps_run for n, r in runs.items()} == {32: 24, 8: 24}
    # one batch per pass: passes grouped into epochs of 2 steps, not 24 epochs of one
    assert runs[8].epochs_run == 12 and runs[32].epochs_run == 6
    assert lr_factor(23, 4, config) < 0.01 < lr_factor(12, 4, config)
    assert problems_of(TrainConfig(steps=-1)) == ["steps: must be >= 0, got -1"]


def test_fit_runs_the_fused_layers_on_the_cpu_and_they_train_as_the_pytorch_ones(tmp_path, monkeypatch):
    from pipeline.kernels import fused

    if fused.load() is None:
        pytest.skip("the fused CPU kernel cannot be built here (no C++ compiler or ninja)")
    calls = []
    for name in ("separable_forward", "decoder_forward"):
        real = getattr(fused, name)
        monkeypatch.setattr(fused, name, lambda *args, real=real, name=name: calls.append(name) or real(*args))
    config = TrainConfig(epochs=3, batch_size=8, lr=3e-3, warmup_epochs=0, max_batches_per_epoch=3)
    for sub in ("fused", "plain"):
        (tmp_path / sub).mkdir()
    _, with_kernel = run("edge", config, tmp_path / "fused")
    batches = 3 * (3 + 3)  # epochs x (train + validation batches)
    assert calls.count("separable_forward") == batches * 6  # the SMALL extractor's six layers
    assert calls.count("decoder_forward") == batches
    calls.clear()
    _, plain = run("edge", TrainConfig(**{**config.__dict__, "fused_kernels": False}), tmp_path / "plain")
    assert not calls
    # The same function and gradients, only another order of float operations.
    for a, b in zip(with_kernel.history, plain.history):
        assert a["train_loss"] == pytest.approx(b["train_loss"], rel=1e-4)
        assert a["val_loss"] == pytest.approx(b["val_loss"], rel=1e-4)
    # After fit the model holds its PyTorch layers again (MAML's second order needs them).
    model, _ = run("edge", config, tmp_path / "fused")
    assert not any(type(m).__name__.startswith("Fused") for m in model.modules())
    calls.clear()
    model(tiny_data(4).images)
    assert not calls


def test_keep_last_returns_the_last_epochs_weights(tmp_path):
    config = TrainConfig(epochs=3, batch_size=8, early_stopping=0, keep="last")
    model, result = run("detector", config, tmp_path)
    state = torch.load(tmp_path / "state.pt", weights_only=True)
    assert result.best_epoch == 3 and result.best_val_loss == result.history[-1]["val_loss"]
    assert all(torch.equal(v, state["model"][k]) for k, v in model.state_dict().items())
    assert problems_of(TrainConfig(keep="first")) == ["keep: must be one of ['best', 'last'], got 'first'"]


def test_train_threads_apply_while_fit_runs_and_are_restored_after(tmp_path):
    seen = []
    before = torch.get_num_threads()  # 1: conftest's fixture
    config = TrainConfig(epochs=1, batch_size=8, max_batches_per_epoch=1, threads=2)
    run("edge", config, tmp_path, on_epoch_end=lambda row: seen.append(torch.get_num_threads()))
    assert seen == [2] and torch.get_num_threads() == before
