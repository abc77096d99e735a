"""The figures' data as tables: per-epoch validation loss, label efficiency, precision-recall and
per-condition metrics, each written as one long CSV for any tool and, per init, as the small
files ``dvc plots`` draws one line per file from."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from pipeline import metrics, schema, store
from pipeline.reporting.results import as_float, fraction_keys, order_inits, per_condition


def runs_at(results: dict, fraction: str) -> list[dict]:
    return [r for r in results.get("runs", []) if f"{float(r['fraction']):g}" == fraction]


def load_curves(results: dict, curves_dir: Path | None, fraction: str) -> pd.DataFrame:
    """Long table (init, seed, run, epoch, val_loss) of the runs at ``fraction`` whose CSV exists
    (``curves_dir/<init>-<seed>/<run>.csv``, else any ``curves_dir/*/<run>.csv``)."""
    frames = []
    for r in runs_at(results, fraction) if curves_dir is not None else []:
        path = Path(curves_dir) / f"{r['init']}-{r['seed']}" / f"{r['run']}.csv"
        if not path.is_file():
            found = sorted(Path(curves_dir).glob(f"*/{r['run']}.csv"))
            if not found:
                continue
            path = found[0]
        c = pd.read_csv(path)
        if {"epoch", "val_loss"} <= set(c.columns):
            frames.append(pd.DataFrame({"init": r["init"], "seed": int(r["seed"]), "run": r["run"],
                                        "epoch": c["epoch"].astype(int), "val_loss": c["val_loss"].astype(float)}))
    if not frames:
        return pd.DataFrame(columns=["init", "seed", "run", "epoch", "val_loss"])
    return pd.concat(frames, ignore_index=True)


def mean_curve(curves: pd.DataFrame) -> pd.DataFrame:
    """Per-init mean val loss over seeds, at the epochs every seed of that init reached."""
    out = []
    for init, g in curves.groupby("init", sort=False):
        last = g.groupby("seed")["epoch"].max().min()
        m = g[g["epoch"] <= last].groupby("epoch", as_index=False)["val_loss"].mean()
        out.append(m.assign(init=init))
    return (pd.concat(out, ignore_index=True)[["init", "epoch", "val_loss"]] if out
            else pd.DataFrame(columns=["init", "epoch", "val_loss"]))


def label_efficiency(results: dict) -> pd.DataFrame:
    rows = []
    for f in fraction_keys(results):
        for init, s in results["summary"][f].items():
            row = {"init": init, "fraction": float(f), "n": int((s.get("f1") or {}).get("n") or 0)}
            for m in ("f1", "map_70_95"):
                iv = s.get(m) or {}
                row[m], row[f"{m}_lo"], row[f"{m}_hi"] = (as_float(iv.get("mean")), as_float(iv.get("lo")),
                                                          as_float(iv.get("hi")))
            rows.append(row)
    return pd.DataFrame(rows, columns=["init", "fraction", "n", "f1", "f1_lo", "f1_hi", "map_70_95",
                                       "map_70_95_lo", "map_70_95_hi"])


def pr_curves(predictions: pd.DataFrame, fraction: float, max_points: int = 1000) -> pd.DataFrame:
    """Precision-recall per init from the pooled test predictions of its seeds at ``fraction``."""
    test = predictions[(predictions["split"] == "test") & np.isclose(predictions["fraction"].astype(float), fraction)]
    out = []
    for init in order_inits(test["init"].unique()):
        g = test[test["init"] == init]
        precision, recall, thresholds = metrics.precision_recall_curve(g["prob"].to_numpy(), g["label"].to_numpy())
        if len(precision) > max_points:
            keep = np.unique(np.linspace(0, len(precision) - 1, max_points).round().astype(int))
            precision, recall, thresholds = precision[keep], recall[keep], thresholds[keep]
        out.append(pd.DataFrame({"init": init, "recall": recall, "precision": precision, "threshold": thresholds,
                                 "seeds": g["seed"].nunique()}))
    return (pd.concat(out, ignore_index=True) if out
            else pd.DataFrame(columns=["init", "recall", "precision", "threshold", "seeds"]))


def condition_table(results: dict, fraction: str) -> pd.DataFrame:
    rows = []
    for init, conds in per_condition(results, fraction).items():
        for c, v in conds.items():
            row = {"init": init, "condition": c, "patches": v["n"]}
            for m in ("f1", "map_70_95"):
                row[m], row[f"{m}_lo"], row[f"{m}_hi"] = (as_float(v[m]["mean"]), as_float(v[m]["lo"]),
                                                          as_float(v[m]["hi"]))
            rows.append(row)
    return pd.DataFrame(rows, columns=["init", "condition", "patches", "f1", "f1_lo", "f1_hi", "map_70_95",
                                       "map_70_95_lo", "map_70_95_hi"])


def _write_csv(path: Path, df: pd.DataFrame) -> None:
    with store.atomic_file(path, "w") as f:
        df.to_csv(f, index=False, float_format="%.6g")


def write_plot_data(plots_dir: Path, curves: pd.DataFrame, efficiency: pd.DataFrame, pr: pd.DataFrame,
                    conditions: pd.DataFrame) -> list[Path]:
    """Long tables for any tool, plus one file per init in sub-folders (``val_loss/<init>.csv``,
    ``label_efficiency/<init>.csv``, ``pr/<init>.csv``) for dvc's multi-file plots, one line per file."""
    plots_dir = Path(plots_dir)
    written = []
    for name, df in (("val_loss.csv", curves), ("label_efficiency.csv", efficiency), ("pr.csv", pr),
                     ("per_condition.csv", conditions)):
        _write_csv(plots_dir / name, df)
        written.append(plots_dir / name)
    per_init = {"val_loss": (mean_curve(curves), ["epoch", "val_loss"]),
                "label_efficiency": (efficiency, ["fraction", "f1", "map_70_95"]),
                "pr": (pr, ["recall", "precision", "threshold"])}
    for folder, (df, cols) in per_init.items():
        d = plots_dir / folder
        for old in d.glob("*.csv") if d.is_dir() else []:
            if old.stem not in set(df["init"]):
                old.unlink()  # an init no longer in the study must not linger in dvc plots
        for init, g in df.groupby("init", sort=False):
            _write_csv(d / f"{schema.safe_name(init)}.csv", g[cols])
            written.append(d / f"{schema.safe_name(init)}.csv")
    return written
