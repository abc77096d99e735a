"""One numeric path on every x86-64 CPU, so that a study trained on one machine is byte for byte
the study trained on another.

PyTorch picks kernels by the CPU it runs on, and each choice sums in its own order: ATen's
vectorised kernels by the widest instruction set (AVX2, AVX-512), oneDNN's convolutions the same
way, MKL's matrix products by processor and instruction set. Training turns those last-bit
differences into other models, figures and coverage (which choice changes which model:
docs/experiments.md; ``tests/test_numerics.py`` trains under another CPU's choices and compares
the bytes).

:func:`pin` fixes them before torch starts: AVX2 for ATen and oneDNN (the widest level that every
x86-64 CPU of the last decade has), MKL's COMPATIBLE path (its one path that gives the same bits
on Intel and AMD processors alike); the fused kernels are compiled for the same level
(:func:`kernel_flags`). Thread counts are settings (``train.threads``, ``maml.threads``). On a
machine without AVX2, or not x86, nothing is pinned: results there are its own.
``SSL_BALL_NATIVE_NUMERICS=1`` leaves every choice to the machine (faster on AVX-512, no longer
comparable byte for byte).
"""

from __future__ import annotations

import logging
import os
import platform
import sys

log = logging.getLogger(__name__)

OPT_OUT = "SSL_BALL_NATIVE_NUMERICS"
# What the pinned level needs of the CPU: ATen's AVX2 kernels check for avx2 and fma.
_PINNED_LEVEL_NEEDS = {"avx2", "fma"}
PINNED = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_CBWR": "COMPATIBLE"}


def cpu_flags() -> set[str]:
    """The CPU's instruction-set flags (``/proc/cpuinfo``; empty where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.partition(":")[2].split())
    except OSError:
        pass
    return set()


def pinnable(flags: set[str] | None = None, machine: str | None = None) -> bool:
    """Whether this CPU can run the pinned level (an x86-64 CPU with AVX2 and FMA)."""
    machine = (machine or platform.machine()).lower()
    return machine in ("x86_64", "amd64") and _PINNED_LEVEL_NEEDS <= (cpu_flags() if flags is None else flags)


def native() -> bool:
    """Whether the user asked for the machine's own fastest paths instead of the pinned ones."""
    return os.environ.get(OPT_OUT, "") not in ("", "0")


def pin() -> dict[str, str]:
    """Set the pinned paths in this process's environment (and so its children's); returns what
    was set. Must run before torch is imported: torch reads them once, when it starts."""
    if native() or not pinnable():
        return {}
    if "torch" in sys.modules and any(os.environ.get(k) != v for k, v in PINNED.items()):
        log.warning("torch was imported before pipeline.numerics.pin(): its kernel choice may not be pinned")
    os.environ.update(PINNED)
    return dict(PINNED)


def kernel_flags() -> list[str]:
    """The instruction-set flags the fused kernels are compiled with: the pinned level where it
    applies (tuned for no one CPU), else the machine's own."""
    if native() or not pinnable():
        return ["-march=native"]
    return ["-march=x86-64", "-mavx2", "-mfma", "-mtune=generic"]
