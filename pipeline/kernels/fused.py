"""The fused kernels themselves: building the extension and the differentiable functions: one
separable layer (``pipeline.models.detector.SeparableConv``, with GroupNorm or BatchNorm) and the
pretext tasks' decoder (``pipeline.pretext.common.Decoder``).

The PyTorch layer runs four to six kernels over tiny per-sample maps (16x16x32 floats = 32 KB),
so on the CPU it is dominated by memory passes and per-call overhead. The C++ extension in
``csrc/separable.cpp`` runs depthwise 3x3 -> pointwise 1x1 -> GroupNorm -> residual -> ReLU per
sample on cache-resident data, forward and backward, and computes the same function (only the
order of floating-point operations differs); with BatchNorm it takes two passes over the batch
each way (the statistics are the batch's). ``csrc/decoder.cpp`` runs the whole decoder (three
stride-2 transposed convs with ReLU, then a 3x3 conv) per sample the same way. Weight gradients
are deterministic: bit-identical between runs and for any thread count (fixed chunks of samples,
summed in order).

The extension is compiled on first use (``torch.utils.cpp_extension.load``, into a folder of
torch's extension cache named by the sources, flags, torch, Python and CPU). If
that is impossible (no compiler or ninja, any build error) ``load()`` returns None and logs one
warning, and callers use the PyTorch layer instead. ``SSL_BALL_NO_FUSED=1`` disables it. The
first build says so on the log (INFO, which the CLI shows) and how long it took.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import platform
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import torch
from torch.autograd.function import once_differentiable

from pipeline.numerics import kernel_flags

log = logging.getLogger(__name__)

_SOURCES = [Path(__file__).parent / "csrc" / name for name in ("separable.cpp", "decoder.cpp")]
_NAME = "ssl_ball_fused"
_lock = threading.Lock()
_state: dict[str, ModuleType | None] = {}


def load() -> ModuleType | None:
    """The compiled extension, or None (disabled, or it cannot be built: callers fall back)."""
    if os.environ.get("SSL_BALL_NO_FUSED", "") not in ("", "0"):
        return None
    if "module" in _state:  # fast path: called on every layer call
        return _state["module"]
    with _lock:
        if "module" not in _state:
            _state["module"] = _build()
        return _state["module"]


def _cpu_tag() -> str:
    """A short hash of the CPU's instruction-set flags: where the build uses -march=native
    (:func:`pipeline.numerics.kernel_flags`), a build cache shared between machines (a network home
    directory) must not hand one CPU's binary to another."""
    flags = platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    flags += line
                    break
    except OSError:
        pass
    return hashlib.sha1(flags.encode()).hexdigest()[:8]


# The instruction set pinned by pipeline.numerics (the same binary's arithmetic on every x86-64
# CPU with AVX2). -ffp-contract=off keeps the plain (non-intrinsic) loops' rounding the same
# wherever they are inlined (the ReLU mask is recomputed in backward and must match the forward
# bit for bit).
_CFLAGS = ["-O3", *kernel_flags(), "-fopenmp", "-ffp-contract=off"]


def _build_dir() -> Path:
    """One build folder per (sources' content, flags, torch, Python, CPU): two copies of the
    project (a scratch copy a test or a DVC experiment runs in) share one build instead of
    rebuilding each other's, and a changed source or torch gets a fresh one."""
    from torch.utils.cpp_extension import get_default_build_root

    digest = hashlib.sha1()
    for part in (torch.__version__, platform.python_version(), *_CFLAGS, *(s.read_bytes() for s in _SOURCES)):
        digest.update(part if isinstance(part, bytes) else part.encode())
    return Path(get_default_build_root()) / f"{_NAME}_{_cpu_tag()}_{digest.hexdigest()[:10]}"


def _build() -> ModuleType | None:
    try:
        from torch.utils.cpp_extension import load as cpp_load

        build_dir = _build_dir()
        build_dir.mkdir(parents=True, exist_ok=True)
        with _build_lock(build_dir):
            # Compiled from copies inside the build folder: the same build commands wherever the
            # package lives, so ninja finds the objects up to date.
            sources = []
            for source in _SOURCES:
                copy = build_dir / source.name
                if not copy.is_file() or copy.read_bytes() != source.read_bytes():
                    tmp = copy.with_name(f".{copy.name}.{os.getpid()}.tmp")
                    tmp.write_bytes(source.read_bytes())
                    os.replace(tmp, copy)
                sources.append(str(copy))
            building = not any(build_dir.glob(f"{build_dir.name}*.so"))
            if building:
                log.info("building the fused CPU kernels in %s (once per machine, about a minute)...", build_dir)
            started = time.perf_counter()
            module = cpp_load(name=build_dir.name, sources=sources, extra_cflags=_CFLAGS, extra_ldflags=["-fopenmp"],
                              build_directory=str(build_dir), verbose=False)
            if building:
                log.info("built the fused CPU kernels in %.0f s", time.perf_counter() - started)
            return module
    except Exception as exc:  # noqa: BLE001 - any build failure means "use PyTorch"
        log.warning("fused kernels unavailable, using PyTorch layers: %s", str(exc).strip()[:500])
        return None


