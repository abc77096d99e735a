"""Independent training runs side by side, each in a spawned process with its share of the threads.

A ~13k-parameter detector on batches of 64 patches keeps a second core busy badly: on a 2-core
machine two torch threads train it 1.1-1.3x faster than one, while two one-thread runs side by
side take about 1.1x the time of one alone (docs/experiments.md). A fine-tuning run's bytes do
not depend on its thread count (the fused kernels sum weight gradients in fixed chunks of
samples, and the numeric paths are pinned: ``pipeline.numerics``), so running side by side
changes the wall-clock time and nothing else; tests/test_workers.py holds that. (The proposer's
plain convolutions do depend on it: it trains alone, on ``train.threads``.)

Processes, not threads: every run sets torch's thread count, swaps in the fused layers and
seeds the global generators, all of which is per process. ``spawn``, not ``fork``: forking a
process whose thread pools have run can deadlock the child.
"""

from __future__ import annotations

import logging
import multiprocessing
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import TypeVar

import torch

T = TypeVar("T")


def thread_share(threads: int, workers: int) -> int:
    """Threads of each of ``workers`` runs side by side out of ``threads`` (0: torch's default)."""
    return max(1, (threads or torch.get_num_threads()) // max(1, workers))


def side_by_side(fn: Callable[..., T], jobs: Sequence[tuple], workers: int) -> list[T]:
    """``fn(*job)`` for every job, results in the jobs' order: with ``workers`` > 1 up to that many
    at once, job ``i`` in slot ``i % workers``: slot 0 is this process, the others spawned
    processes (``fn`` and their jobs must pickle); else one after another here. The first failure
    is raised here once the jobs running elsewhere have ended; jobs not started are dropped."""
    workers = min(workers, len(jobs))
    if workers <= 1:
        return [fn(*job) for job in jobs]
    level = logging.getLogger("pipeline").getEffectiveLevel()
    pool = ProcessPoolExecutor(workers - 1, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_start_worker, initargs=(level,))
    try:
        elsewhere = {i: pool.submit(fn, *job) for i, job in enumerate(jobs) if i % workers}
        results = {i: fn(*job) for i, job in enumerate(jobs) if not i % workers}
        results.update({i: future.result() for i, future in elsewhere.items()})
        return [results[i] for i in range(len(jobs))]
    finally:
        pool.shutdown(cancel_futures=True)


def _start_worker(level: int) -> None:
    """A worker logs as the parent's CLI does (its messages, at the parent's level, to stderr)."""
    logger = logging.getLogger("pipeline")
    if not logger.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(handler)
        logger.propagate = False
    logger.setLevel(level)
