"""What may import what inside ``pipeline/`` (docs/architecture.md), read from the source: every
import of every module, at the top or inside functions.

* A stage module (what a ``python -m pipeline`` command runs) imports no other stage: what two
  stages share lives in a library module, so a stage can change without touching another.
* A library module imports no stage, and nothing but the CLI layer imports the CLI layer.
* ``pipeline/models/`` is pure PyTorch: the networks, their tasks and checkpoint dicts, no files
  (``pipeline.store``), no log readers, no CLI; it imports only itself and ``pipeline.errors``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from imports import imported_modules, module_file

from pipeline.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "pipeline"

# The stage modules: one per dvc.yaml stage's command (a package counts as one module). Written out,
# not derived: a CLI handler also imports library modules (configs, the store) and, here and there,
# a helper of another stage (detect's handler reads export's best_checkpoint); the test below checks
# that every command reaches one of them.
STAGES = {"pipeline.extract", "pipeline.prelabel", "pipeline.patches", "pipeline.refine", "pipeline.split",
          "pipeline.pretrain", "pipeline.maml", "pipeline.finetune", "pipeline.evaluate", "pipeline.report",
          "pipeline.proposer", "pipeline.export", "pipeline.detect", "pipeline.simulate", "pipeline.import_spqr"}
# Above the stages: the command line and check-params, which checks every section with the config
# class of the stage that reads it.
CLI_LAYER = {"pipeline.__main__", "pipeline.cli", "pipeline.check"}
# All pipeline/models/ may import besides itself.
MODELS_MAY_IMPORT = {"pipeline.errors"}


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def is_module(name: str) -> bool:
    return module_file(name) is not None


def imports(tree: ast.AST, package: str) -> set[str]:
    """``pipeline`` modules imported anywhere in ``tree`` (``from pipeline import x`` counts x, not
    the package itself)."""
    return imported_modules(tree, package) - {"pipeline"}


def graph() -> dict[str, set[str]]:
    """Every module of the package -> the pipeline modules it imports."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        name = module_name(path)
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        out[name] = imports(ast.parse(path.read_text()), package)
    return out


def stage_of(name: str) -> str | None:
    return next((s for s in STAGES if name == s or name.startswith(s + ".")), None)


def is_library(name: str) -> bool:
    return stage_of(name) is None and name not in CLI_LAYER and name != "pipeline"


GRAPH = graph()


def test_the_import_reader_sees_function_level_and_package_imports():
    tree = ast.parse("import pipeline.store\n"
                     "def f():\n    from pipeline.detect import run_detect\n    from pipeline import metrics\n"
                     "    from pipeline.models import BallDetector\n")
    assert imports(tree, "pipeline") == {"pipeline.store", "pipeline.detect", "pipeline.metrics", "pipeline.models"}
    assert "pipeline.frames" in GRAPH["pipeline.detect"] and "pipeline.simulate.render" in GRAPH["pipeline.simulate"]


def test_every_command_runs_a_stage_module():
    source = ast.parse((PACKAGE / "cli.py").read_text())
    handlers = {n.name: n for n in source.body if isinstance(n, ast.FunctionDef)}
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for command, parser in sub.choices.items():
        reached = imports(handlers[parser.get_default("run").__name__], "pipeline")
        assert reached & (STAGES | CLI_LAYER), f"command {command!r} imports no module of STAGES: {sorted(reached)}"
    assert all(is_module(s) for s in STAGES | CLI_LAYER)


@pytest.mark.parametrize("stage", sorted(STAGES))
def test_no_stage_imports_another_stage(stage):
    wrong = sorted(f"{m} -> {t}" for m, targets in GRAPH.items() if stage_of(m) == stage for t in targets
                   if stage_of(t) not in (None, stage) or t in CLI_LAYER)
    assert not wrong, f"stage {stage} imports other stages or the CLI: {wrong}; share through a library module"


def test_no_library_module_imports_a_stage():
    wrong = sorted(f"{m} -> {t}" for m, targets in GRAPH.items() if is_library(m) for t in targets
                   if not is_library(t) and t != "pipeline")
    assert not wrong, f"library modules import stages or the CLI: {wrong}"


def test_the_models_package_is_pure_pytorch():
    wrong = sorted(f"{m} -> {t}" for m, targets in GRAPH.items() if m.startswith("pipeline.models") for t in targets
                   if not (t == "pipeline.models" or t.startswith("pipeline.models.") or t in MODELS_MAY_IMPORT))
    assert not wrong, f"pipeline/models imports outside itself: {wrong} (files belong in pipeline.checkpoints / store)"
