"""results.json as the report reads it: its numbers (null for NaN) and seed intervals as text, its
label fractions, the initialisations in the paper's order and names, and the per-condition
intervals over seeds. The report's sections, plot data and figures all go through these, so they
name, order and round alike."""

from __future__ import annotations

import math

from pipeline import metrics

# The paper's row names, and its row order (inits not in the paper follow, alphabetically).
PAPER_NAMES = {"maml": "MAML", "edge": "Edge Detection", "triplet": "Triplet Loss",
               "colorization": "Colorization (MSE)", "random": "Base Model (Random Init)"}
INIT_ORDER = ("maml", "edge", "triplet", "colorization", "random")


def as_float(x) -> float:
    """A JSON number (null for NaN, see store.finite) as a float."""
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else math.nan


def fmt_interval(iv: dict | None, digits: int = 4, sign: bool = False, n_expected: int | None = None) -> str:
    """``mean ± half-width`` of an interval dict (metrics.interval); just the mean for n=1;
    ``(n=k)`` appended when k differs from ``n_expected`` (or always when that is None and k=1)."""
    if not iv:
        return "—"
    mean, hi, n = as_float(iv.get("mean")), as_float(iv.get("hi")), int(iv.get("n") or 0)
    if n == 0 or not math.isfinite(mean):
        return "—"
    text = f"{mean:+.{digits}f}" if sign else f"{mean:.{digits}f}"
    if n >= 2 and math.isfinite(hi):
        text += f" ± {hi - mean:.{digits}f}"
    if (n_expected is None and n < 2) or (n_expected is not None and n != n_expected):
        text += f" (n={n})"
    return text


def fmt_number(x, digits: int = 4) -> str:
    """A JSON number with ``digits`` decimals; a dash where it is null or NaN."""
    v = as_float(x)
    return f"{v:.{digits}f}" if math.isfinite(v) else "—"


def fraction_keys(results: dict) -> list[str]:
    return sorted(results.get("summary", {}), key=float)


def order_inits(inits) -> list[str]:
    inits = set(inits)
    return [i for i in INIT_ORDER if i in inits] + sorted(inits - set(INIT_ORDER))


def init_name(init: str) -> str:
    return PAPER_NAMES.get(init, init)


def per_condition(results: dict, fraction: str) -> dict[str, dict[str, dict[str, dict]]]:
    """{init: {condition: {"f1": interval, "map_70_95": interval, "n": patches}}} over seeds at ``fraction``."""
    runs = [r for r in results.get("runs", []) if f"{float(r['fraction']):g}" == fraction]
    out: dict = {}
    for init in order_inits({r["init"] for r in runs}):
        mine = [r for r in runs if r["init"] == init]
        conditions = sorted({c for r in mine for c in r.get("test", {}).get("per_condition", {})})
        out[init] = {}
        for c in conditions:
            rows = [r["test"]["per_condition"][c] for r in mine if c in r["test"].get("per_condition", {})]
            out[init][c] = {m: metrics.interval([as_float(x.get(m)) for x in rows]) for m in ("f1", "map_70_95")}
            out[init][c]["n"] = int(rows[0].get("n", 0)) if rows else 0
    return out
