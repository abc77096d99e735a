"""Every stage of dvc.yaml lists, as deps, the pipeline code its command runs.

DVC re-runs a stage only when one of its deps changed, so a module a stage imports but does not
list is a change DVC never sees: stale models with a green `dvc status`. The code a command runs
is read from the source, not from a run: the command's handler in ``pipeline/cli.py`` and its
``main`` (which pins the numeric paths before every command), the
``pipeline`` modules it imports (at the top or inside functions) and, transitively, theirs.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
import yaml

from imports import imported_modules, module_file

from pipeline.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "pipeline"
# Modules whose change cannot change an output: error classes and their messages, argument
# parsing (every value it passes on comes from params.yaml, which DVC tracks by key), the
# params file's reader (check-params depends on it and heads every stage) and the settings'
# limits it checks (a value they refuse stops a stage, one they accept reaches it as it is),
# package markers.
EXEMPT = {"pipeline/errors.py", "pipeline/cli.py", "pipeline/params.py", "pipeline/limits.py",
          "pipeline/__init__.py", "pipeline/__main__.py"}


def code_of(handler) -> set[str]:
    """Repository paths of every pipeline module the handler's body reaches."""
    source = (PACKAGE / "cli.py").read_text()
    tree = ast.parse(source)
    todo = []
    for function in (n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name in (handler.__name__, "main")):
        todo.extend(imported_modules(function, "pipeline"))  # main's: what it does before every command
    seen: set[Path] = set()
    while todo:
        name = todo.pop()
        path = module_file(name)
        if path is None or path in seen:  # a folder without __init__.py (a namespace package)
            continue
        seen.add(path)
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        todo.extend(imported_modules(ast.parse(path.read_text()), package))
        parent = name.rpartition(".")[0]  # importing a.b.c runs a/b/__init__.py too
        while parent:
            todo.append(parent)
            parent = parent.rpartition(".")[0]
    return {p.relative_to(ROOT).as_posix() for p in seen}


def stages() -> list[tuple[str, str, list[str]]]:
    """(name, pipeline command, deps) of every stage whose command runs ``python -m pipeline``."""
    out = []
    for name, stage in yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"].items():
        body = stage.get("do", stage)
        match = re.search(r"python -m pipeline (?:--\S+ \S+ )*([a-z-]+)", " ".join(body["cmd"].split()))
        if match:
            out.append((name, match.group(1), body.get("deps", [])))
    return out


def handlers() -> dict:
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return {command: parser.get_default("run") for command, parser in sub.choices.items()}


def test_the_stage_list_is_read():
    names = [name for name, _, _ in stages()]
    assert {"simulate", "extract", "finetune", "evaluate", "report", "export", "detect-real"} <= set(names)


@pytest.mark.parametrize("name, command, deps", stages(), ids=[s[0] for s in stages()])
def test_every_module_a_stage_runs_is_one_of_its_deps(name, command, deps):
    covered = [d.rstrip("/") for d in deps if d.startswith("pipeline")]
    missing = sorted(path for path in code_of(handlers()[command]) - EXEMPT
                     if not any(path == d or path.startswith(d + "/") for d in covered))
    assert not missing, f"stage {name!r} (`python -m pipeline {command}`) runs {missing} but dvc.yaml does not list them"


def test_the_check_sees_function_level_imports():
    tree = ast.parse("def f():\n    from pipeline.detect import run_detect\n    from pipeline import metrics\n")
    assert imported_modules(tree, "pipeline") == {"pipeline", "pipeline.detect", "pipeline.metrics"}
