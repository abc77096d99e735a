"""Limits declared with a settings field (pipeline.limits): each kind refuses the first value
past it and accepts its boundary, with the wording the stages' messages have always had; every
settings class check-params knows passes its own limits with its defaults, and the checks across
fields left in a class's validate() still run."""

from __future__ import annotations

import importlib
import math
import typing
from dataclasses import dataclass, fields, is_dataclass

import pytest

from pipeline.check import SECTIONS
from pipeline.export import ExportConfig
from pipeline.finetune import FinetuneConfig
from pipeline.labels import RefineConfig
from pipeline.limits import LIMITS, Limits, problems_of, setting
from pipeline.meta_learning import MamlParams
from pipeline.params import build_checked
from pipeline.patchset import PatchesConfig
from pipeline.prelabel import PrelabelConfig
from pipeline.pretrain import PretrainConfig
from pipeline.proposals import DetectConfig
from pipeline.simulate import SimulateConfig
from pipeline.split import SplitConfig
from pipeline.study import HardNegativesConfig, PretextParams
from pipeline.training import TrainConfig


@pytest.mark.parametrize("limits, boundary, refused, message", [
    ({"ge": 1}, 1, 0, "x: must be >= 1, got 0"),
    ({"gt": 0}, 1e-9, 0, "x: must be > 0, got 0"),
    ({"le": 5}, 5, 6, "x: must be <= 5, got 6"),
    ({"lt": 1}, 0.999, 1, "x: must be < 1, got 1"),
    ({"ge": 17, "le": 23}, 23, 24, "x: must be in 17..23, got 24"),
    ({"ge": 17, "le": 23}, 17, 16, "x: must be in 17..23, got 16"),
    ({"gt": 0, "le": 1}, 1, 0, "x: must be in (0, 1], got 0"),
    ({"ge": 0, "lt": 1}, 0, 1, "x: must be in [0, 1), got 1"),
    ({"gt": 0, "lt": 1}, 0.5, 1.0, "x: must be in (0, 1), got 1.0"),
    ({"ge": 0, "finite": True}, 0, -1e-9, "x: must be a finite number >= 0, got -1e-09"),
    ({"ge": 0, "finite": True}, 1e308, math.inf, "x: must be a finite number >= 0, got inf"),
    ({"choices": ("best", "last")}, "last", "first", "x: must be one of ['best', 'last'], got 'first'"),
    ({"choices": lambda: ["a", "b"]}, "b", "c", "x: must be one of ['a', 'b'], got 'c'"),
])
def test_each_kind_accepts_its_boundary_and_refuses_past_it(limits, boundary, refused, message):
    assert Limits(**limits).problems("x", boundary) == []
    assert Limits(**limits).problems("x", refused) == [message]


@pytest.mark.parametrize("limits", [{"ge": 0}, {"gt": 0, "le": 1}, {"le": 1}, {"ge": 0, "finite": True}])
def test_nan_is_refused_by_every_bound(limits):
    assert Limits(**limits).problems("x", math.nan)


def test_none_passes_every_limit():
    assert Limits(ge=0, le=1).problems("x", None) == [] and Limits(choices=("a",)).problems("x", None) == []


def test_a_lists_limits_hold_for_each_item_and_a_dicts_for_each_value():
    scales = Limits(gt=0, le=1, nonempty=True)
    assert scales.problems("s", [1, 0.5]) == []
    assert scales.problems("s", [1, 0]) == ["s: each must be in (0, 1], got [1, 0]"]
    assert scales.problems("s", []) == ["s: must not be empty, got []"]
    assert Limits(gt=0).problems("s", []) == []  # may be empty unless nonempty
    names = Limits(choices=("ball", "robot"))
    assert names.problems("m", {"a": "ball", "b": "goal"}) == [
        "m: values must be one of ['ball', 'robot'], got {'b': 'goal'}"]  # the refused entries only
    assert Limits(nonempty=True).problems("m", {}) == ["m: must not be empty, got {}"]


@pytest.mark.parametrize("limits", [{"ge": 0, "gt": 0}, {"le": 1, "lt": 1}, {"choices": ("a",), "ge": 0},
                                    {"choices": ("a",), "finite": True}])
def test_an_ambiguous_declaration_is_refused(limits):
    with pytest.raises(TypeError):
        Limits(**limits)


@dataclass
class Example:
    epochs: int = setting(10, ge=1)
    warmup: float = setting(0.5, ge=0)
    names: list[str] = setting(factory=lambda: ["a", "b"], choices=("a", "b", "c"), nonempty=True)
    share: float | None = setting(None, ge=0, le=1)
    free: str = "anything"

    def validate(self) -> list[str]:
        return [] if self.warmup <= self.epochs else [f"warmup: must be <= epochs ({self.epochs}), got {self.warmup}"]


def test_setting_is_a_field_with_its_default_or_factory_and_limits():
    first, second = Example(), Example()
    assert (first.epochs, first.names, first.share) == (10, ["a", "b"], None)
    assert first.names is not second.names  # a fresh list per instance
    assert [f.name for f in fields(Example) if LIMITS in f.metadata] == ["epochs", "warmup", "names", "share"]
    with pytest.raises(TypeError):
        setting(1, minimum=0)  # a misspelt limit