@contextlib.contextmanager
def _build_lock(build_dir: Path) -> Iterator[None]:
    """Serialise builds with an flock, which the kernel releases when its process dies.

    torch's own build lock is a file whose presence means "someone is building": a build killed
    with SIGKILL leaves it behind, and every later run would wait for it forever. Inside the
    flock no other process of ours can be building, so such a file is stale and is removed.
    Without fcntl (Windows) torch's lock is all there is.
    """
    try:
        import fcntl
    except ImportError:
        yield
        return
    with open(build_dir / "build.flock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            stale = build_dir / "lock"
            if stale.exists():
                log.warning("removing %s, left by an interrupted build", stale)
                stale.unlink(missing_ok=True)
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _check(t: torch.Tensor, name: str) -> None:
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name}: expected a tensor, got {type(t).__name__}")
    if t.dtype != torch.float32:
        raise ValueError(f"{name}: expected float32, got {t.dtype}")
    if t.device.type != "cpu":
        raise ValueError(f"{name}: expected a CPU tensor, got {t.device}")


def _check_input(x: torch.Tensor) -> None:
    """The activations both kernels take: a non-empty float32 CPU [N, C, H, W] in channels_last."""
    _check(x, "x")
    if x.dim() != 4:
        raise ValueError(f"x: expected [N, C, H, W], got shape {tuple(x.shape)}")
    if not x.is_contiguous(memory_format=torch.channels_last):
        raise ValueError("x: expected channels_last contiguous memory "
                         "(x.contiguous(memory_format=torch.channels_last))")
    if x.shape[0] == 0 or x.shape[2] == 0 or x.shape[3] == 0:
        raise ValueError(f"x: empty input of shape {tuple(x.shape)}")


class _SeparableFunction(torch.autograd.Function):
    """Autograd wrapper; backward is once-differentiable (double backward raises)."""

    @staticmethod
    def forward(ctx, x, wd, wp, gamma, beta, groups, eps, residual, act):
        ext = _state["module"]  # separable_forward checked that it loaded
        save = any(ctx.needs_input_grad[:5])  # inference: no pre-norm values kept
        y, z, mean, rstd = ext.forward(x, wd, wp, gamma, beta, groups, eps, residual, act, save)
        if save:
            ctx.save_for_backward(x, z, mean, rstd, wd, wp, gamma, beta)
            ctx.cfg = (groups, residual, act)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, dy):
        x, z, mean, rstd, wd, wp, gamma, beta = ctx.saved_tensors
        groups, residual, act = ctx.cfg
        dy = dy.contiguous(memory_format=torch.channels_last)
        if dy.dtype != torch.float32:
            dy = dy.float()
        need_dx = ctx.needs_input_grad[0]
        ext = _state["module"]
        dx, dwd, dwp, dgamma, dbeta = ext.backward(dy, x, z, mean, rstd, wd, wp, gamma, beta, groups, residual, act,
                                                   need_dx)
        needs = ctx.needs_input_grad
        if dwp.shape != wp.shape:  # a 2-D [cout, cin] pointwise weight
            dwp = dwp.view_as(wp)
        return (dx if need_dx else None, dwd if needs[1] else None, dwp if needs[2] else None,
                dgamma if needs[3] else None, dbeta if needs[4] else None, None, None, None, None)


