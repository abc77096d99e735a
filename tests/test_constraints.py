"""constraints.txt, the versions the committed study outputs were made with: it pins every
requirement of pyproject.toml (torch excepted: the README installs it by its own command) to one
version inside that requirement's range, so the README's install gets a set the package accepts
and `dvc repro` writes the committed bytes."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parent.parent


def pins() -> dict[str, Version]:
    found = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            match = re.fullmatch(r"([A-Za-z0-9._-]+)==([^\s;]+)", line)
            assert match, f"constraints.txt: {line!r} is not an exact pin (name==version)"
            found[canonicalize_name(match[1])] = Version(match[2])
    return found


def requirements() -> list[Requirement]:
    tomllib = pytest.importorskip("tomllib", reason="tomllib is Python 3.11+")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    return [Requirement(r) for r in [*project["dependencies"], *project["optional-dependencies"]["test"]]]


def test_every_requirement_is_pinned_inside_its_range():
    pinned = pins()
    for req in requirements():
        name = canonicalize_name(req.name)
        if name == "torch":
            assert name not in pinned, "torch is installed by its own command (CPU or CUDA build), not pinned here"
            continue
        assert name in pinned, f"constraints.txt does not pin {req.name} (pyproject.toml asks for {req})"
        assert req.specifier.contains(pinned[name], prereleases=True), \
            f"constraints.txt pins {req.name}=={pinned[name]}, outside pyproject.toml's {req}"


def test_the_install_commands_use_the_constraints():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert readme.count("pip install -c constraints.txt -e") >= 2
    assert "-c constraints.txt -e \".[test]\"" in ci
