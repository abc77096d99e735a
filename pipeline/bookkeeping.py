"""What every training run keeps besides its maths, the same for ``training.fit`` (epochs) and
``meta_learning.meta_train`` (meta-iterations): the saved state and resuming from it, the settings'
fingerprint, the best weights so far, the history as CSV and dvclive metrics, the progress bar.

The state is one ``torch.save`` dict written atomically (a kill never leaves half a file); a run
resumes from it only when it was saved with the same fingerprint (the settings that change the
maths), else it starts afresh with a warning.

dvclive and resuming: ``Live(resume=True)`` continues from the step in its own ``metrics.json``
and appends to its TSVs, so a crash between dvclive's write and the state's leaves duplicated or
missing rows. dvclive's resume is therefore never used: the history lives in the state, and a
resumed run starts a fresh ``Live`` (which clears its folder) and replays that history first.
dvclive runs with ``save_dvc_exp=False, dvcyaml=None``: it writes nothing outside its folder,
needs no Git repository and never touches ``dvc.yaml``.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import logging
import math
import random
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from pipeline.errors import InputError
from pipeline.store import atomic_file

log = logging.getLogger(__name__)

STATE_FORMAT = "ssl-ball-train-state"
STATE_VERSION = 2


def cpu_copy(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A detached CPU copy of a state_dict (the best weights must not follow later steps)."""
    return {k: v.detach().to("cpu", copy=True) for k, v in state.items()}


