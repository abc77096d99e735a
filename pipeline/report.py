"""The study report: the paper's Tables 1 and 2 beside ours, plots, and a static HTML page.

Reads what the ``evaluate`` stage wrote (``results.json``, the predictions table), the per-epoch
curves of the fine-tuned runs, the splits' patches (pixels for the galleries) and, where they
exist, the pseudo-label quality, refinement audit and split summary. Writes ``results.md``, PNG
figures, the figures' data for ``dvc plots`` and ``index.html`` (self-contained: no server, no
external CSS or JS; images are PNG files beside it, referenced relatively).

Every table is built once (:class:`Table`) and rendered both as Markdown and as HTML, so the
two reports cannot disagree. Ours are mean ± half-width of the 95% t-interval over seeds; the
paper reports one run per initialisation.

This module holds the report's sections and assembles the page; the parts that stand on their own
(the document and its rendering, results.json's numbers, plot data, figures, galleries) live in
the library package ``pipeline.reporting``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from pipeline import metrics, schema, store
from pipeline.fullframe import FULL_FRAME_HEADER, full_frame_rows, read_detect_metrics
from pipeline.reporting.document import Section, Table, escape, render_html, section_html, to_markdown
from pipeline.reporting.figures import plot_conditions, plot_label_efficiency, plot_pr, plot_pretext, plot_val_loss
from pipeline.reporting.galleries import gallery_html, gallery_rows, overlay_items, read_pixels, write_gallery
from pipeline.reporting.plotdata import condition_table, label_efficiency, load_curves, pr_curves, write_plot_data
from pipeline.reporting.results import (
    as_float,
    fmt_interval,
    fmt_number,
    fraction_keys,
    init_name,
    order_inits,
    per_condition,
)

# The paper's Table 1 ("Comparison on different metrics for the considered pretext task weights",
# tab:results in ssl-ball-detection.tex): loss, accuracy, F1, IoU of one run per initialisation.
PAPER_TABLE1 = {
    "maml": {"loss": 1.72119, "accuracy": 0.96129, "f1": 0.90398, "iou": 0.78397},
    "edge": {"loss": 1.75486, "accuracy": 0.96142, "f1": 0.90298, "iou": 0.80340},
    "triplet": {"loss": 1.76519, "accuracy": 0.96129, "f1": 0.90257, "iou": 0.79018},
    "colorization": {"loss": 1.77139, "accuracy": 0.95869, "f1": 0.89667, "iou": 0.80776},
    "random": {"loss": 1.77378, "accuracy": 0.95675, "f1": 0.89001, "iou": 0.79621},
}
# The paper's Table 2 ("Comparison of mAP in the IoU range 0.70-0.95", tab:map70-95).
PAPER_TABLE2 = {"maml": 0.41502, "random": 0.38501}
METRIC_NAMES = {"loss": "Loss", "accuracy": "Accuracy", "precision": "Precision", "recall": "Recall",
                "f1": "F1", "iou": "IoU", "ap50": "AP@0.5", "map_70_95": "mAP@0.70-0.95"}
TABLE_METRICS = ("loss", "accuracy", "precision", "recall", "f1", "iou", "ap50", "map_70_95")
DIFF_METRICS = ("loss", "accuracy", "f1", "iou", "map_70_95")
BEYOND = "†"
SIMULATED_NOTE = ("The demo pipeline runs on simulated NAO frames (pipeline.simulate), not on the SPQR "
                  "team's dataset: its numbers check the pipeline end to end, they neither confirm nor "
                  "refute the paper's numbers.")
SINGLE_RUN_NOTE = ("The paper reports a single training run per initialisation (no seeds, no intervals); ours "
                   "are mean ± half-width of the 95% t-interval over seeds, so a gap between initialisations "
                   "means something only where it exceeds that spread. Loss values are not comparable across "
                   "the two implementations (different loss weighting).")


# ------------------------------------------------------------------------------------------------ sections


def study_sections(results: dict, data_note: str | None = None) -> list[Section]:
    """The sections shared by results.md and index.html."""
    fractions = fraction_keys(results)
    if not fractions:
        return [Section("Results").p("No evaluated models in results.json.")]
    top = fractions[-1]
    summary = results["summary"]
    sections = []

    about = Section("About these numbers")
    about.p(data_note or (results.get("data") or {}).get("note") or SIMULATED_NOTE)
    about.p(SINGLE_RUN_NOTE)
    about.p(f"{BEYOND}: the 95% interval of the paired difference (same seeds, same label subsets) excludes 0, "
            "i.e. the difference is beyond the seed-to-seed spread.")
    sections.append(about)

    # Table 1 and Table 2, side by side, at the largest fraction.
    inits = order_inits(set(summary[top]) | set(PAPER_TABLE1))
    t1_metrics = ("loss", "accuracy", "f1", "iou")
    header = ["Initialisation", "seeds"]
    for m in t1_metrics:
        header += [f"{METRIC_NAMES[m]} paper", f"{METRIC_NAMES[m]} ours"]
    rows = []
    for init in inits:
        ours = summary[top].get(init, {})
        n = int((ours.get("f1") or {}).get("n") or 0)
        row = [init_name(init), str(n) if ours else "—"]
        for m in t1_metrics:
            row += [fmt_number(PAPER_TABLE1.get(init, {}).get(m), 5), fmt_interval(ours.get(m), n_expected=n)]
        rows.append(row)
    t1 = Section(f"Table 1: loss, accuracy, F1, IoU (paper vs ours, label fraction {top})")
    t1.table(Table(header, rows, "Paper: one run each (Table 1 of the paper). Ours: test split, mean ± 95% "
                                 "half-width over seeds."))
    gap = PAPER_TABLE1["maml"]["f1"] - PAPER_TABLE1["random"]["f1"]
    sds = [as_float(summary[top][i]["f1"].get("sd")) for i in summary[top]]
    sds = [s for s in sds if math.isfinite(s)]
    if sds:
        t1.p(f"The paper's F1 gap MAML − random is {gap:.5f}; our seed-to-seed standard deviation of F1 is "
             f"{min(sds):.4f}–{max(sds):.4f} depending on the initialisation.")
    sections.append(t1)

    rows = []
    for init in order_inits(set(summary[top]) | set(PAPER_TABLE2)):
        ours = summary[top].get(init, {})
        n = int((ours.get("map_70_95") or {}).get("n") or 0)
        rows.append([init_name(init), str(n) if ours else "—", fmt_number(PAPER_TABLE2.get(init), 5),
                     fmt_interval(ours.get("map_70_95"), n_expected=n)])
    sections.append(Section(f"Table 2: mAP@0.70–0.95 (paper vs ours, label fraction {top})").table(Table(
        ["Model", "seeds", "paper", "ours"], rows,
        "Paper: Table 2 (MAML and the base model only). Ours: circle IoU, COCO 101-point interpolation.")))

    # Label efficiency: every metric per fraction, then F1 / mAP across fractions.
    eff = Section("Label efficiency")
    eff.p("Each initialisation fine-tuned on nested subsets of the labelled train split (label fraction); "
          "test metrics, mean ± 95% half-width over seeds.")
    all_inits = order_inits({i for f in fractions for i in summary[f]})
    header = ["Initialisation"] + [f"F1 @{f}" for f in fractions] + [f"mAP70-95 @{f}" for f in fractions]
    rows = [[init_name(i)] + [fmt_interval(summary[f].get(i, {}).get("f1")) for f in fractions]
            + [fmt_interval(summary[f].get(i, {}).get("map_70_95")) for f in fractions] for i in all_inits]
    eff.table(Table(header, rows, "Test F1 and mAP@0.70–0.95 by labelled fraction"))
    for f in fractions:
        rows = []
        for i in order_inits(summary[f]):
            n = int((summary[f][i].get("f1") or {}).get("n") or 0)
            rows.append([init_name(i), str(n)] + [fmt_interval(summary[f][i].get(m), n_expected=n)
                                                  for m in TABLE_METRICS])
        eff.table(Table(["Initialisation", "seeds"] + [METRIC_NAMES[m] for m in TABLE_METRICS], rows,
                        f"All metrics at label fraction {f}"))
    sections.append(eff)

    # Paired differences from random.
    versus = results.get("vs_random") or {}
    diff = Section("Differences from random initialisation")
    if not versus:
        diff.p("Not available: no 'random' initialisation was evaluated, so there is no baseline to pair with.")
    else:
        diff.p("Paired difference (initialisation − random, same seed and label subset), mean ± 95% half-width "
               f"over seeds; {BEYOND} marks an interval that excludes 0 (beyond seed spread). Lower is better "
               "for loss, higher for the rest.")
        for f in sorted(versus, key=float):
            rows = []
            for i in order_inits(versus[f]):
                cells = []
                for m in DIFF_METRICS:
                    d = versus[f][i].get(m)
                    cells.append(fmt_interval(d, sign=True) + (f" {BEYOND}" if d and d.get("beyond_seed_spread")
                                                               else ""))
                rows.append([init_name(i), str(int((versus[f][i].get("f1") or {}).get("n") or 0))] + cells)
            diff.table(Table(["Initialisation", "pairs"] + [METRIC_NAMES[m] for m in DIFF_METRICS], rows,
                             f"Difference from random at label fraction {f}"))
    sections.append(diff)

    # Per condition.
    cond = per_condition(results, top)
    conditions = sorted({c for v in cond.values() for c in v})
    pc = Section(f"Per condition (label fraction {top})")
    if conditions:
        pc.p("Test F1 and mAP@0.70–0.95 on each lighting / environment condition's patches alone (the paper "
             "claims robustness to outdoor shadows), mean ± 95% half-width over seeds.")
        for m in ("f1", "map_70_95"):
            rows = [[init_name(i)] + [fmt_interval(cond[i].get(c, {}).get(m)) for c in conditions] for i in cond]
            pc.table(Table(["Initialisation"] + conditions, rows, f"{METRIC_NAMES[m]} per condition"))
    else:
        pc.p("Not available: results.json has no per-condition metrics.")
    sections.append(pc)

    # Negative-sampling protocol, F1 on hard negatives.
    proto = results.get("protocol") or {}
    neg = Section("Test set: negative-sampling protocol")
    if proto:
        neg.p("Patch F1 depends on how the no-ball patches are sampled (random field locations are easy, hard "
              "negatives at ball-like blobs are not), so the protocol is part of every F1 above.")
        items = [f"test patches: {proto.get('test_patches')}", f"ball patches: {proto.get('balls')}",
                 f"random negatives: {proto.get('random_negatives')}",
                 f"hard negatives: {proto.get('hard_negatives')}",
                 f"negatives per ball: {fmt_number(proto.get('negatives_per_ball'), 2)}",
                 f"hard share of negatives: {fmt_number(proto.get('hard_share_of_negatives'), 2)}"]
        items += [f"condition {c}: {n} patches" for c, n in (proto.get("conditions") or {}).items()]
        neg.ul(items)
    else:
        neg.p("Not available: results.json has no protocol.")
    rows = [[init_name(i)] + [fmt_interval(summary[f].get(i, {}).get("hard_negatives_f1")) for f in fractions]
            for i in all_inits]
    neg.table(Table(["Initialisation"] + [f"F1 @{f}" for f in fractions], rows,
                    "F1 on ball patches + hard negatives only (random negatives left out)"))
    sections.append(neg)

    best = results.get("best") or {}
    chosen = Section("Model chosen as best")
    if best:
        chosen.p(f"{init_name(best.get('init', '?'))}: run {best.get('run')} ({best.get('checkpoint')}), chosen by "
                 f"{best.get('chosen_by', 'validation loss')} (mean val loss {fmt_number(best.get('mean_val_loss'))}, "
                 f"this run {fmt_number(best.get('val_loss'))}). The test split played no part in the choice.")
    else:
        chosen.p("Not available.")
    sections.append(chosen)
    return sections


def headline(results: dict) -> list[str]:
    fractions = fraction_keys(results)
    runs = results.get("runs", [])
    proto = results.get("protocol") or {}
    if not fractions:
        return ["No evaluated models."]
    top = fractions[-1]
    seeds = sorted({r["seed"] for r in runs})
    lines = [f"{len(runs)} fine-tuned models: {len(results['summary'][top])} initialisations × {len(seeds)} seed(s)"
             f" × {len(fractions)} label fraction(s) ({', '.join(fractions)}); {proto.get('test_patches', '?')} test "
             "patches."]
    best = results.get("best") or {}
    if best:
        s = results["summary"][top].get(best.get("init"), {})
        lines.append(f"Best by validation loss: {init_name(best['init'])} ({best.get('run')}); test F1 "
                     f"{fmt_interval(s.get('f1'))}, mAP@0.70–0.95 {fmt_interval(s.get('map_70_95'))} "
                     f"at fraction {top}.")
    for init in order_inits(results["summary"][top]):
        s = results["summary"][top][init]
        lines.append(f"{init_name(init)}: F1 {fmt_interval(s.get('f1'))}, mAP@0.70–0.95 "
                     f"{fmt_interval(s.get('map_70_95'))}, IoU {fmt_interval(s.get('iou'))}")
    return lines


def headline_metrics(results: dict, detections: list[dict]) -> dict:
    """The few numbers a person compares across experiments (``dvc metrics show`` / ``dvc exp
    show``): full-frame AP per detect run, the chosen init's test F1 / IoU / mAP, and each init's
    mean test F1 at the largest and the smallest label fraction. Everything else stays in
    results.json, which is an output, not a DVC metric (its hundreds of columns are unreadable)."""
    out: dict = {}
    for e in detections:
        m = e.get("full_frame")
        if m:
            key = schema.safe_name(str(e.get("name", "detect")))
            out.setdefault("frame_ap50", {})[key] = _finite_or_none(m.get("ap50"))
            out.setdefault("frame_map", {})[key] = _finite_or_none(m.get("map_70_95"))
    fractions = fraction_keys(results)
    if not fractions:
        return out
    top = fractions[-1]
    best = results.get("best") or {}
    if best.get("init") in results["summary"][top]:
        s = results["summary"][top][best["init"]]
        out["best"] = {"init": best["init"], "f1": _mean(s, "f1"), "iou": _mean(s, "iou"),
                       "map": _mean(s, "map_70_95")}
    for fraction in dict.fromkeys([top, fractions[0]]):
        key = "f1" if fraction == top else f"f1_{round(100 * float(fraction))}pct"
        out[key] = {init: _mean(results["summary"][fraction][init], "f1")
                    for init in order_inits(results["summary"][fraction])}
    return out


def _mean(summary: dict, metric: str) -> float | None:
    return _finite_or_none((summary.get(metric) or {}).get("mean"))


def _finite_or_none(x) -> float | None:
    return round(float(x), 4) if isinstance(x, (int, float)) and math.isfinite(x) else None


def detection_section(entries: list[dict]) -> Section:
    """Full-frame detection first: what a user of the model gets on whole camera frames."""
    s = Section("Full-frame ball detection (the headline)")
    s.p("The chosen model on whole frames: ball candidates (the proposals column), the patch model on each, NMS; scored "
        "with COCO AP on circle IoU, one image per frame. Unlike the patch metrics below, this does not depend "
        "on how the test negatives were sampled.")
    rows = full_frame_rows(entries)
    if not rows:
        return s.p("No full-frame results yet: run the detect-demo / detect-real stages (dvc repro).")
    s.table(Table(["set", *FULL_FRAME_HEADER], rows))
    by_radius = [(e["name"], e["full_frame"]["by_radius"]) for e in entries if "by_radius" in e.get("full_frame", {})]
    if by_radius:
        bins = radius_order({k for _, b in by_radius for k in b})
        s.p("Per ball radius (px), as COCO's small / medium / large: balls of other sizes, the detections that "
            "find them and unmatched detections of other sizes are left out. AP@0.5 / mAP@0.70–0.95 (balls).")
        s.table(Table(["set", *[f"radius {k} px" for k in bins]],
                      [[name, *[f"{fmt_number(b[k]['ap50'], 3)} / {fmt_number(b[k]['map_70_95'], 3)} ({b[k]['balls']})"
                                if b.get(k, {}).get("balls") else "–" for k in bins]] for name, b in by_radius]))
    return s


def radius_order(keys) -> list[str]:
    """The radius-bin names among ``keys`` in the order of ``metrics.RADIUS_BINS`` (JSON files sort
    them as text)."""
    bins, keys = metrics.RADIUS_BINS, set(keys)
    return [name for name in map(metrics.radius_bin_name, bins[:-1], bins[1:]) if name in keys]


def candidates_section(coverage: dict | None) -> Section:
    """How many labelled balls the candidates present to the model (stage proposer's report)."""
    s = Section("Ball candidates on whole frames")
    if not coverage:
        return s.p("No candidate coverage yet: run the proposer stage (dvc repro).")
    lo, hi = coverage["trained_scales"]
    s.p(f"A labelled ball is covered when a candidate window holds its centre at a scale the model was trained "
        f"on (ball diameter / window side {lo:.2f}–{hi:.2f}); a ball no window covers can never be detected. "
        f"At most {coverage['max_candidates']} windows a frame (detect.max_candidates). Misses: wrong scale "
        f"(windows hold the centre, none at a trained scale) or no window.")
    bins = radius_order(next(iter(next(iter(coverage["splits"].values())).values()))["by_radius"])
    header = ["split", "candidates", "windows / frame", "coverage", *[f"radius {k} px" for k in bins],
              "wrong scale", "no window"]
    rows = []
    for split in sorted(coverage["splits"], key=lambda k: ("train", "val", "test").index(k) if k in
                        ("train", "val", "test") else 3):
        by_generator = coverage["splits"][split]
        for name in sorted(by_generator, key=lambda g: g != "learned"):
            c = by_generator[name]
            cells = [c["by_radius"].get(b, {"balls": 0}) for b in bins]
            rows.append([split, name, f"{c['windows_per_frame']:.1f}",
                         f"{fmt_number(c['coverage'], 3)} of {c['balls']}",
                         *[f"{fmt_number(v['coverage'], 3)} of {v['balls']}" if v["balls"] else "–" for v in cells],
                         str(c["wrong_scale"]), str(c["no_window"])])
    return s.table(Table(header, rows))


def detection_headline(entries: list[dict]) -> list[str]:
    lines = []
    for e in entries:
        m = e.get("full_frame")
        if m:
            lines.append(f"Full-frame ball AP@0.5 {fmt_number(m.get('ap50'), 3)}, mAP@0.70–0.95 "
                         f"{fmt_number(m.get('map_70_95'), 3)} on {e['name']} ({m.get('frames', '?')} frames, "
                         f"{m.get('balls', '?')} balls).")
    return lines


def stage_sections(audit: dict | None, quality: dict | None, split: dict | None) -> list[Section]:
    """Pseudo-label quality, refinement audit and split summary (each 'not available' when missing)."""
    out = []
    s = Section("Pseudo-labels (prelabel)")
    if not quality:
        s.p("Not available (no pseudo-label quality file).")
    else:
        s.p(f"Backend {quality.get('backend')} (version {quality.get('backend_version')}), score threshold "
            f"{quality.get('score_threshold')}, {quality.get('frames')} frames; boxes per class: "
            + ", ".join(f"{c} {n}" for c, n in (quality.get("boxes") or {}).items()) + ".")
        q = quality.get("quality")
        if not q:
            s.p("No ground truth for these frames: pseudo-label quality not measured.")
        else:
            named = [("all", q.get("ball", {})), *(q.get("per_condition") or {}).items()]
            rows = [[name, fmt_number(r.get("precision"), 3), fmt_number(r.get("recall"), 3), str(r.get("tp")),
                     str(r.get("fp")), str(r.get("fn"))] for name, r in named]
            s.table(Table(["condition", "precision", "recall", "TP", "FP", "FN"], rows,
                          f"Ball pseudo-labels against the ground truth (IoU ≥ {q.get('iou')})"))
    out.append(s)

    s = Section("Refinement audit")
    if not audit:
        s.p("Not available (no refinement audit file).")
    else:
        s.p(f"{audit.get('frames_reviewed')} of {audit.get('frames_in_store')} frames reviewed "
            f"({audit.get('frames_unreviewed')} unreviewed, which "
            f"{'keep their pseudo-labels' if audit.get('keep_unreviewed') else 'are left out of the final labels'}"
            f"). A pseudo box paired with a refined one at IoU ≥ "
            f"{audit.get('moved_iou')} "
            f"was kept, at IoU in [{audit.get('pair_iou')}, {audit.get('moved_iou')}) moved; unpaired pseudo boxes "
            f"were deleted, unpaired refined ones added. Precision / recall: the pseudo-labels against the refined "
            f"labels at IoU ≥ {audit.get('iou')}.")
        cols = ("pseudo_boxes", "refined_boxes", "kept", "moved", "deleted", "added", "frames_changed")
        rows = [[c] + [str(v.get(k, "—")) for k in cols]
                + [fmt_number(v.get("precision"), 3), fmt_number(v.get("recall"), 3)]
                for c, v in (audit.get("classes") or {}).items()]
        s.table(Table(["class", *cols, "precision", "recall"], rows, "Pseudo-labels vs refined labels per class"))
    out.append(s)

    s = Section("Splits")
    if not split:
        s.p("Not available (no split summary file).")
    else:
        s.p(f"Grouped by {split.get('group_by')} (no group in two splits), seed {split.get('seed')}, target "
            "fractions " + ", ".join(f"{k} {v}" for k, v in (split.get("fractions") or {}).items()) + ".")
        splits = split.get("splits") or {}
        conditions = sorted({c for v in splits.values() for c in (v.get("per_condition") or {})})
        rows = [[name] + [str(v.get(k, "—")) for k in ("frames", "groups", "patches", "positives", "share")]
                + [str((v.get("per_condition") or {}).get(c, 0)) for c in conditions] for name, v in splits.items()]
        s.table(Table(["split", "frames", "groups", "patches", "positives", "share"] + conditions, rows,
                      "Patches per split (and per condition)"))
    out.append(s)
    return out


# ------------------------------------------------------------------------------------------------- the page


def _load_json(path: Path | None) -> dict | None:
    if path is None or not Path(path).is_file():
        return None
    with open(path) as f:
        return json.load(f)


@dataclass
class ReportResult:
    markdown: Path
    html: Path
    figures: list[Path]
    plot_data: list[Path]
    gallery: list[Path]

    def text(self) -> str:
        return (f"report: {self.markdown}, {self.html} ({len(self.figures)} figures, {len(self.gallery)} gallery "
                f"patches), plot data in {len(self.plot_data)} files")


def write_report(results_json: Path, predictions: Path, splits_dir: Path, curves_dir: Path | None,
                 audit_json: Path | None, quality_json: Path | None, split_summary_json: Path | None,
                 out_md: Path, plots_dir: Path, html_path: Path, figures_dir: Path | None = None,
                 pretext_dir: Path | None = None, data_note: str | None = None, per_gallery: int = 12,
                 zoom: int = 4, detect_metrics: list[Path] = (), overlays: list[Path] = (),
                 headline_json: Path | None = None, coverage_json: Path | None = None) -> ReportResult:
    """Write ``out_md``, the plot data in ``plots_dir``, PNG figures and gallery patches in
    ``figures_dir`` (default ``<html dir>/figures``) and ``html_path``, which references them relatively.

    ``curves_dir`` holds ``<init>-<seed>/<run>.csv`` (per-epoch curves of fine-tuning),
    ``pretext_dir`` the pretext curves ``<task>.csv``; the audit / quality / split summary files
    and the curves are optional (their sections say "not available"). ``detect_metrics``: the
    detect runs' full-frame AP files, the first section; ``overlays``: their output folders;
    ``headline_json``: the study's DVC metrics (:func:`headline_metrics`); ``coverage_json``: the
    proposer stage's candidate coverage.
    """
    results = _load_json(results_json)
    if results is None:
        raise FileNotFoundError(results_json)
    preds = store.read_table(predictions, schema.PREDICTIONS)
    html_path = Path(html_path)
    figures_dir = Path(figures_dir) if figures_dir is not None else html_path.parent / "figures"
    fractions = fraction_keys(results)
    top = fractions[-1] if fractions else "1"

    detections = read_detect_metrics(detect_metrics)
    coverage = _load_json(coverage_json) if coverage_json is not None else None
    sections = [detection_section(detections), candidates_section(coverage), *study_sections(results, data_note)]
    lines = detection_headline(detections) + headline(results)
    title = "Self-supervised ball detection: the paper's tables and ours"
    md = to_markdown(title, [Section("Headline").ul(lines), *sections])
    with store.atomic_file(out_md, "w") as f:
        f.write(md)
    if headline_json is not None:
        store.write_json(headline_json, headline_metrics(results, detections))

    curves = load_curves(results, curves_dir, top)
    eff = label_efficiency(results)
    pr = pr_curves(preds, float(top))
    cond = condition_table(results, top)
    plot_data = write_plot_data(Path(plots_dir), curves, eff, pr, cond)

    figures = [(f"Validation loss of every initialisation (label fraction {top}); the paper's Fig. 'comparison'",
                figures_dir / "val_loss.png"),
               ("Label efficiency: test F1 and mAP@0.70–0.95 vs labelled fraction",
                figures_dir / "label_efficiency.png"),
               (f"Precision–recall, pooled test predictions of the seeds (label fraction {top})",
                figures_dir / "pr.png"),
               (f"Per condition (label fraction {top})", figures_dir / "per_condition.png")]
    plot_val_loss(curves, figures[0][1], top)
    plot_label_efficiency(eff, figures[1][1])
    plot_pr(pr, figures[2][1], top)
    plot_conditions(cond, figures[3][1], top)
    if pretext_dir is not None and plot_pretext(pretext_dir, figures_dir / "pretext.png"):
        figures.append(("Pretext tasks: validation loss per epoch", figures_dir / "pretext.png"))

    best = (results.get("best") or {}).get("run")
    gallery_dir = figures_dir / "gallery"
    for old in gallery_dir.glob("*.png") if gallery_dir.is_dir() else []:
        old.unlink()
    fp_items, fn_items = [], []
    if best:
        fp, fn = gallery_rows(preds, best, per_gallery)
        pixels = read_pixels(splits_dir, list(fp["patch_id"]) + list(fn["patch_id"]))
        fp_items = write_gallery(fp, pixels, gallery_dir, "fp", zoom)
        fn_items = write_gallery(fn, pixels, gallery_dir, "fn", zoom)
    base = html_path.parent
    legend = f"{zoom}x nearest-neighbour upscale; red: predicted circle, green: true circle."
    test = preds[(preds["run"] == best) & (preds["split"] == "test")] if best else preds.iloc[:0]
    n_fp = int(((test["label"] == 0) & (test["prob"] >= 0.5)).sum())
    n_fn = int(((test["label"] == 1) & (test["prob"] < 0.5)).sum())
    fp_note = (f"{n_fp} of {int((test['label'] == 0).sum())} no-ball test patches are false positives (p ≥ 0.5); "
               f"shown: the {len(fp_items)} with the highest p. {legend}")
    fn_note = (f"{n_fn} of {int((test['label'] == 1).sum())} ball test patches are false negatives (p < 0.5); "
               f"shown: the {len(fn_items)} with the lowest p. {legend}")
    extra = [f"<h2>{escape(f'Worst errors of the best model ({best or chr(45)})')}</h2>",
             gallery_html("False positives: no-ball test patches with the highest ball probability", fp_items, base,
                          fp_note),
             gallery_html("False negatives: ball test patches with the lowest ball probability", fn_items, base,
                          fn_note)]
    extra += [section_html(s) for s in stage_sections(_load_json(audit_json), _load_json(quality_json),
                                                      _load_json(split_summary_json))]
    shown = overlay_items([Path(o) for o in overlays])
    lead = [gallery_html("Detections on whole frames", shown, base,
                         "Orange: detections at p ≥ detect.draw_threshold with their score; cyan: labelled balls. "
                         "Every frame is in the detect folders' overlays/.")] if shown else []
    page = render_html(title, lines, sections, figures, extra, base, lead)
    with store.atomic_file(html_path, "w") as f:
        f.write(page)
    return ReportResult(Path(out_md), html_path, [p for _, p in figures], plot_data,
                        [it["file"] for it in fp_items + fn_items])
