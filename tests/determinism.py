"""A check shared by the fused-kernel tests: results that must not depend on the run or on the
number of threads."""

from __future__ import annotations

from collections.abc import Callable

import torch


def assert_same_across_runs_and_threads(run: Callable[[], list[torch.Tensor]]) -> None:
    """``run()`` twice at 2 threads and once at 1 thread: every tensor bit-identical."""
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        a, b = run(), run()
        torch.set_num_threads(1)
        c = run()
    finally:
        torch.set_num_threads(threads)
    assert len(a) == len(b) == len(c)
    for i, (ta, tb, tc) in enumerate(zip(a, b, c)):
        assert torch.equal(ta, tb), f"tensor {i} differs between two runs"
        assert torch.equal(ta, tc), f"tensor {i} differs between 2 threads and 1"
