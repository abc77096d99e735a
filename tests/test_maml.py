"""Stage maml and command adapt on synthetic detector patches: what they write, that meta-training
through the stage is deterministic and resumes exactly, that adapt improves a held-out condition."""

from __future__ import annotations

import csv
import json

import numpy as np
import pandas as pd
import pytest
import torch
from test_meta_learning import TINY

from pipeline import schema, store
from pipeline.errors import InputError, ParamsError, PipelineError
from pipeline.limits import problems_of
from pipeline.maml import adapt, maml_stage
from pipeline.meta_learning import CSV_COLUMNS, MamlParams
from pipeline.models import BallDetector, load_checkpoint, load_into_detector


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
