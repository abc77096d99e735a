"""The study report: the paper's tables beside ours, plots, dvc plot data and a static HTML page."""

from __future__ import annotations

import json
import math
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from pipeline import report, schema, store
from pipeline.evaluate import REPORTED, EvaluateResult, _aggregate, write
from pipeline.reporting.results import order_inits

EVIL = "<script>alert(1)</script>"
CONDITIONS = ("indoor", EVIL)
SIZE = 16


def _patches(out: Path, n: int = 12) -> pd.DataFrame:
    """A splits folder with ``n`` test patches: balls, random and hard negatives, two conditions."""
    rng = np.random.default_rng(0)
    rows = []
    for i in range(n):
        label = int(i % 3 == 0)
        kind = "positive" if label else ("hard" if i % 3 == 1 else "random")
        x, y, r = (0.5, 0.5, 0.25) if label else (math.nan,) * 3
        rows.append({"patch_id": f"p{i:03d}", "frame_id": f"f{i:03d}", "source": "s", "camera": "upper",
                     "condition": CONDITIONS[i % 2], "label": label, "kind": kind, "x": x, "y": y, "r": r,
                     "cut_by_border": False, "window_x": 0.0, "window_y": 0.0, "window_size": float(SIZE),
                     "origin": "pseudo", "size": SIZE,
                     "pixels": rng.integers(0, 255, (SIZE, SIZE, 3), dtype=np.uint8).tobytes(), "split": "test"})
    df = pd.DataFrame(rows)
    out.mkdir(parents=True, exist_ok=True)
    store.write_table(out / "patches.parquet", df, schema.PATCHES)
    return df


def _run(init: str, seed: int, fraction: float, f1: float) -> dict:
    scores = {m: 0.5 + 0.01 * seed for m in REPORTED}
    scores["f1"] = f1
    scores["hard_negatives"] = {"f1": f1 - 0.05}
    scores["per_condition"] = {c: {"f1": f1 - 0.1 * k, "map_70_95": 0.3 + 0.01 * seed, "n": 6}
                               for k, c in enumerate(CONDITIONS)}
    return {"run": f"{init}-{seed}-{fraction:g}", "init": init, "seed": seed, "fraction": fraction,
            "checkpoint": f"models/finetuned/{init}/{init}-{seed}-{fraction:g}.pt", "best_epoch": 3,
            "train_patches": 100, "val": {"loss": 0.2 - 0.01 * seed + (0.05 if init == "random" else 0)},
            "test": scores}


# F1 at fraction 1: maml over seeds 0, 1, 2 -> mean 0.84, sd 0.04, half-width t(2) 4.303 * 0.04 / sqrt(3).
F1 = {"maml": (0.80, 0.84, 0.88), "random": (0.70, 0.71, 0.75)}


def _study(tmp: Path, inits=("maml", "random"), seeds=(0, 1, 2), fractions=(0.5, 1.0), curves: bool = True) -> dict:
    patches = _patches(tmp / "splits")
    runs = [_run(i, s, f, F1[i][s] - (0.1 if f < 1 else 0)) for i in inits for s in seeds for f in fractions]
    rng = np.random.default_rng(1)
    frames = []
    for r in runs:
        frames.append(pd.DataFrame({
            "run": r["run"], "init": r["init"], "seed": r["seed"], "fraction": r["fraction"],
            "patch_id": patches["patch_id"], "split": "test", "condition": patches["condition"],
            "kind": patches["kind"], "label": patches["label"], "x": patches["x"], "y": patches["y"],
            "r": patches["r"], "prob": rng.uniform(0, 1, len(patches)), "px": 0.45, "py": 0.55, "pr": 0.2}))
        if curves:
            c = tmp / "curves" / f"{r['init']}-{r['seed']}"
            c.mkdir(parents=True, exist_ok=True)
            epochs = 4 + r["seed"]
            pd.DataFrame({"epoch": range(1, epochs + 1), "train_loss": 1.0,
                          "val_loss": [1 / (e + r["seed"]) for e in range(1, epochs + 1)]}).to_csv(
                c / f"{r['run']}.csv", index=False)
    protocol = {"test_patches": len(patches), "balls": 4, "random_negatives": 4, "hard_negatives": 4,
                "negatives_per_ball": 2.0, "hard_share_of_negatives": 0.5,
                "conditions": {c: 6 for c in CONDITIONS}}
    results = {"protocol": protocol, "runs": runs, **_aggregate(runs)}
    write(EvaluateResult(results, pd.concat(frames, ignore_index=True)), tmp / "results.json", tmp / "pred.parquet")
    return results