def test_problems_of_lists_field_limits_in_field_order_then_validate():
    assert problems_of(Example()) == []
    assert problems_of(Example(epochs=0, names=["d"], share=1.5)) == [
        "epochs: must be >= 1, got 0", "names: each must be one of ['a', 'b', 'c'], got ['d']",
        "share: must be in 0..1, got 1.5", "warmup: must be <= epochs (0), got 0.5"]
    assert problems_of(Example(epochs=2, warmup=3)) == ["warmup: must be <= epochs (2), got 3"]


# The sections check-params checks through a stage's load_config (None in check.SECTIONS).
THROUGH_LOAD_CONFIG = {"pretext": PretextParams, "train": TrainConfig, "maml": MamlParams, "finetune": FinetuneConfig}


def settings_classes() -> list[tuple[str, type]]:
    """(section, class) of every section check-params knows, nested sections included."""
    todo = [(section, THROUGH_LOAD_CONFIG[section] if target is None
             else getattr(importlib.import_module(target.split(":")[0]), target.split(":")[1]))
            for section, target in SECTIONS.items()]
    found = []
    while todo:
        section, cls = todo.pop(0)
        found.append((section, cls))
        hints = typing.get_type_hints(cls)
        todo += [(f"{section}.{f.name}", hints[f.name]) for f in fields(cls) if is_dataclass(hints[f.name])]
    return found


def test_the_sections_without_a_class_are_the_ones_checked_through_load_config():
    assert set(THROUGH_LOAD_CONFIG) == {s for s, target in SECTIONS.items() if target is None}
    assert ("finetune.hard_negatives", HardNegativesConfig) in settings_classes()


@pytest.mark.parametrize("section, cls", settings_classes(), ids=[s for s, _ in settings_classes()])
def test_every_settings_class_passes_its_own_limits_with_its_defaults(section, cls):
    assert problems_of(cls()) == []
    assert build_checked(cls, {}, section)[1] == []


@pytest.mark.parametrize("section, cls, values, expected", [
    ("train", TrainConfig, {"epochs": 0, "warmup_epochs": 2},
     ["train.epochs: must be >= 1, got 0", "train.warmup_epochs: must be in 0..epochs (0), got 2"]),
    ("refine", RefineConfig, {"class_map": {"x": "goal"}, "pair_iou": 0.95},
     ["refine.class_map: values must be one of ['ball', 'robot', 'ignore'], got {'x': 'goal'}",
      "refine.pair_iou / moved_iou: need 0 < pair_iou <= moved_iou <= 1, got 0.95, 0.9"]),
    ("finetune", FinetuneConfig, {"seeds": [], "inits": ["random", "random"]},
     ["finetune.seeds: must not be empty, got []", "finetune.inits: need distinct names, got ['random', 'random']"]),
    ("split", SplitConfig, {"group_by": "log", "fractions": {"train": 1.0}},
     ["split.group_by: must be one of ['source', 'sequence', 'frame'], got 'log'",
      "split.fractions: needs exactly ['train', 'val', 'test'], got ['train']"]),
    ("prelabel", PrelabelConfig, {"backend": "labels", "image_size": 48},
     ["prelabel.image_size: must be a multiple of 32, got 48",
      "prelabel.labels_path: backend 'labels' needs the folder or file of existing detections"]),
    ("maml", MamlParams, {"query_ball_fraction": 1.5, "model": {"depth": 3}},
     ["maml.query_ball_fraction: must be in 0..1, got 1.5", "maml.model.depth: unknown model setting"]),
])
def test_build_reports_the_field_limits_then_what_validate_still_checks(section, cls, values, expected):
    problems = build_checked(cls, values, section)[1]
    assert len(problems) == len(expected) and all(p.startswith(e) for p, e in zip(problems, expected)), problems


@pytest.mark.parametrize("section, cls, name, boundary, refused", [
    ("export", ExportConfig, "opset", 23, 24),
    ("patches", PatchesConfig, "share_jitter", 0, 1),
    ("patches", PatchesConfig, "ball_share", 1, 0),
    ("detect", DetectConfig, "sliding_scales", [1], [0.5, 0]),
    ("detect", DetectConfig, "learned_scales", [1e-3], []),
    ("train", TrainConfig, "lr", 0, float("inf")),
    ("maml", MamlParams, "query_ball_fraction", None, 1.01),
    ("simulate", SimulateConfig, "environments", ["dusk"], ["moon"]),
    ("simulate", SimulateConfig, "mcap_schema", "ros2_image", "rosbag"),
    ("finetune.hard_negatives", HardNegativesConfig, "threshold", 0.99, 1),
])
def test_the_stages_limits_hold_through_check_params(section, cls, name, boundary, refused):
    assert build_checked(cls, {name: boundary}, section)[1] == []
    (problem,) = build_checked(cls, {name: refused}, section)[1]
    assert problem.startswith(f"{section}.{name}: ")


def test_a_pretext_run_reports_its_train_limits():
    assert PretrainConfig(task="edge", train=TrainConfig(epochs=0)).validate() == [
        "train.epochs: must be >= 1, got 0", "train.warmup_epochs: must be in 0..epochs (0), got 0.5"]
