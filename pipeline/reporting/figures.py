"""The report's PNG figures (matplotlib, through pipeline.plots): validation loss per epoch, label
efficiency, precision-recall, per condition and the pretext curves, drawn from the plot-data
tables, each initialisation in the same colour on every figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.reporting.plotdata import mean_curve
from pipeline.reporting.results import init_name, order_inits

_COLOURS = {"maml": "tab:red", "edge": "tab:blue", "triplet": "tab:green", "colorization": "tab:purple",
            "random": "tab:gray"}
_EXTRA_COLOURS = ("tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")


def colour(init: str, inits: list[str]) -> str:
    if init in _COLOURS:
        return _COLOURS[init]
    extra = [i for i in inits if i not in _COLOURS]
    return _EXTRA_COLOURS[extra.index(init) % len(_EXTRA_COLOURS)] if init in extra else "black"


def _no_data(ax, text: str = "no data") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes)


def _yerr(y, lo, hi, bounds=(0.0, 1.0)):
    """Error bars from an interval, clipped to ``bounds`` (a t-interval over three seeds can
    reach past what F1 or AP can be); None where no interval exists (a single seed)."""
    if not (np.isfinite(lo).any() or np.isfinite(hi).any()):
        return None
    lo, hi = np.clip(lo, *bounds), np.clip(hi, *bounds)
    return np.vstack([np.where(np.isfinite(lo), np.maximum(y - lo, 0), 0),
                      np.where(np.isfinite(hi), np.maximum(hi - y, 0), 0)])


def plot_val_loss(curves: pd.DataFrame, path: Path, fraction: str) -> None:
    from pipeline import plots

    fig, ax = plots.plt.subplots(figsize=(7, 4))
    inits = order_inits(curves["init"].unique())
    means = mean_curve(curves)
    for init in inits:
        c = colour(init, inits)
        for _, g in curves[curves["init"] == init].groupby("seed"):
            ax.plot(g["epoch"], g["val_loss"], color=c, linewidth=0.8, alpha=0.45)
        m = means[means["init"] == init]
        n = curves.loc[curves["init"] == init, "seed"].nunique()
        ax.plot(m["epoch"], m["val_loss"], color=c, linewidth=2.4, label=f"{init_name(init)} (n={n})")
    if not inits:
        _no_data(ax, "no per-epoch curves found")
    else:
        ax.legend(fontsize=8)
    ax.set_xlabel("epoch")
    ax.set_ylabel("validation loss")
    ax.set_title(f"Validation loss per initialisation (label fraction {fraction}; thin: seeds, bold: mean)")
    plots.save(fig, path)


def plot_label_efficiency(eff: pd.DataFrame, path: Path, x: str = "fraction",
                          xlabel: str = "labelled fraction of the train split",
                          title: str = "Label efficiency (mean and 95% interval over seeds, clipped to [0, 1])") -> None:
    """F1 and mAP@0.70-0.95 per init against ``x`` (a column of ``eff``: the label fraction, or
    the labelled frames), on a log axis."""
    from pipeline import plots

    fig, axes = plots.plt.subplots(1, 2, figsize=(11, 4.2), layout="constrained")
    inits = order_inits(eff["init"].unique())
    for ax, m, label in ((axes[0], "f1", "test F1"), (axes[1], "map_70_95", "test mAP@0.70–0.95")):
        for k, init in enumerate(inits):
            g = eff[eff["init"] == init].sort_values(x)
            xs = g[x].to_numpy(float) * (1 + 0.03 * (k - (len(inits) - 1) / 2))  # keep bars apart
            y = g[m].to_numpy()
            lo, hi = g[f"{m}_lo"].to_numpy(), g[f"{m}_hi"].to_numpy()
            err = _yerr(y, lo, hi)
            ax.errorbar(xs, y, yerr=err, marker="o", capsize=3, color=colour(init, inits), label=init_name(init))
        if len(eff) and eff[x].min() > 0:
            ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label)
        if inits:
            ax.legend(fontsize=8)
        else:
            _no_data(ax)
        ax.set_ylim(0, 1.02)
    fig.suptitle(title)
    plots.save(fig, path)


def plot_pr(pr: pd.DataFrame, path: Path, fraction: str) -> None:
    from pipeline import plots

    fig, ax = plots.plt.subplots(figsize=(5.5, 5))
    inits = order_inits(pr["init"].unique())
    for init in inits:
        g = pr[pr["init"] == init]
        ax.step(g["recall"], g["precision"], where="post", color=colour(init, inits),
                label=f"{init_name(init)} ({int(g['seeds'].iloc[0])} seeds pooled)")
    if inits:
        ax.legend(fontsize=8)
    else:
        _no_data(ax)
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_title(f"Ball vs no ball, test patches (label fraction {fraction})")
    plots.save(fig, path)


def plot_conditions(cond: pd.DataFrame, path: Path, fraction: str) -> None:
    from pipeline import plots

    fig, axes = plots.plt.subplots(1, 2, figsize=(11, 4.2), layout="constrained")
    inits = order_inits(cond["init"].unique())
    conditions = sorted(cond["condition"].unique())
    width = 0.8 / max(len(inits), 1)
    for ax, m, label in ((axes[0], "f1", "test F1"), (axes[1], "map_70_95", "test mAP@0.70–0.95")):
        for k, init in enumerate(inits):
            g = cond[cond["init"] == init].set_index("condition").reindex(conditions)
            y = g[m].to_numpy(float)
            lo, hi = g[f"{m}_lo"].to_numpy(float), g[f"{m}_hi"].to_numpy(float)
            err = _yerr(y, lo, hi)
            ax.bar(np.arange(len(conditions)) + (k - (len(inits) - 1) / 2) * width, np.nan_to_num(y), width,
                   yerr=err, capsize=2, color=colour(init, inits), label=init_name(init))
        ax.set_xticks(np.arange(len(conditions)), conditions, rotation=15)
        ax.set_ylabel(label)
        ax.set_ylim(0, 1.02)
        if inits:
            ax.legend(fontsize=7)
        else:
            _no_data(ax)
    fig.suptitle(f"Per condition (label fraction {fraction}; mean and 95% interval over seeds, clipped to [0, 1])")
    plots.save(fig, path)


def plot_pretext(pretext_dir: Path, path: Path) -> bool:
    from pipeline import plots

    files = sorted(Path(pretext_dir).glob("*.csv"))
    curves = [(f.stem, pd.read_csv(f)) for f in files]
    curves = [(n, c) for n, c in curves if {"epoch", "val_loss"} <= set(c.columns)]
    if not curves:
        return False
    fig, ax = plots.plt.subplots(figsize=(6, 3.5))
    for name, c in curves:
        ax.plot(c["epoch"], c["val_loss"], label=name)
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_ylabel("pretext validation loss")
    ax.legend(fontsize=8)
    plots.save(fig, path)
    return True