def _write(tmp: Path, with_stage_reports: bool = True) -> report.ReportResult:
    side = tmp / "side"
    if with_stage_reports:
        store.write_json(side / "audit.json", {
            "frames_in_store": 10, "frames_reviewed": 10, "frames_unreviewed": 0, "iou": 0.5, "moved_iou": 0.9,
            "pair_iou": 0.1, "keep_unreviewed": False,
            "classes": {"ball": {"kept": 7, "moved": 2, "deleted": 3, "added": 1, "frames_changed": 4,
                                 "pseudo_boxes": 12, "refined_boxes": 10, "precision": 0.75, "recall": 0.9}}})
        store.write_json(side / "quality.json", {
            "backend": "classical", "backend_version": "2", "frames": 10, "boxes": {"ball": 12}, "score_threshold": 0.6,
            "quality": {"iou": 0.5, "ball": {"tp": 9, "fp": 3, "fn": 1, "precision": 0.75, "recall": 0.9},
                        "per_condition": {EVIL: {"tp": 1, "fp": 0, "fn": 0, "precision": 1.0, "recall": 1.0}}}})
        store.write_json(side / "summary.json", {
            "group_by": "source", "seed": 0, "fractions": {"train": 0.7, "val": 0.15, "test": 0.15},
            "splits": {"test": {"frames": 12, "groups": 1, "patches": 12, "positives": 4, "share": 1.0,
                                "per_condition": {c: 6 for c in CONDITIONS}}}})
    return report.write_report(tmp / "results.json", tmp / "pred.parquet", tmp / "splits", tmp / "curves",
                               side / "audit.json", side / "quality.json", side / "summary.json",
                               tmp / "metrics" / "results.md", tmp / "metrics" / "plots",
                               tmp / "reports" / "index.html")


class _Checker(HTMLParser):
    VOID = {"meta", "img", "br", "hr", "link", "input"}

    def __init__(self):
        super().__init__()
        self.stack, self.images, self.problems, self.scripts = [], [], [], 0

    def handle_starttag(self, tag, attrs):
        if tag == "script":
            self.scripts += 1
        if tag == "img":
            self.images.append(dict(attrs)["src"])
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.problems.append(f"</{tag}> closes {self.stack[-1:] or 'nothing'}")
        else:
            self.stack.pop()


def _parse(path: Path) -> _Checker:
    checker = _Checker()
    checker.feed(path.read_text(encoding="utf-8"))
    checker.close()
    assert not checker.problems and checker.stack == [], (checker.problems, checker.stack)
    return checker


def test_report_tables_plots_and_page(tmp_path):
    _study(tmp_path)
    result = _write(tmp_path)
    md = result.markdown.read_text(encoding="utf-8")
    # The paper's numbers, copied from its Tables 1 and 2.
    for number in ("0.90398", "1.72119", "0.80776", "0.41502", "0.38501"):
        assert number in md
    half = 4.303 * 0.04 / math.sqrt(3)
    assert f"{half:.4f}" == "0.0994" and "0.8400 ± 0.0994" in md
    assert "simulated" in md and "single training run" in md
    # Paired differences: maml - random = 0.10, 0.13, 0.13 -> interval excludes 0.
    assert "Differences from random" in md and report.BEYOND + " |" in md
    assert "hard negatives" in md and "lowest mean validation loss" in md

    for path in result.figures:
        assert cv2.imread(str(path)) is not None, path
    plots = tmp_path / "metrics" / "plots"
    val = pd.read_csv(plots / "val_loss.csv")
    assert list(val.columns[:2]) == ["init", "seed"] and {"epoch", "val_loss"} <= set(val.columns)
    assert len(val) == sum(4 + s for s in (0, 1, 2)) * 2
    assert (plots / "val_loss" / "maml.csv").is_file() and (plots / "pr" / "random.csv").is_file()
    eff = pd.read_csv(plots / "label_efficiency.csv")
    assert sorted(eff["fraction"].unique()) == [0.5, 1.0]

    page = result.html
    checker = _parse(page)
    assert checker.scripts == 0 and EVIL not in page.read_text() and "&lt;script&gt;" in page.read_text()
    gallery = [s for s in checker.images if "gallery" in s]
    assert len(gallery) == len(result.gallery) == 12  # 8 no-ball + 4 ball patches of the best run
    for src in checker.images:
        assert not src.startswith(("http", "/")) and cv2.imread(str(page.parent / src)) is not None, src
    text = page.read_text()
    assert "Refinement audit" in text and "kept" in text and "Not available" not in text
    assert "are left out of the final labels" in text and ": False" not in text  # prose, not a Python literal


