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

    A dataclass may define ``validate(self) -> list[str]`` for range checks.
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
        if _check(values[name], hints[name]):
            typed[name] = values[name]
        else:
            problems.append(f"{section}.{name}: expected {_describe(hints[name])}, got {values[name]!r}")
    # Range checks on the well-typed values (the others fall back to defaults here), so one
    # message lists every problem.
    obj = cls(**typed)
    problems += [f"{section}.{p}" for p in getattr(obj, "validate", lambda: [])()]
    return obj, problems


def _describe(hint) -> str:
    return getattr(hint, "__name__", None) or str(hint).replace("typing.", "")


def stage_config(cls, params_path: str | Path, section: str, overrides: dict | None = None):
    """Section of ``params_path`` -> ``cls``, with command-line ``overrides`` (None = not given)."""
    values = dict(load_section(params_path, section))
    values.update({k: v for k, v in (overrides or {}).items() if v is not None})
    return build(cls, values, section)


# Every section of params.yaml and what checks it ("module:function(params_path) -> problems"),
# imported only when the whole file is checked: the stage modules import this one.
SECTIONS = {
    "simulate": "pipeline.simulate:SimulateConfig",
    "extract": "pipeline.extract:ExtractConfig",
    "prelabel": "pipeline.prelabel:PrelabelConfig",
    "patches": "pipeline.patches:PatchesConfig",
    "refine": "pipeline.refine:RefineConfig",
    "split": "pipeline.split:SplitConfig",
    "pretext": None,  # with train: checked per task through pipeline.pretrain.load_config
    "train": None,
    "maml": None,  # pipeline.maml.load_config
    "finetune": None,  # pipeline.finetune.load_config, and its inits against the pretext tasks
    "detect": "pipeline.proposals:DetectConfig",
    "export": "pipeline.export:ExportConfig",
}


def _problems(check, *args) -> list[str]:
    """The problem lines of the ParamsError ``check(*args)`` raises (none when it does not)."""
    try:
        check(*args)
    except ParamsError as exc:
        return exc.problems
    return []


def _build_section(cls, params_path: Path, section: str):
    return build(cls, load_section(params_path, section), section)


def check_file(params_path: str | Path) -> list[str]:
    """Every problem of the whole params file, each section checked as its stage checks it, plus
    unknown sections and cross-section names (finetune.inits against pretext.tasks); empty when
    all is well. Stage ``check-params`` runs it first, so a mistake anywhere stops ``dvc repro``
    before any work."""
    import importlib

    from pipeline import finetune, maml, pretrain

    params_path = Path(params_path)
    problems = _problems(load_section, params_path, "simulate")  # the file: missing, not YAML, ...
    if problems:
        return problems
    data = yaml.safe_load(params_path.read_text())
    problems += [f"{k}: unknown section (known: {', '.join(SECTIONS)})" for k in (data or {}) if k not in SECTIONS]
    for section, target in SECTIONS.items():
        if target is None:
            continue
        module, name = target.split(":")
        cls = getattr(importlib.import_module(module), name)
        problems += _problems(_build_section, cls, params_path, section)
    pretext_problems = _problems(_build_section, pretrain.PretextParams, params_path, "pretext")
    tasks: list[str] = []
    if pretext_problems:
        problems += pretext_problems
    else:
        tasks = list(build(pretrain.PretextParams, load_section(params_path, "pretext"), "pretext").tasks)
        for task in tasks:
            problems += [p for p in _problems(pretrain.load_config, params_path, task) if p not in problems]
    problems += _problems(maml.load_config, params_path)
    problems += [p for p in _problems(finetune.load_config, params_path) if p not in problems]
    try:
        config, _ = build_checked(finetune.FinetuneConfig, load_section(params_path, "finetune"), "finetune")
    except ParamsError:  # the section is not a mapping: reported above
        return problems
    known = {finetune.RANDOM, "maml", *tasks}
    unknown = [i for i in config.inits if i not in known]
    if unknown and not pretext_problems:
        problems.append(f"finetune.inits: {unknown} are not initialisations this pipeline makes "
                        f"(random, maml, or a name in pretext.tasks: {sorted(known)})")
    return problems