def separable_forward(x: torch.Tensor, depthwise_weight: torch.Tensor, pointwise_weight: torch.Tensor,
                      norm_weight: torch.Tensor, norm_bias: torch.Tensor, groups: int, eps: float,
                      residual: bool, act: bool) -> torch.Tensor:
    """relu?(GroupNorm(pointwise(depthwise(x))) (+ x)) with the fused kernel, differentiable.

    ``x``: float32 CPU [N, C, H, W] in channels_last memory format (what the detector runs);
    parameters as in ``SeparableConv``. Raises ValueError for anything else, and RuntimeError if
    the extension is unavailable (check ``load()`` first to fall back).
    """
    _check_input(x)
    for t, name in ((depthwise_weight, "depthwise_weight"), (pointwise_weight, "pointwise_weight"),
                    (norm_weight, "norm_weight"), (norm_bias, "norm_bias")):
        _check(t, name)
    cin, cout = x.shape[1], pointwise_weight.shape[0]
    if tuple(depthwise_weight.shape) != (cin, 1, 3, 3):
        raise ValueError(f"depthwise_weight: expected shape {(cin, 1, 3, 3)}, got {tuple(depthwise_weight.shape)}")
    if tuple(pointwise_weight.shape) not in ((cout, cin, 1, 1), (cout, cin)):
        raise ValueError(f"pointwise_weight: expected shape {(cout, cin, 1, 1)}, got {tuple(pointwise_weight.shape)}")
    if tuple(norm_weight.shape) != (cout,) or tuple(norm_bias.shape) != (cout,):
        raise ValueError(f"norm_weight / norm_bias: expected shape {(cout,)}")
    if groups < 1 or cout % groups:
        raise ValueError(f"groups: {groups} must divide the output channels {cout}")
    if residual and cin != cout:
        raise ValueError("residual: needs as many input as output channels")
    if load() is None:
        raise RuntimeError("fused separable kernel unavailable (see the warning logged by pipeline.kernels.fused)")
    return _SeparableFunction.apply(x, depthwise_weight, pointwise_weight, norm_weight, norm_bias, int(groups),
                                    float(eps), bool(residual), bool(act))


class _BatchNormSeparableFunction(torch.autograd.Function):
    """Autograd wrapper of the BatchNorm layer; backward is once-differentiable. ``stats`` gets the
    batch's (mean, biased variance) in training, for the caller's running statistics."""

    @staticmethod
    def forward(ctx, x, wd, wp, gamma, beta, running_mean, running_var, eps, residual, act, training, stats):
        y, z, mean, rstd, var = _state["module"].bn_forward(x, wd, wp, gamma, beta, running_mean, running_var, eps,
                                                            residual, act, training)
        if training:
            stats.extend((mean, var))
        if any(ctx.needs_input_grad[:5]):
            ctx.save_for_backward(x, z, mean, rstd, wd, wp, gamma, beta)
            ctx.cfg = (residual, act, training)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, dy):
        x, z, mean, rstd, wd, wp, gamma, beta = ctx.saved_tensors
        residual, act, training = ctx.cfg
        dy = dy.contiguous(memory_format=torch.channels_last)
        if dy.dtype != torch.float32:
            dy = dy.float()
        needs = ctx.needs_input_grad
        dx, dwd, dwp, dgamma, dbeta = _state["module"].bn_backward(dy, x, z, mean, rstd, wd, wp, gamma, beta, residual,
                                                                   act, training, needs[0])
        if dwp.shape != wp.shape:
            dwp = dwp.view_as(wp)
        return (dx if needs[0] else None, dwd if needs[1] else None, dwp if needs[2] else None,
                dgamma if needs[3] else None, dbeta if needs[4] else None, *([None] * 7))


def separable_batchnorm_forward(x: torch.Tensor, depthwise_weight: torch.Tensor, pointwise_weight: torch.Tensor,
                                norm: torch.nn.BatchNorm2d, residual: bool, act: bool) -> torch.Tensor:
    """relu?(norm(pointwise(depthwise(x))) (+ x)) with the fused kernel, differentiable, as
    ``norm`` computes it: in training the batch's statistics, and ``norm``'s running statistics
    updated as PyTorch updates them; in eval its running statistics. Input as
    :func:`separable_forward`'s."""
    _check_input(x)
    for t, name in ((depthwise_weight, "depthwise_weight"), (pointwise_weight, "pointwise_weight"),
                    (norm.weight, "norm.weight"), (norm.bias, "norm.bias")):
        _check(t, name)
    cin, cout = x.shape[1], pointwise_weight.shape[0]
    if tuple(depthwise_weight.shape) != (cin, 1, 3, 3):
        raise ValueError(f"depthwise_weight: expected shape {(cin, 1, 3, 3)}, got {tuple(depthwise_weight.shape)}")
    if tuple(pointwise_weight.shape) not in ((cout, cin, 1, 1), (cout, cin)):
        raise ValueError(f"pointwise_weight: expected shape {(cout, cin, 1, 1)}, got {tuple(pointwise_weight.shape)}")
    if norm.num_features != cout or not norm.affine or not norm.track_running_stats:
        raise ValueError(f"norm: expected an affine BatchNorm2d({cout}) with running statistics")
    if residual and cin != cout:
        raise ValueError("residual: needs as many input as output channels")
    training = norm.training
    if training and x.shape[0] * x.shape[2] * x.shape[3] < 2:
        raise ValueError(f"BatchNorm needs more than one value per channel when training, got input {tuple(x.shape)}")
    if load() is None:
        raise RuntimeError("fused separable kernel unavailable (see the warning logged by pipeline.kernels.fused)")
    stats: list[torch.Tensor] = []
    y = _BatchNormSeparableFunction.apply(x, depthwise_weight, pointwise_weight, norm.weight, norm.bias,
                                          norm.running_mean, norm.running_var, float(norm.eps), bool(residual),
                                          bool(act), training, stats)
    if training:
        _update_running_statistics(norm, *stats, count=x.shape[0] * x.shape[2] * x.shape[3])
    return y


