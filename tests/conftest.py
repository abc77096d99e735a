"""Shared by every test: the pinned numeric paths (as every command runs), torch on one thread."""

from pipeline import numerics

numerics.pin()  # before torch starts

import pytest  # noqa: E402
import torch  # noqa: E402


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny test batches gain nothing from threads, and on a shared 2-core box OpenMP threads
    spinning against other processes made single steps 20x slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def fused_ext():
    """The fused CPU kernels (pipeline.kernels.fused); their tests skip where they cannot be built."""
    from pipeline.kernels import fused

    module = fused.load()
    if module is None:
        pytest.skip("fused kernels unavailable (no compiler/ninja or the build failed; see the logged warning)")
    return module
