"""Limits declared with a settings field (pipeline.limits): each kind refuses the first value
past it and accepts its boundary, with the wording the stages' messages have always had."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import pytest

from pipeline.limits import LIMITS, Limits, problems_of, setting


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
