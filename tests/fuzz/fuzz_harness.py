"""What every fuzz property shares: the accepted outcomes, the guards and the case counts.

A reader given a damaged file must either return a result or raise the project's own error
(:class:`pipeline.errors.PipelineError`: ``InputError`` naming the file, ``imaging.FrameError``
for one undecodable frame), within a time limit, without an allocation out of proportion to the
file (the address-space limit below turns one into a ``MemoryError``), and without touching the
file. Each case is counted per reader; ``conftest.py`` prints the counts after the run.

``FUZZ_EXAMPLES`` (default 150) sets hypothesis' examples per property, ``FUZZ_CASE_SECONDS``
(default 20) the time limit of one case.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import os
import resource
import signal
from collections import Counter, defaultdict
from datetime import timedelta
from pathlib import Path

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from pipeline.errors import InputError, PipelineError

EXAMPLES = int(os.environ.get("FUZZ_EXAMPLES", "150"))
CASE_SECONDS = float(os.environ.get("FUZZ_CASE_SECONDS", "20"))
# Address space a case may add: a fixed allowance for decoders' scratch space and library threads
# plus a multiple of the input's size; a size field of 2**32 must not make a reader go beyond.
MEMORY_BASE = 384 << 20
MEMORY_PER_INPUT_BYTE = 64

SETTINGS = settings(
    max_examples=EXAMPLES,
    derandomize=True,  # the same cases on every run and in CI
    database=None,
    deadline=timedelta(seconds=CASE_SECONDS),
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow, HealthCheck.data_too_large,
                           HealthCheck.filter_too_much],
    print_blob=True,
)

CASES: Counter[str] = Counter()  # reader -> cases tried
OUTCOMES: defaultdict[str, Counter[str]] = defaultdict(Counter)  # reader -> outcome -> cases


class CaseTimeout(BaseException):
    """A case ran past CASE_SECONDS (BaseException: a reader's ``except Exception`` cannot eat it)."""


@contextlib.contextmanager
def time_limit(seconds: float = CASE_SECONDS):
    def expire(signum, frame):
        raise CaseTimeout(f"case still running after {seconds} s: the reader hangs")

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _address_space() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


@contextlib.contextmanager
def memory_limit(budget: int):
    """Lower the soft address-space limit to what the process uses now plus ``budget``."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = _address_space() + budget
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def digest(path: Path) -> str:
    """Hash of a file, or of every file below a folder (names and bytes)."""
    path = Path(path)
    h = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for p in files:
        h.update(str(p.relative_to(path) if path.is_dir() else p.name).encode() + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()


_MEMORY_WORDS = ("MemoryError", "Failed to allocate", "Insufficient memory", "cannot allocate", "bad_alloc",
                 "Out of memory", "out of memory")


def _chain(exc: BaseException):
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def _check_error(exc: PipelineError, path: Path) -> None:
    for e in _chain(exc):
        assert not isinstance(e, MemoryError), f"allocation out of proportion to the input, reported as {exc!r}"
    assert not any(w in str(exc) for w in _MEMORY_WORDS), f"allocation failure reported as {exc!r}"
    if isinstance(exc, InputError):
        named = exc.path.resolve()
        target = Path(path).resolve()
        assert named == target or target in named.parents or named in target.parents, (
            f"InputError names {exc.path}, not the input {path}: {exc}")


def check_messages(lines: list[str]) -> None:
    """Report lines (problems, skipped frames) must not hide an allocation failure or a hang."""
    for line in lines:
        assert not any(w in line for w in _MEMORY_WORDS), f"allocation failure hidden in the report: {line}"


def run_case(reader: str, path: Path, consume) -> str:
    """Run ``consume(path)`` under the guards; returns the outcome: the error type, or what
    ``consume`` returns (a short description of a result), "ok" where it returns None."""
    path = Path(path)
    before = digest(path)
    size = sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else path.stat().st_size
    outcome = "ok"
    try:
        with time_limit(), memory_limit(MEMORY_BASE + MEMORY_PER_INPUT_BYTE * size):
            outcome = consume(path) or "ok"
    except PipelineError as exc:
        _check_error(exc, path)
        outcome = type(exc).__name__
    finally:
        CASES[reader] += 1
    assert digest(path) == before, f"reading changed the input {path}"
    OUTCOMES[reader][outcome] += 1
    return outcome


def finite(*values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


# --- mutations of a valid file ----------------------------------------------------------------

HUGE = [0xFFFFFFFF, 0xFFFFFFFE, 0x7FFFFFFF, 0x80000000, 0x00FFFFFF, 0x10000000, 1 << 40, (1 << 63) - 1,
        0xFFFFFFFFFFFFFFFF]


@st.composite
def damaged(draw, data: bytes, fields: list[tuple[int, int]] = (), start: int = 0):
    """``data`` damaged by a few of: a cut, flipped or replaced bytes, a size field overwritten
    with a huge or off-by-some value (``fields``: (offset, width in bytes) of the file's size and
    count fields), a deleted or duplicated range; all at or after byte ``start``."""
    out = bytearray(data)
    fields = [f for f in fields if f[0] >= start]
    ops = draw(st.lists(st.sampled_from(["cut", "flip", "set", "field", "field", "delete", "repeat"]),
                        min_size=1, max_size=4))
    for op in ops:
        if not out:
            break
        if op == "cut":
            del out[draw(st.integers(min(start, len(out) - 1), len(out) - 1)):]
        elif op == "flip":
            at = draw(st.integers(min(start, len(out) - 1), len(out) - 1))
            out[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "set":
            at = draw(st.integers(min(start, len(out) - 1), len(out) - 1))
            out[at] = draw(st.integers(0, 255))
        elif op == "field":
            if fields and draw(st.integers(0, 4)) > 0:
                at, width = draw(st.sampled_from(list(fields)))
            else:
                at = draw(st.integers(min(start, len(out) - 1), len(out) - 1))
                width = draw(st.sampled_from([1, 2, 4, 8]))
            old = int.from_bytes(out[at : at + width].ljust(width, b"\0"), "little")
            mask = (1 << 8 * width) - 1
            value = draw(st.one_of(st.sampled_from(HUGE), st.integers(0, mask),
                                   st.integers(-64, 64).map(lambda d, old=old: old + d),
                                   st.just(len(data)), st.just(len(data) + 1))) & mask
            out[at : at + width] = value.to_bytes(width, "little")[: len(out) - at]
        elif op == "delete":
            at = draw(st.integers(min(start, len(out) - 1), len(out) - 1))
            del out[at : at + draw(st.integers(1, 64))]
        elif op == "repeat":
            at = draw(st.integers(min(start, len(out) - 1), len(out) - 1))
            out[at:at] = out[at : at + draw(st.integers(1, 64))]
    return bytes(out)


def cut_offsets(size: int, every_below: int = 512, most: int = 400) -> list[int]:
    """Every offset of the first ``every_below`` bytes (headers), then about ``most`` offsets
    spread over the rest (every offset where the rest is that short)."""
    head = list(range(min(size, every_below)))
    rest = range(len(head), size)
    stride = max(1, -(-len(rest) // most))
    return head + list(rest[::stride])
