"""PNG figures for the stage reports (matplotlib, headless), written atomically."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display on robots' laptops in CI, servers
import matplotlib.pyplot as plt  # noqa: E402

from pipeline.store import atomic_file  # noqa: E402


def save(fig, path: str | Path) -> None:
    buf = io.BytesIO()
    # No "Software" tag (it names the matplotlib version): the PNG depends on the data only.
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight", metadata={"Software": None})
    plt.close(fig)
    with atomic_file(path) as f:
        f.write(buf.getvalue())


def score_histogram(scores_by_class: dict[str, list[float]], path: str | Path, threshold: float | None = None) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    bins = [i / 20 for i in range(21)]
    for cls, scores in scores_by_class.items():
        ax.hist(scores, bins=bins, alpha=0.6, label=f"{cls} ({len(scores)})")
    if threshold is not None:
        ax.axvline(threshold, color="k", linestyle="--", linewidth=1, label=f"threshold {threshold:g}")
    ax.set_xlabel("score")
    ax.set_ylabel("boxes")
    ax.set_title("pseudo-label scores")
    ax.legend()
    save(fig, path)
