"""Scratch copies of this DVC project for the end-to-end tests: code, dvc.yaml, params.yaml and
.dvc/config in a Git + DVC repository of their own, with params overrides."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
# DVC through the running interpreter, not whatever `dvc` PATH finds (none in an unactivated venv).
DVC = [sys.executable, "-m", "dvc"]


def tool_env() -> dict[str, str]:
    """The environment with this interpreter's folder first on PATH, so that the stages' `python
    -m pipeline` under DVC is the interpreter running the tests, activated or not."""
    return {**os.environ, "PATH": os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])}


def set_params(repo: Path, sections: dict) -> None:
    """Update sections of ``repo/params.yaml`` key by key."""
    params = yaml.safe_load((repo / "params.yaml").read_text())
    for section, values in sections.items():
        params[section].update(values)
    (repo / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))


def make_project(repo: Path, sections: dict | None = None) -> Path:
    """The copy at ``repo`` with ``sections`` set in its params and one commit (dvclive reads
    the HEAD revision of the Git repository it runs in)."""
    repo.mkdir(parents=True)
    for name in ("pipeline", "dvc.yaml", "params.yaml", ".dvc", ".dvcignore"):
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, repo / name, ignore=shutil.ignore_patterns("__pycache__", "tmp", "cache"))
        else:
            shutil.copy(src, repo / name)
    (repo / "data").mkdir()
    shutil.copy(ROOT / "data" / ".gitignore", repo / "data" / ".gitignore")  # outputs are the stages' to make
    set_params(repo, sections or {})
    for cmd in (["git", "init", "-q"], ["git", "add", "-A"],
                ["git", "-c", "user.name=test", "-c", "user.email=test@example.org", "commit", "-qm", "scratch"]):
        subprocess.run(cmd, cwd=repo, check=True, capture_output=True)
    return repo