def rng_states() -> dict:
    """Python's, numpy's, torch's (and CUDA's) global generator states, in torch.load-safe types."""
    kind, keys, pos, has_gauss, gauss = np.random.get_state()
    states = {
        "python": random.getstate(),
        "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "gauss": float(gauss)},
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_rng_states(states: dict) -> None:
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    n = states["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch's CPU threads set to ``n`` inside the block (0: as they are), restored after."""
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def load_state(path: Path) -> dict:
    """A saved training state, or an InputError naming the file and what is wrong with it."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for damaged files
        raise InputError(path, f"unreadable training state ({type(e).__name__}: {e}); "
                               "delete it to start afresh") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise InputError(path, "not a training state of this pipeline")
    if state.get("version") != STATE_VERSION:
        raise InputError(path, f"training state version {state.get('version')!r}; this code reads {STATE_VERSION}")
    return state


def _columns(history: list[dict]) -> list[str]:
    first = ["epoch", "train_loss", "val_loss"]
    last = ["lr"]
    middle = sorted({k for row in history for k in row} - set(first) - set(last))
    return first + middle + last


def write_history_csv(path: str | Path, history: list[dict], columns: list[str] | None = None) -> None:
    """The whole history as CSV, atomically (a crash never leaves a truncated file).

    ``columns``: the header in this order (default: the training loop's epoch, train_loss,
    val_loss, ..., lr); a row without a column's value leaves its cell empty."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, columns or _columns(history), lineterminator="\n", extrasaction="ignore")
    writer.writeheader()
    for row in history:
        writer.writerow({k: (f"{v:.8g}" if isinstance(v, float) else v) for k, v in row.items()})
    with atomic_file(path, "w") as f:
        f.write(buf.getvalue())


class Live:
    """dvclive, started fresh and fed the history so far (see the module docstring), or nothing."""

    def __init__(self, directory: Path | None, history: list[dict]):
        self.live = None
        if directory is None:
            return
        from dvclive import Live as DvcLive

        logging.getLogger("dvclive").setLevel(logging.WARNING)
        try:
            self.live = DvcLive(str(directory), save_dvc_exp=False, dvcyaml=None, report=None)
        except Exception as exc:  # noqa: BLE001 - e.g. scmrepo's SCMError in a Git repo without commits
            warnings.warn(f"dvclive could not look at the Git / DVC repository ({type(exc).__name__}: {exc}); "
                          "logging without it", stacklevel=2)

            class RepoFreeLive(DvcLive):
                """dvclive without its Git / DVC lookups, which serve only experiments (off here):
                the same files."""

                def _init_dvc(self):
                    pass

            self.live = RepoFreeLive(str(directory), save_dvc_exp=False, dvcyaml=None, report=None)
        for row in history:
            self.log(row)

    def log(self, row: dict) -> None:
        if self.live is None:
            return
        for k, v in row.items():
            if k not in ("epoch", "iteration") and isinstance(v, (int, float)):
                self.live.log_metric(k, v)
        self.live.next_step()

    def close(self) -> None:
        if self.live is not None:
            self.live.end()


@dataclass
class Best:
    """The lowest validation value so far, its 1-based epoch / iteration and a copy of its weights."""

    value: float = math.inf
    index: int = 0
    weights: dict[str, torch.Tensor] = field(default_factory=dict, repr=False)

    def offer(self, value: float, index: int, model: nn.Module) -> bool:
        """Keep ``model``'s weights when ``value`` is lower than the best so far; whether it was."""
        if not value < self.value:
            return False
        self.value, self.index, self.weights = value, index, cpu_copy(model.state_dict())
        return True


class RunBook:
    """The bookkeeping of one run. Use: ``state = book.resume(resume)`` (restore the maths from
    it), then ``with book.running(total, done, ...)``: ``book.advance()`` per step, ``book.record(row)``
    per epoch / iteration, ``book.save(...)`` where the state is to be kept. On leaving the block
    the bar and dvclive close, and the CSV exists even when no row was recorded."""

    def __init__(self, name: str, fingerprint: dict, state_path: str | Path | None, *, row: str = "epoch",
                 metrics_csv: str | Path | None = None, csv_columns: list[str] | None = None,
                 live_dir: str | Path | None = None, kind: str | None = None):
        self.name = name
        self.row = row  # what one row of the history is: epoch, iteration
        self.fingerprint = json.loads(json.dumps(fingerprint))  # as it reads back from the state
        self.state_path = Path(state_path) if state_path else None
        self.metrics_csv = Path(metrics_csv) if metrics_csv else None
        self.csv_columns = csv_columns
        self.live_dir = Path(live_dir) if live_dir else None
        self.kind = kind
        self.history: list[dict] = []
        self._live: Live | None = None
        self._bar = None

    def resume(self, resume: bool) -> dict | None:
        """The saved state to continue from (its ``history`` becomes this run's), or None: not
        asked, no state, or one saved with other settings (a warning says which)."""
        if not resume or self.state_path is None:
            return None
        if not self.state_path.is_file():
            log.debug("no training state at %s: starting afresh", self.state_path)
            return None
        state = load_state(self.state_path)
        if state.get("fingerprint") != self.fingerprint:
            # Not this run any more: continuing would mix two settings' maths.
            log.warning("%s was saved with other settings (%s, now %s): not resuming, %s starts afresh",
                        self.state_path, state.get("fingerprint"), self.fingerprint, self.name)
            return None
        self.history = state["history"]
        log.info("resuming %s from %s %d (%s)", self.name, self.row, len(self.history), self.state_path)
        return state

    @contextlib.contextmanager
    def running(self, total: int, done: int, unit: str, progress: bool, desc: str | None = None,
                position: int = 0) -> Iterator[RunBook]:
        """dvclive (fed the history so far) and, with ``progress``, a bar of ``total`` ``unit``s
        labelled ``desc`` (default: the run's name) on line ``position`` (runs side by side)."""
        self._live = Live(self.live_dir, self.history)
        try:
            if progress:
                from tqdm import tqdm

                self._bar = tqdm(total=total, initial=done, desc=desc or self.name, unit=unit, dynamic_ncols=True,
                                 position=position)
            yield self
        finally:
            if self._bar is not None:
                self._bar.close()
                self._bar = None
            self._live.close()
        if self.metrics_csv is not None and (not self.history or not self.metrics_csv.is_file()):
            write_history_csv(self.metrics_csv, self.history, self.csv_columns)

    def advance(self, **postfix) -> None:
        """One step done (the bar moves; ``postfix`` shows beside it)."""
        if self._bar is not None:
            self._bar.update()
            if postfix:
                self._bar.set_postfix(postfix, refresh=False)

    def show(self, **postfix) -> None:
        if self._bar is not None:
            self._bar.set_postfix(postfix)

    def record(self, row: dict) -> None:
        """One epoch's / iteration's row: into the history, the CSV (rewritten whole) and dvclive."""
        self.history.append(row)
        if self.metrics_csv is not None:
            write_history_csv(self.metrics_csv, self.history, self.csv_columns)
        if self._live is not None:
            self._live.log(row)

    def save(self, model: nn.Module, **fields) -> None:
        """The state, atomically: header, fingerprint, ``model``'s weights, then ``fields`` (and
        the history) as given."""
        if self.state_path is None:
            return
        state = {"format": STATE_FORMAT, "version": STATE_VERSION, **({"kind": self.kind} if self.kind else {}),
                 "fingerprint": self.fingerprint, "model": cpu_copy(model.state_dict()), **fields,
                 "history": self.history}
        with atomic_file(self.state_path) as f:
            torch.save(state, f)
