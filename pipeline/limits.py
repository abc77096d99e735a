"""A setting's limits, declared where its field is, and the one function that checks them.

    epochs: int = setting(10, ge=1)
    lr: float = setting(3e-3, ge=0, finite=True)
    schedule: str = setting("cosine", choices=SCHEDULES)
    scales: list[float] = setting(factory=lambda: [0.7, 1.4], gt=0, nonempty=True)

Bounds and ``choices`` on a list hold for each item, on a dict for each value; ``None`` passes
(a field typed ``X | None``). A comparison that fails refuses the value, so NaN is refused by
any bound. What one field's limits cannot say (a rule across fields, a list's distinct names)
stays in the class's ``validate(self) -> list[str]``, which :func:`problems_of` runs after them.

Standard library only, so any module can declare its settings with it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Collection
from typing import Any

LIMITS = "limits"  # the key of a field's metadata that holds its Limits


@dataclasses.dataclass(frozen=True)
class Limits:
    """What one setting may be. ``choices`` may be a function returning them, for names that
    live in a module imported only when they are checked."""

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    finite: bool = False
    choices: Collection | Callable[[], Collection] | None = None
    nonempty: bool = False

    def __post_init__(self):
        if (self.ge is not None and self.gt is not None) or (self.le is not None and self.lt is not None):
            raise TypeError("a setting has at most one lower bound (ge or gt) and one upper bound (le or lt)")
        if self.choices is not None and (self.finite or self._bounds()):
            raise TypeError("a setting with choices has no bounds")

    def problems(self, name: str, value) -> list[str]:
        """The problem with ``value`` of setting ``name`` (one at most), as ``name: must ...``."""
        if value is None:
            return []
        if isinstance(value, (list, dict)) and self.nonempty and not value:
            return [f"{name}: must not be empty, got {value!r}"]
        choices = self.choices() if callable(self.choices) else self.choices
        if isinstance(value, list):
            if any(self._refuses(item, choices) for item in value):
                return [f"{name}: each must be {self._rule(choices)}, got {value!r}"]
        elif isinstance(value, dict):  # a long mapping: only the entries it refuses
            bad = {k: v for k, v in value.items() if self._refuses(v, choices)}
            if bad:
                return [f"{name}: values must be {self._rule(choices)}, got {bad!r}"]
        elif self._refuses(value, choices):
            return [f"{name}: must be {self._rule(choices)}, got {value!r}"]
        return []

    def _refuses(self, value, choices) -> bool:
        if choices is not None:
            return value not in choices
        return not ((not self.finite or math.isfinite(value))
                    and (self.ge is None or value >= self.ge) and (self.gt is None or value > self.gt)
                    and (self.le is None or value <= self.le) and (self.lt is None or value < self.lt))

    def _bounds(self) -> str:
        """``>= 1``, ``in 0..1`` (both ends included), ``in (0, 1]``, ... ; empty without bounds."""
        low, high = (self.ge if self.gt is None else self.gt), (self.le if self.lt is None else self.lt)
        if low is not None and high is not None:
            if self.ge is not None and self.le is not None:
                return f"in {low}..{high}"
            return f"in {'[' if self.ge is not None else '('}{low}, {high}{']' if self.le is not None else ')'}"
        if low is not None:
            return f"{'>=' if self.ge is not None else '>'} {low}"
        if high is not None:
            return f"{'<=' if self.le is not None else '<'} {high}"
        return ""

    def _rule(self, choices) -> str:
        if choices is not None:
            return f"one of {list(choices)}"
        return " ".join(filter(None, ("a finite number" if self.finite else "", self._bounds())))


def setting(default: Any = dataclasses.MISSING, *, factory: Any = dataclasses.MISSING, **limits) -> Any:
    """A dataclass field with ``default`` (or ``factory``, for a list or dict) and its
    :class:`Limits` (``ge``, ``gt``, ``le``, ``lt``, ``finite``, ``choices``, ``nonempty``)."""
    return dataclasses.field(default=default, default_factory=factory, metadata={LIMITS: Limits(**limits)})


def problems_of(obj) -> list[str]:
    """Every problem of the settings dataclass ``obj``: its fields against their limits, in field
    order, then what its own ``validate()`` finds, where it has one; empty when all is well."""
    problems = [p for f in dataclasses.fields(obj) if LIMITS in f.metadata
                for p in f.metadata[LIMITS].problems(f.name, getattr(obj, f.name))]
    validate = getattr(obj, "validate", None)
    return problems + (validate() if validate else [])