@torch.no_grad()
def _update_running_statistics(norm: torch.nn.BatchNorm2d, mean: torch.Tensor, var: torch.Tensor, count: int) -> None:
    """PyTorch's BatchNorm update: momentum (or the cumulative average where it is None) on the
    mean and the unbiased variance."""
    norm.num_batches_tracked.add_(1)
    momentum = norm.momentum if norm.momentum is not None else 1.0 / float(norm.num_batches_tracked)
    norm.running_mean.mul_(1 - momentum).add_(mean, alpha=momentum)
    norm.running_var.mul_(1 - momentum).add_(var * (count / (count - 1)), alpha=momentum)


class _DecoderFunction(torch.autograd.Function):
    """Autograd wrapper of the fused decoder; backward is once-differentiable (double backward raises)."""

    @staticmethod
    def forward(ctx, x, w1, b1, w2, b2, w3, b3, w4, b4):
        ext = _state["module"]  # decoder_forward checked that it loaded
        save = any(ctx.needs_input_grad)  # inference: no activations kept
        y, a1, a2, a3 = ext.decoder_forward(x, [w1, w2, w3, w4], [b1, b2, b3, b4], save)
        if save:
            ctx.save_for_backward(x, a1, a2, a3, w1, w2, w3, w4)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, dy):
        x, a1, a2, a3, w1, w2, w3, w4 = ctx.saved_tensors
        dy = dy.contiguous(memory_format=torch.channels_last)
        if dy.dtype != torch.float32:
            dy = dy.float()
        need_dx = ctx.needs_input_grad[0]
        grads = _state["module"].decoder_backward(dy, x, a1, a2, a3, [w1, w2, w3, w4], need_dx)
        needs = ctx.needs_input_grad
        return (grads[0] if need_dx else None, *(g if n else None for g, n in zip(grads[1:], needs[1:])))


def decoder_forward(x: torch.Tensor, weights: list[torch.Tensor] | tuple[torch.Tensor, ...],
                    biases: list[torch.Tensor] | tuple[torch.Tensor, ...]) -> torch.Tensor:
    """``Decoder.net(x)`` with the fused kernel, differentiable.

    ``x``: float32 CPU [N, c, h, w] in channels_last memory format, c divisible by 4; ``weights``
    and ``biases``: the four layers' parameters in order (ConvTranspose2d weights [c, c, 4, 4],
    [c, c/2, 4, 4], [c/2, c/4, 4, 4]; Conv2d weight [out, c/4, 3, 3]; biases [c], [c/2], [c/4],
    [out]), any memory format. Returns [N, out, 8h, 8w] channels_last. Raises ValueError for
    anything else, and RuntimeError if the extension is unavailable (check ``load()`` first).
    """
    _check_input(x)
    c = x.shape[1]
    if c % 4 or c == 0:
        raise ValueError(f"x: the channel count {c} must be a positive multiple of 4")
    weights, biases = list(weights), list(biases)
    if len(weights) != 4 or len(biases) != 4:
        raise ValueError(f"expected 4 weights and 4 biases, got {len(weights)} and {len(biases)}")
    for i, t in enumerate(weights):
        _check(t, f"weights[{i}]")
    for i, t in enumerate(biases):
        _check(t, f"biases[{i}]")
    out = weights[3].shape[0] if weights[3].dim() == 4 else 0
    shapes = [(c, c, 4, 4), (c, c // 2, 4, 4), (c // 2, c // 4, 4, 4), (out, c // 4, 3, 3)]
    for i, (t, shape) in enumerate(zip(weights, shapes)):
        if tuple(t.shape) != shape or out == 0:
            raise ValueError(f"weights[{i}]: expected shape {shape}, got {tuple(t.shape)}")
    for i, (t, n) in enumerate(zip(biases, (c, c // 2, c // 4, out))):
        if tuple(t.shape) != (n,):
            raise ValueError(f"biases[{i}]: expected shape {(n,)}, got {tuple(t.shape)}")
    if load() is None:
        raise RuntimeError("fused decoder kernel unavailable (see the warning logged by pipeline.kernels.fused)")
    return _DecoderFunction.apply(x, weights[0], biases[0], weights[1], biases[1], weights[2], biases[2],
                                  weights[3], biases[3])
