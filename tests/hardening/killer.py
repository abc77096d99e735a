"""Run ``python -m pipeline ARGS`` and SIGKILL the process at an exact point of its writes.

    python killer.py POINT N ARGS...

POINT ``commit``: just before the N-th output is put in place (a complete temporary renamed over
an output, not a file inside a temporary folder; N counts from 1); ``committed``: just after it;
``aside``: on the directory fallback (no atomic exchange), between moving the N-th previous
directory aside and renaming the new one in. Used by the hardening tests: a real SIGKILL, at a
point no timer could hit reliably."""

from __future__ import annotations

import os
import signal
import sys
from pathlib import Path

sys.path.insert(0, os.getcwd())  # the project copy's pipeline package

from pipeline import store  # noqa: E402
from pipeline.cli import main  # noqa: E402

point, n, args = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
seen = {"commit": 0, "aside": 0}
real_replace, real_exchange = os.replace, store._exchange


def die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def commit(do, src, dst):
    if any(part.endswith(".tmp") for part in Path(dst).parent.parts):
        return do(src, dst)  # a file inside a temporary folder: not an output yet
    seen["commit"] += 1
    if point == "commit" and seen["commit"] == n:
        die()
    result = do(src, dst)
    if point == "committed" and seen["commit"] == n:
        die()
    return result


def replace(src, dst, **kwargs):
    if str(src).endswith(".tmp"):
        return commit(real_replace, src, dst)
    real_replace(src, dst, **kwargs)
    if ".old-" in os.path.basename(str(dst)):
        seen["aside"] += 1
        if point == "aside" and seen["aside"] == n:
            die()


def exchange(a, b):
    if point == "aside":
        return False  # the fallback of platforms without renameat2
    return commit(real_exchange, a, b)


os.replace = replace
store._exchange = exchange
raise SystemExit(main(args))
