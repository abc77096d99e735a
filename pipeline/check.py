"""The whole params file checked before any stage works (stage ``check-params``).

It sits above the stages: it imports the config class of every section (a stage's, or that of
the library module that reads the section) to check it as its reader will, while no stage and
no library module (not ``pipeline.params`` either) imports it.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import yaml

from pipeline.errors import ParamsError
from pipeline.params import build, build_checked, load_section
from pipeline.study import PretextParams

# Every section of params.yaml and the config class that checks it ("module:class"), imported
# when the whole file is checked.
SECTIONS = {
    "simulate": "pipeline.simulate:SimulateConfig",
    "extract": "pipeline.frames:ExtractConfig",
    "prelabel": "pipeline.prelabel:PrelabelConfig",
    "patches": "pipeline.patchset:PatchesConfig",
    "refine": "pipeline.labels:RefineConfig",
    "split": "pipeline.split:SplitConfig",
    "pretext": None,  # with train: checked per task through pipeline.pretrain.load_config
    "train": None,
    "maml": None,  # pipeline.maml.load_config
    "finetune": None,  # pipeline.finetune.load_config, and its inits against the pretext tasks
    "proposer": "pipeline.proposer:ProposerParams",  # with train: pipeline.proposer.load_config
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
    from pipeline import finetune, maml, pretrain, proposer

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
    pretext_problems = _problems(_build_section, PretextParams, params_path, "pretext")
    tasks: list[str] = []
    if pretext_problems:
        problems += pretext_problems
    else:
        tasks = list(build(PretextParams, load_section(params_path, "pretext"), "pretext").tasks)
        for task in tasks:
            problems += [p for p in _problems(pretrain.load_config, params_path, task) if p not in problems]
    problems += _problems(maml.load_config, params_path)
    problems += [p for p in _problems(proposer.load_config, params_path) if p not in problems]
    problems += [p for p in _problems(finetune.load_config, params_path) if p not in problems]
    try:
        config, _ = build_checked(finetune.FinetuneConfig, load_section(params_path, "finetune"), "finetune")
    except ParamsError:  # the section is not a mapping: reported above
        return problems
    known = {finetune.RANDOM, "maml", *tasks}
    imported = Path(params_path).parent / "models" / "pretext"  # e.g. python -m pipeline import-spqr
    unknown = [i for i in config.inits if i not in known and not (imported / f"{i}.pt").is_file()]
    if unknown and not pretext_problems:
        problems.append(f"finetune.inits: {unknown} are not initialisations this pipeline makes "
                        f"(random, maml, or a name in pretext.tasks: {sorted(known)}) nor checkpoints in "
                        f"{imported} (python -m pipeline import-spqr --out {imported}/spqr.pt)")
    return problems
