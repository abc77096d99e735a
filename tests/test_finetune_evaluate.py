"""Stages finetune and evaluate: nested label subsets, initialisations, the study's aggregation,
and the evaluate command on a labelled image folder."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from synthetic import synthetic_splits

from pipeline import imaging
from pipeline.errors import InputError
from pipeline.evaluate import evaluate, evaluate_images
from pipeline.metrics import interval
from pipeline.finetune import FinetuneConfig, chosen_run, finetune, nested_subsets
from pipeline.hard_negatives import as_patch_data
from pipeline.models import ModelConfig, load_checkpoint
from pipeline.patchset import PatchesConfig
from pipeline.pretrain import PretrainConfig, pretrain
from pipeline.labels import RefineConfig
from pipeline.study import HardNegativesConfig, label_free_pool, load_splits
from pipeline.training import TrainConfig

FAST = TrainConfig(epochs=2, batch_size=16, max_batches_per_epoch=3)



def test_label_subsets_are_nested_stratified_and_seeded():
    labels = np.array([1] * 30 + [0] * 70)
    subsets = nested_subsets(labels, [0.1, 0.5, 1.0], seed=3)
    assert set(subsets[0.1]) <= set(subsets[0.5]) <= set(subsets[1.0]) == set(range(100))
    assert (labels[subsets[0.1]] == 1).sum() == 3 and (labels[subsets[0.1]] == 0).sum() == 7
    assert np.array_equal(nested_subsets(labels, [0.1], seed=3)[0.1], subsets[0.1])
    assert not np.array_equal(nested_subsets(labels, [0.1], seed=4)[0.1], subsets[0.1])


def test_interval_is_a_student_t_interval():
    i = interval([1.0, 2.0, 3.0])
    assert (i["mean"], i["sd"], i["n"]) == (2.0, 1.0, 3)
    assert math.isclose(i["hi"] - i["mean"], 4.303 / math.sqrt(3))
    assert interval([0.5])["n"] == 1 and math.isnan(interval([0.5])["lo"])


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """Fine-tuned models from random and an edge checkpoint, two seeds, two fractions."""
    root = tmp_path_factory.mktemp("study")
    splits = synthetic_splits(root / "splits", n=96)
    pretrain(splits, "edge", root / "pretext" / "edge.pt", root / "edge.csv", root / "edge.png",
             PretrainConfig(task="edge", train=FAST), progress=False)
    config = FinetuneConfig(inits=["random", "edge"], seeds=[0, 1], label_fractions=[0.5, 1.0])
    for init in config.inits:
        finetune(splits, init, config.seeds, root / "models" / init, root / "curves" / init,
                 config, FAST, ModelConfig(), pretext_dir=root / "pretext", progress=False)
    return root, config


def test_finetune_writes_a_model_and_curve_per_fraction(study):
    root, _ = study
    ckpt = load_checkpoint(root / "models" / "edge" / "edge-1-0.5.pt")
    assert ckpt.kind == "detector" and ckpt.heads_state
    assert ckpt.extra["init"]["init"] == "edge" and ckpt.extra["init"]["transferred"] > 0
    assert ckpt.extra["seed"] == 1 and ckpt.extra["label_fraction"] == 0.5
    full = load_checkpoint(root / "models" / "edge" / "edge-1-1.pt")
    assert ckpt.extra["train_patches"] < full.extra["train_patches"]
    assert (root / "curves" / "random" / "random-0-1.csv").read_text().startswith("epoch,")


def test_the_final_model_learns_from_every_final_split(study, tmp_path):
    root, _ = study
    config = FinetuneConfig(inits=["random"], seeds=[0], label_fractions=[0.5, 1.0])
    [run] = finetune(root / "splits", "random", [0], tmp_path / "m", tmp_path / "c", config, FAST, ModelConfig(),
                     progress=False, final=True)
    ckpt = load_checkpoint(tmp_path / "m" / "final.pt")
    only_train = load_checkpoint(root / "models" / "random" / "random-0-1.pt").extra
    assert run.name == "final" and ckpt.extra["splits"] == ["train", "val", "test"]
    assert only_train["splits"] == ["train"] and run.train_patches == 96 > only_train["train_patches"]
    assert FinetuneConfig(final_splits=["val", "test"]).validate()[0].startswith("final_splits: the train split")


def test_the_unlabelled_pool_is_pretrained_on_and_fine_tuned_on_only_with_pseudo_labels(tmp_path):
    splits = synthetic_splits(tmp_path / "splits", n=96)
    manifest = pd.read_csv(splits / "manifest.csv")
    train = manifest.index[manifest["split"] == "train"]
    pool = train[(np.arange(len(train)) // 2) % 2 == 0]  # whole (ball, no-ball) pairs: both classes stay in train
    manifest.loc[pool, "split"] = "unlabelled"
    manifest.to_csv(splits / "manifest.csv", index=False)
    counts = manifest["split"].value_counts()
    assert len(label_free_pool(load_splits(splits))) == counts["train"] + counts["unlabelled"]
    result = pretrain(splits, "edge", tmp_path / "edge.pt", tmp_path / "edge.csv", tmp_path / "edge.png",
                      PretrainConfig(task="edge", train=FAST), progress=False)
    assert result.train_patches == counts["train"] + counts["unlabelled"] and result.val_patches == counts["val"]
    labelled = counts["train"] + counts["val"] + counts["test"]
    for pseudo in (False, True):
        config = FinetuneConfig(inits=["random"], seeds=[0], label_fractions=[0.5, 1.0], pseudo_labels=pseudo)
        half, whole = finetune(splits, "random", [0], tmp_path / f"m{pseudo}", tmp_path / "c", config, FAST,
                               ModelConfig(), progress=False)
        [final] = finetune(splits, "random", [0], tmp_path / f"f{pseudo}", tmp_path / "c", config, FAST,
                           ModelConfig(), progress=False, final=True)
        added = counts["unlabelled"] if pseudo else 0  # the whole pool at every fraction
        assert whole.train_patches == counts["train"] + added and half.train_patches < whole.train_patches
        assert half.train_patches - added == len(nested_subsets(
            load_splits(splits).split("train").labels_np, [0.5], 0)[0.5])
        assert final.train_patches == labelled + added
        extra = load_checkpoint(tmp_path / f"m{pseudo}" / "random-0-1.pt").extra
        assert (extra["train_patches"], extra["pseudo_labelled_patches"]) == (counts["train"], added)


def test_the_final_model_trains_on_each_rounds_hard_negatives(study, tmp_path):
    root, _ = study
    config = FinetuneConfig(hard_negatives=HardNegativesConfig(rounds=2))
    seen = []

    def miner(detector, round_):
        seen.append((type(detector).__name__, round_, id(detector)))
        patches = np.full((5, 32, 32, 3), 40 * round_, np.uint8)
        return as_patch_data(patches, ["f"] * 5, round_)

    [run] = finetune(root / "splits", "random", [0], tmp_path / "m", tmp_path / "c", config, FAST, ModelConfig(),
                     progress=False, final=True, miner=miner)
    assert [s[:2] for s in seen] == [("BallDetector", 1), ("BallDetector", 2)]
    assert seen[0][2] != seen[1][2]  # each round trains a model afresh from the initialisation
    assert run.hard_negatives == [5, 5] and run.train_patches == 96 + 10
    extra = load_checkpoint(tmp_path / "m" / "final.pt").extra
    assert extra["hard_negatives"]["mined"] == [5, 5] and extra["train_patches"] == 96
    assert (tmp_path / "c" / "final-hard2.csv").is_file()
    assert not list(tmp_path.glob(".m.*state*"))  # every round's resume state cleaned up
    # the study's runs never mine; the final one must be given the frames to mine
    with pytest.raises(ValueError, match="needs a miner"):
        finetune(root / "splits", "random", [0], tmp_path / "m2", tmp_path / "c2", config, FAST, ModelConfig(),
                 progress=False, final=True)


def test_chosen_run_reads_evaluates_choice(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"best": {"init": "maml", "run": "maml-2-1", "checkpoint": "x.pt"}}))
    assert chosen_run(path) == ("maml", 2)
    path.write_text(json.dumps({"runs": []}))
    with pytest.raises(InputError, match=r"results\.json: no chosen run"):
        chosen_run(path)


def test_a_missing_initialisation_names_its_stage(study, tmp_path):
    root, config = study
    with pytest.raises(InputError, match=r"maml\.pt: no checkpoint for initialisation 'maml'"):
        finetune(root / "splits", "maml", [0], tmp_path / "m", tmp_path / "c", config, FAST, ModelConfig(),
                 pretext_dir=root / "pretext", progress=False)


def test_evaluate_aggregates_over_seeds_and_picks_the_best_by_val_loss(study):
    root, config = study
    runs = [(i, s, f) for i in config.inits for s in config.seeds for f in config.label_fractions]
    result = evaluate(root / "splits", root / "models", runs)
    r = result.results
    assert len(r["runs"]) == 8
    assert set(r["summary"]) == {"0.5", "1"} and set(r["summary"]["1"]) == {"random", "edge"}
    f1s = [x["test"]["f1"] for x in r["runs"] if x["init"] == "edge" and x["fraction"] == 1.0]
    assert math.isclose(r["summary"]["1"]["edge"]["f1"]["mean"], float(np.mean(f1s)))
    diff = r["vs_random"]["1"]["edge"]["loss"]
    paired = [a["test"]["loss"] - b["test"]["loss"] for a in r["runs"] for b in r["runs"]
              if a["init"] == "edge" and b["init"] == "random" and a["seed"] == b["seed"]
              and a["fraction"] == b["fraction"] == 1.0]
    assert math.isclose(diff["mean"], float(np.mean(paired)))
    val = {i: np.mean([x["val"]["loss"] for x in r["runs"] if x["init"] == i and x["fraction"] == 1.0])
           for i in config.inits}
    assert r["best"]["init"] == min(val, key=val.get)
    assert r["protocol"]["test_patches"] == 24 and r["protocol"]["balls"] == 12
    assert len(result.predictions) == 8 * 48 and set(result.predictions["split"]) == {"val", "test"}
    with pytest.raises(InputError, match="fine-tuned models are missing"):
        evaluate(root / "splits", root / "models", [("triplet", 0, 1.0)])


def test_evaluate_command_on_a_labelled_image_folder(study, tmp_path):
    root, _ = study
    images, labels = tmp_path / "images", tmp_path / "labels"
    images.mkdir()
    labels.mkdir()
    yy, xx = np.mgrid[0:240, 0:320]
    for i, (cx, cy, r) in enumerate([(100, 120, 12), (200, 60, 20)]):
        img = np.zeros((240, 320, 3), np.uint8) + np.array([40, 140, 50], np.uint8)
        img[(xx - cx) ** 2 + (yy - cy) ** 2 < r * r] = 235
        (images / f"shot_{i}.png").write_bytes(imaging.encode_compressed(img, "png"))
        (labels / f"shot_{i}.txt").write_text(f"0 {cx / 320} {cy / 240} {2 * r / 320} {2 * r / 240}\n")
    scores = evaluate_images(root / "models" / "edge" / "edge-0-1.pt", images, labels, PatchesConfig(),
                             RefineConfig(), fmt="yolo")
    config = PatchesConfig()
    assert scores["frames"] == 2 and scores["protocol"]["balls"] == 2 * config.positives_per_ball
    assert scores["protocol"]["test_patches"] == 2 * (config.positives_per_ball + config.negatives_per_frame)
    assert 0 <= scores["f1"] <= 1 and "map_70_95" in scores and "per_condition" in scores
    with pytest.raises(InputError, match="holds yolo annotations, not coco"):
        evaluate_images(root / "models" / "edge" / "edge-0-1.pt", images, labels, PatchesConfig(), RefineConfig(),
                        fmt="coco")
