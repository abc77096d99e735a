"""Helpers of the hardening tests (issue 9): scratch DVC projects on a small preset, stage
subprocesses killed with SIGKILL at chosen moments, byte snapshots of output trees."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import project
from project import DVC, set_params, tool_env  # noqa: F401 - DVC, set_params re-exported for the tests

ROOT = Path(__file__).resolve().parents[2]
# Temporaries and backups of pipeline.store: ".<name>.<pid>.<random>.tmp", ".<name>.old-<pid>".
LEFTOVER = re.compile(r"\..+\.(\d+\.[a-z0-9_]{8}\.tmp|old-\d+)")

# The small preset: 6 logs of 60 steps over 2 conditions (enough for 1/1/1 groups per split),
# every 10th upper frame; training: few, short epochs on the CPU.
SMALL = {
    "simulate": {"logs": 6, "frames_per_log": 60, "environments": ["indoor", "outdoor_sun"], "workers": 2},
    "extract": {"every_nth": 10, "workers": 2},
    "train": {"epochs": 3, "steps": 0, "batch_size": 32, "max_batches_per_epoch": 3, "device": "cpu", "threads": 1},
    "finetune": {"train": {"steps": 0}},  # the train section's epochs, not the study's step budget
}


def run(cmd: list[str], cwd: Path, timeout: float = 600, check: bool = True) -> subprocess.CompletedProcess:
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=tool_env())
    if check:
        assert done.returncode == 0, f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stdout}\n{done.stderr}"
    return done


def make_project(repo: Path, sections: dict | None = None) -> Path:
    """A scratch copy of the project on the small preset (plus ``sections``)."""
    return project.make_project(repo, {**SMALL, **(sections or {})})


def copy_project(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, symlinks=True)
    return dst


def snapshot(*paths: Path) -> dict[str, bytes]:
    """Every file under ``paths`` (files or folders) -> its bytes."""
    files = {}
    for path in paths:
        if path.is_file():
            files[str(path)] = path.read_bytes()
        elif path.is_dir():
            for p in sorted(path.rglob("*")):
                if p.is_file():
                    files[str(p)] = p.read_bytes()
    return files


def leftovers(*folders: Path) -> list[Path]:
    return [p for folder in folders if folder.is_dir() for p in folder.rglob(".*") if LEFTOVER.fullmatch(p.name)]


def pipeline_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "pipeline", "--quiet", *args]


def kill_when(cmd: list[str], cwd: Path, ready: Callable[[], bool], timeout: float = 300,
              delay: float = 0.0, sig: int = signal.SIGKILL) -> int | None:
    """Start ``cmd`` in its own process group and send ``sig`` (SIGKILL: to the whole group,
    else to the command) once ``ready()`` holds (polled every 20 ms) and ``delay`` seconds more
    have passed. Returns the command's exit status, None if it ended before."""
    env = {**tool_env(), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env,
                            start_new_session=True)
    deadline = time.monotonic() + timeout
    try:
        while proc.poll() is None and not ready():
            if time.monotonic() > deadline:
                raise AssertionError(f"{' '.join(cmd)}: not ready after {timeout} s")
            time.sleep(0.02)
        if delay and proc.poll() is None:
            time.sleep(delay)
        if proc.poll() is not None:
            return None
        if sig == signal.SIGKILL:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        proc.wait(timeout=120)
        return proc.returncode
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)
        proc.stderr.close()