def test_full_frame_detection_comes_first_with_overlays(tmp_path):
    _study(tmp_path)
    det = tmp_path / "detect"
    store.write_json(det / "demo.json", {"name": "demo test frames", "generator": "classical", "frames": 12,
                                         "candidates_per_frame": {"mean": 40.0},
                                         "full_frame": {"ap50": 0.4321, "ap75": 0.2, "map_70_95": 0.1234,
                                                        "frames": 12, "balls": 7, "by_radius": {  # sorted as text
                                                            ">32": {"ap50": 0.9, "map_70_95": 0.5, "balls": 2},
                                                            "0-8": {"ap50": 0.1, "map_70_95": 0.0, "balls": 5},
                                                            "8-16": {"ap50": None, "map_70_95": None,
                                                                     "balls": 0}}}})
    store.write_json(det / "real.json", {"name": "RoboEireann", "skipped": "skipped: ../x not present"})
    (det / "demo" / "overlays").mkdir(parents=True)
    cv2.imwrite(str(det / "demo" / "overlays" / "f1.png"), np.zeros((48, 64, 3), np.uint8))
    side = tmp_path / "side"
    result = report.write_report(tmp_path / "results.json", tmp_path / "pred.parquet", tmp_path / "splits",
                                 tmp_path / "curves", side / "a.json", side / "q.json", side / "s.json",
                                 tmp_path / "results.md", tmp_path / "plots", tmp_path / "reports" / "index.html",
                                 detect_metrics=[det / "demo.json", det / "real.json"], overlays=[det / "demo"],
                                 headline_json=tmp_path / "headline.json")
    # The DVC metrics: a handful of figures, the skipped detect run left out, not hundreds of columns.
    results = json.loads((tmp_path / "results.json").read_text())
    top, low = results["summary"]["1"], results["summary"]["0.5"]
    best = results["best"]["init"]
    assert json.loads((tmp_path / "headline.json").read_text()) == {
        "frame_ap50": {"demo-test-frames": 0.4321}, "frame_map": {"demo-test-frames": 0.1234},
        "best": {"init": best, "f1": round(top[best]["f1"]["mean"], 4), "iou": round(top[best]["iou"]["mean"], 4),
                 "map": round(top[best]["map_70_95"]["mean"], 4)},
        "f1": {i: round(top[i]["f1"]["mean"], 4) for i in order_inits(top)},
        "f1_50pct": {i: round(low[i]["f1"]["mean"], 4) for i in order_inits(low)}}
    md = result.markdown.read_text(encoding="utf-8")
    headline = md.split("## Headline")[1].split("\n- ")[1]
    assert headline.startswith("Full-frame ball AP@0.5 0.432, mAP@0.70–0.95 0.123 on demo test frames")
    first_section = md.split("\n## ")[2]
    assert first_section.startswith("Full-frame ball detection")
    assert "| demo test frames | 12 | 12 | 7 | 0.432 | 0.200 | 0.123 | classical | 40.0 |" in first_section
    assert "| RoboEireann | skipped: ../x not present |" in first_section
    assert "| set | radius 0-8 px | radius 8-16 px | radius >32 px |" in first_section
    assert "| demo test frames | 0.100 / 0.000 (5) | – | 0.900 / 0.500 (2) |" in first_section
    page = result.html.read_text()
    assert page.index("Full-frame ball detection") < page.index("<h2>Plots</h2>")
    assert "detect/demo/overlays/f1.png" in page.replace("../", "")


def test_no_random_single_seed_single_fraction_missing_files(tmp_path):
    _study(tmp_path, inits=("maml",), seeds=(0,), fractions=(1.0,), curves=False)
    result = _write(tmp_path, with_stage_reports=False)
    md = result.markdown.read_text(encoding="utf-8")
    assert "no 'random' initialisation" in md
    table1 = md.split("## Table 1")[1].split("## Table 2")[0]
    assert "±" not in table1.split("|---|")[-1] and "| MAML | 1 |" in table1 and "0.8000" in table1
    for path in result.figures:
        assert cv2.imread(str(path)) is not None
    text = result.html.read_text(encoding="utf-8")
    _parse(result.html)
    assert text.count("Not available") >= 3  # audit, quality, split summary


def test_results_json_round_trip_keeps_nulls(tmp_path):
    _study(tmp_path, inits=("maml",), seeds=(0,), fractions=(1.0,), curves=False)
    data = json.loads((tmp_path / "results.json").read_text())
    assert data["summary"]["1"]["maml"]["f1"]["hi"] is None  # a single seed: no interval, null in JSON


def test_the_candidates_section_lists_radius_bins_and_splits_in_order():
    from pipeline.report import candidates_section
    from pipeline.reporting.document import Table

    def cov(value):
        bins = {k: {"balls": 2, "coverage": value, "covered": 1, "wrong_scale": 1, "no_window": 0}
                for k in sorted(["0-8", "8-16", "16-32", ">32"])}  # as the JSON file holds them
        return {"balls": 8, "coverage": value, "covered": 4, "wrong_scale": 4, "no_window": 0, "by_radius": bins,
                "frames": 2, "windows_per_frame": 48.0, "max_windows": 48}

    coverage = {"trained_scales": [0.44, 0.81], "max_candidates": 48,
                "splits": {"test": {"classical": cov(0.25), "learned": cov(0.5)},
                           "val": {"classical": cov(0.25), "learned": cov(0.5)}}}
    table = next(b for b in candidates_section(coverage).blocks if isinstance(b, Table))
    assert table.header[4:8] == ["radius 0-8 px", "radius 8-16 px", "radius 16-32 px", "radius >32 px"]
    assert [r[:2] for r in table.rows] == [["val", "learned"], ["val", "classical"], ["test", "learned"],
                                           ["test", "classical"]]
    assert table.rows[0][3] == "0.500 of 8"
    assert "run the proposer stage" in candidates_section(None).blocks[0]
