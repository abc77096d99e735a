"""Full-frame AP of detect runs as the report and the model card show it: the ``--metrics`` files
the detect stage writes, read back (:func:`read_detect_metrics`), and one table row per run
(:func:`full_frame_rows`, under :data:`FULL_FRAME_HEADER`), so both documents show the same table.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path

from pipeline.errors import InputError


def read_detect_metrics(paths: Iterable[str | Path]) -> list[dict]:
    """The ``--metrics`` files of detect runs (missing files left out), for the report and the
    model card: each ``{"name", "full_frame": frame_ap's dict, ...}`` or ``{"name", "skipped"}``."""
    out = []
    for path in paths:
        path = Path(path)
        if not path.is_file():
            continue
        try:
            entry = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(path, f"not a detect metrics JSON file ({exc})") from None
        if not isinstance(entry, dict) or not ("full_frame" in entry or "skipped" in entry):
            raise InputError(path, "not a detect metrics file (no full_frame or skipped entry)")
        out.append({"name": entry.get("name") or path.stem, **entry})
    return out


FULL_FRAME_HEADER = ["frames", "labelled frames", "balls", "AP@0.5", "AP@0.75", "mAP@0.70:0.95", "proposals",
                     "candidates / frame"]


def full_frame_rows(entries: list[dict]) -> list[list[str]]:
    """One row per detect run (name first, then :data:`FULL_FRAME_HEADER`), for tables."""
    rows = []
    for e in entries:
        if "full_frame" not in e:
            rows.append([e["name"], e.get("skipped", "not run"), *[""] * (len(FULL_FRAME_HEADER) - 1)])
            continue
        m = e["full_frame"]
        cands = e.get("candidates_per_frame") or {}
        rows.append([e["name"], str(m.get("frames_processed", e.get("frames", "?"))), str(m.get("frames", "?")),
                     str(m.get("balls", "?")), _fmt3(m.get("ap50")), _fmt3(m.get("ap75")), _fmt3(m.get("map_70_95")),
                     str(e.get("generator", "?")), f"{cands.get('mean', float('nan')):.1f}"])
    return rows


def _fmt3(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.3f}"

