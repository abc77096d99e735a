"""Checks shared by the fused-kernel tests (tests/models/test_fused.py, tests/pretext/test_fused_decoder.py)."""

from __future__ import annotations

from collections.abc import Callable

import torch


def assert_close_scaled(got: torch.Tensor, ref: torch.Tensor, what: str) -> None:
    """Equal up to float32 rounding. Only the order of float32 operations differs; the absolute
    tolerance scales with the tensor's magnitude (weight gradients are sums over the batch and
    the pixels)."""
    scale = max(1.0, ref.abs().max().item())
    torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5 * scale, msg=lambda m: f"{what}: {m}")


def assert_matches_reference(y: torch.Tensor, grads: list, y_ref: torch.Tensor, grads_ref: list,
                             names: list[str]) -> None:
    """The fused output and gradients against torch's: same shapes, values up to rounding,
    channels_last output and input gradient, and no gradient where torch has none."""
    assert y.shape == y_ref.shape and y.is_contiguous(memory_format=torch.channels_last)
    assert_close_scaled(y, y_ref, "output")
    for name, a, b in zip(names, grads, grads_ref):
        if b is None:
            assert a is None, name
            continue
        assert a.shape == b.shape, name
        assert_close_scaled(a, b, name)
    if grads[0] is not None:
        assert grads[0].is_contiguous(memory_format=torch.channels_last)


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
