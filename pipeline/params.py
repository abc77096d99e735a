"""Stage settings from ``params.yaml``: one dataclass per stage, checked before any work starts.

DVC tracks each stage's section (``params:`` in ``dvc.yaml``); the CLI reads the same section,
so what DVC hashes is exactly what the stage uses. Unknown keys and wrong types are reported
together in one message.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path

import yaml

from pipeline.errors import ParamsError
from pipeline.limits import problems_of

DEFAULT_PARAMS = Path("params.yaml")


def load_section(path: str | Path, section: str) -> dict:
    """The ``section`` mapping of a params file; an empty mapping when the file has none."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ParamsError(f"{path}: params file not found (run from the project root or pass --params)") from None
    except yaml.YAMLError as exc:
        raise ParamsError(f"{path}: not valid YAML ({exc})") from None
    if not isinstance(data, dict):
        raise ParamsError(f"{path}: top level must be a mapping of stage sections")
    value = data.get(section, {})
    if not isinstance(value, dict):
        raise ParamsError(f"{path}: section {section!r} must be a mapping, got {type(value).__name__}")
    return value


def set_setting(params: dict, override: str) -> None:
    """Apply ``section.key=value`` to a params mapping as ``dvc exp run -S`` does (the value read
    as YAML; missing sections are created)."""
    key, sep, value = override.partition("=")
    if not sep or not key:
        raise ParamsError(f"{override!r}: expected section.key=value")
    *path, last = key.split(".")
    node = params
    for part in path:
        node = node.setdefault(part, {})
    node[last] = yaml.safe_load(value)


def _check(value, hint) -> bool:
    origin = typing.get_origin(hint)
    if hint is typing.Any:
        return True
    if origin in (typing.Union, types.UnionType):
        return any(_check(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if origin is list:
        (item,) = typing.get_args(hint) or (typing.Any,)
        return isinstance(value, list) and all(_check(v, item) for v in value)
    if origin is dict:
        key, item = typing.get_args(hint) or (typing.Any, typing.Any)
        return isinstance(value, dict) and all(_check(k, key) and _check(v, item) for k, v in value.items())
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


def build(cls, values: dict, section: str):
    """Instantiate the dataclass ``cls`` from ``values``; every problem listed in one error.

    A field's limits are declared with it (``pipeline.limits.setting``); a dataclass may define
    ``validate(self) -> list[str]`` for what they cannot say (checks across fields). A field
    typed as a dataclass is a nested section, built the same way.
    """
    obj, problems = build_checked(cls, values, section)
    if problems:
        raise ParamsError(problems)
    return obj


def build_checked(cls, values: dict, section: str):
    """``(instance, problems)``: :func:`build` without raising; wrong values fall back to the
    defaults in the instance, so a caller can check what depends on it and report everything."""
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    known = ", ".join(sorted(fields))
    problems = [f"{section}.{k}: unknown setting (known: {known})" for k in values if k not in fields]
    typed = {}
    for name in fields & values.keys():
        if dataclasses.is_dataclass(hints[name]) and isinstance(values[name], dict):  # a nested section
            typed[name], nested = build_checked(hints[name], values[name], f"{section}.{name}")
            problems += nested
        elif _check(values[name], hints[name]):
            typed[name] = values[name]
        else:
            problems.append(f"{section}.{name}: expected {_describe(hints[name])}, got {values[name]!r}")
    # Limits and validate() on the well-typed values (the others fall back to defaults here), so
    # one message lists every problem.
    obj = cls(**typed)
    problems += [f"{section}.{p}" for p in problems_of(obj)]
    return obj, problems


def _describe(hint) -> str:
    if dataclasses.is_dataclass(hint):
        return "a mapping of " + ", ".join(f.name for f in dataclasses.fields(hint))
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def stage_config(cls, params_path: str | Path, section: str, overrides: dict | None = None):
    """Section of ``params_path`` -> ``cls``, with command-line ``overrides`` (None = not given)."""
    values = dict(load_section(params_path, section))
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return build(cls, values, section)
