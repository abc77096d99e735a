"""Fixtures of the hardening tests (helpers: hardening_helpers.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from hardening_helpers import DVC, make_project, run


@pytest.fixture(scope="session")
def data_project(tmp_path_factory) -> Path:
    """A scratch project after ``dvc repro split patches`` (the data stages), built once; tests
    copy it (:func:`copy_project`) before changing anything."""
    repo = make_project(tmp_path_factory.mktemp("hardening") / "repo")
    run([*DVC, "repro", "split", "patches"], repo)
    return repo
