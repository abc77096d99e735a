"""Stage ``evaluate``: every fine-tuned model on the test split, as in the paper's Tables 1 and 2.

Per model: loss, accuracy, F1 / precision / recall of the ball class, mean circle IoU on ball
patches, AP@0.5 and mAP over circle IoU 0.70:0.05:0.95 (``pipeline.metrics.summarize``), per
condition, and F1 with hard negatives only (patch F1 depends on how negatives are sampled, so
the protocol is reported with it). Per initialisation and label fraction: mean and 95% interval
over seeds, and the paired difference from ``random`` (same seeds, same label subsets) with its
interval, which says whether the difference is larger than the seed-to-seed spread. The best
initialisation is chosen on the validation loss, never on test.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import torch

from pipeline import metrics, schema, store
from pipeline.errors import InputError
from pipeline.models import BallDetector
from pipeline.models.checkpoint import load_checkpoint, load_into_detector
from pipeline.models.task import DetectionTask
from pipeline.study import load_splits, run_name
from pipeline.training import PatchData

REPORTED = ("loss", "accuracy", "precision", "recall", "f1", "iou", "ap50", "map_70_95")
@torch.no_grad()
def predict(detector: BallDetector, images: torch.Tensor, batch_size: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    """(ball logits [N], predicted x, y, r [N, 3]) of raw RGB patches, on the CPU. Small batches
    in channels_last memory, as training runs it: 2.6x faster than batches of 1,024 on a 2-core
    CPU (activations stay in cache) and the same values bit for bit (a patch's result does not
    depend on its batch)."""
    detector.eval().to(memory_format=torch.channels_last)
    out = [detector(images[start:start + batch_size]) for start in range(0, len(images), batch_size)]
    if not out:
        return torch.zeros(0), torch.zeros(0, 3)
    return torch.cat([o[0].float().cpu() for o in out]), torch.cat([o[1].float().cpu() for o in out])


def checkpoint_task(extra: dict | None) -> DetectionTask:
    """The loss a fine-tuned checkpoint was trained with (its ``extra``; defaults of old ones)."""
    extra = extra or {}
    return DetectionTask(reg_weight=extra.get("reg_weight", 1.0), ball_weight=extra.get("ball_weight", 1.0))


def patch_metrics(detector: BallDetector, data: PatchData, kinds: np.ndarray,
                  task: DetectionTask | None = None) -> tuple[dict, dict]:
    """(metrics of ``data`` incl. the training loss of ``task``, predictions {prob, xyr}); also
    per condition and on positives + hard negatives only (``hard_negatives``)."""
    logits, xyr_t = predict(detector, data.images)
    task = task or DetectionTask()
    loss, _ = task.loss((logits, xyr_t), task.targets(logits, {"label": data.labels.cpu(), "xyr": data.xyr.cpu()}))
    prob, xyr = torch.sigmoid(logits).numpy(), xyr_t.numpy()
    label, true = data.labels_np, data.xyr.cpu().numpy()
    result = {"loss": float(loss), **_summary(prob, xyr, label, true)}
    result["per_condition"] = {c: _summary(prob[m], xyr[m], label[m], true[m])
                               for c in sorted(set(data.conditions)) for m in [data.conditions == c]}
    hard = (kinds == "positive") | (kinds == "hard")
    result["hard_negatives"] = _summary(prob[hard], xyr[hard], label[hard], true[hard])
    return result, {"prob": prob, "xyr": xyr}


def _summary(prob, xyr, label, true) -> dict:
    out = metrics.summarize(prob, xyr, label, true)
    return {k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in out.items()}


@dataclass
class EvaluateResult:
    results: dict
    predictions: pd.DataFrame

    def text(self) -> str:
        best = self.results["best"]
        lines = [f"evaluate: {len(self.results['runs'])} models on {self.results['protocol']['test_patches']} test "
                 f"patches; best initialisation by val loss: {best['init']} ({best['run']})"]
        for fraction, inits in self.results["summary"].items():
            for init, m in inits.items():
                lines.append(f"  {fraction:>5} {init:<13} F1 {m['f1']['mean']:.3f}  "
                             f"mAP70-95 {m['map_70_95']['mean']:.3f}  loss {m['loss']['mean']:.3f}  (n={m['f1']['n']})")
        return "\n".join(lines)


def evaluate(splits_dir: Path, models_dir: Path, runs: list[tuple[str, int, float]]) -> EvaluateResult:
    """The fine-tuned models of ``runs`` (init, seed, fraction) from ``models_dir`` on the val
    and test splits of ``splits_dir``. Only these: a folder may still hold models of
    initialisations dropped from the params since."""
    data = load_splits(splits_dir)
    meta = pq.read_table(Path(splits_dir) / "patches.parquet", columns=["patch_id", "kind"]).to_pandas()
    kind_of = dict(zip(meta["patch_id"], meta["kind"]))
    parts = {s: data.split(s) for s in ("val", "test")}
    kinds = {s: np.array([kind_of[p] for p in part.patch_ids]) for s, part in parts.items()}
    if len(parts["test"]) == 0:
        raise InputError(splits_dir, "the test split is empty")
    checkpoints = [Path(models_dir) / init / f"{run_name(init, seed, f)}.pt" for init, seed, f in runs]
    missing = [str(p) for p in checkpoints if not p.is_file()]
    if missing:
        raise InputError(models_dir, f"{len(missing)} fine-tuned models are missing, e.g. {missing[:2]}; run the "
                                     "finetune stages (dvc repro)")
    runs, frames = [], []
    for path in checkpoints:
        ckpt = load_checkpoint(path)
        detector = BallDetector(ckpt.config)
        load_into_detector(detector, ckpt)
        extra = ckpt.extra or {}
        init, seed, fraction = extra["init"]["init"], int(extra["seed"]), float(extra["label_fraction"])
        run = {"run": path.stem, "init": init, "seed": seed, "fraction": fraction, "checkpoint": str(path),
               "best_epoch": extra.get("best_epoch"), "train_patches": extra.get("train_patches")}
        for split, part in parts.items():
            scores, pred = patch_metrics(detector, part, kinds[split], checkpoint_task(extra))
            run[split] = scores
            t = part.xyr.cpu().numpy()
            frames.append(pd.DataFrame({
                "run": path.stem, "init": init, "seed": seed, "fraction": fraction, "patch_id": part.patch_ids,
                "split": split, "condition": part.conditions, "kind": kinds[split], "label": part.labels_np,
                "x": t[:, 0], "y": t[:, 1], "r": t[:, 2], "prob": pred["prob"], "px": pred["xyr"][:, 0],
                "py": pred["xyr"][:, 1], "pr": pred["xyr"][:, 2]}))
        runs.append(run)
    results = {"protocol": _protocol(parts["test"], kinds["test"]), "runs": runs, **_aggregate(runs)}
    return EvaluateResult(results, pd.concat(frames, ignore_index=True))


def _protocol(test: PatchData, kinds: np.ndarray) -> dict:
    counts = {k: int((kinds == k).sum()) for k in ("positive", "random", "hard")}
    negatives = counts["random"] + counts["hard"]
    return {"test_patches": len(test), "balls": counts["positive"], "random_negatives": counts["random"],
            "hard_negatives": counts["hard"], "negatives_per_ball": negatives / max(counts["positive"], 1),
            "hard_share_of_negatives": counts["hard"] / max(negatives, 1),
            "conditions": {c: int((test.conditions == c).sum()) for c in sorted(set(test.conditions))}}


def _aggregate(runs: list[dict]) -> dict:
    """Per fraction and initialisation: intervals over seeds; paired differences from random;
    the best initialisation by mean validation loss at the largest fraction."""
    summary: dict = {}
    versus: dict = {}
    fractions = sorted({r["fraction"] for r in runs})
    for fraction in fractions:
        mine = [r for r in runs if r["fraction"] == fraction]
        inits = sorted({r["init"] for r in mine}, key=lambda i: (i != "random", i))
        key = f"{fraction:g}"
        summary[key] = {i: {m: metrics.interval([r["test"][m] for r in mine if r["init"] == i]) for m in REPORTED}
                        for i in inits}
        for i in inits:
            summary[key][i]["hard_negatives_f1"] = metrics.interval(
                [r["test"]["hard_negatives"]["f1"] for r in mine if r["init"] == i])
        base = {r["seed"]: r for r in mine if r["init"] == "random"}
        if base:
            versus[key] = {}
            for i in inits:
                if i == "random":
                    continue
                pairs = [(r, base[r["seed"]]) for r in mine if r["init"] == i and r["seed"] in base]
                versus[key][i] = {}
                for m in REPORTED:
                    d = metrics.interval([a["test"][m] - b["test"][m] for a, b in pairs])
                    d["beyond_seed_spread"] = bool(d["n"] >= 2 and (d["lo"] > 0 or d["hi"] < 0))
                    versus[key][i][m] = d
    top = fractions[-1]
    candidates = [r for r in runs if r["fraction"] == top]
    by_init: dict[str, list[float]] = {}
    for r in candidates:
        by_init.setdefault(r["init"], []).append(r["val"]["loss"])
    best_init = min(by_init, key=lambda i: (float(np.mean(by_init[i])), i))
    best_run = min((r for r in candidates if r["init"] == best_init), key=lambda r: (r["val"]["loss"], r["seed"]))
    best = {"init": best_init, "run": best_run["run"], "checkpoint": best_run["checkpoint"],
            "val_loss": best_run["val"]["loss"], "mean_val_loss": float(np.mean(by_init[best_init])),
            "chosen_by": f"lowest mean validation loss over seeds at label fraction {top:g}"}
    return {"summary": summary, "vs_random": versus, "best": best}


def write(result: EvaluateResult, results_json: Path, predictions: Path) -> None:
    store.write_json(results_json, store.finite(result.results))
    store.write_table(predictions, result.predictions, schema.PREDICTIONS)


def evaluate_images(model: Path, images: Path, labels: Path, patches_config, refine_config,
                    fmt: str | None = None, work_dir: Path | None = None) -> dict:
    """A model on another team's labelled frames, cut into patches exactly as the pipeline does
    (extract -> import the labels as the refined set -> patches): the same metrics as the study."""
    import tempfile

    from pipeline import annotations
    from pipeline.frames import ExtractConfig, write_store
    from pipeline.patchset import cut_patches, read_patches
    from pipeline.labels import import_labels

    if fmt is not None and annotations.detect(labels) != fmt:
        raise InputError(labels, f"holds {annotations.detect(labels)} annotations, not {fmt}")
    ckpt = load_checkpoint(model)
    detector = BallDetector(ckpt.config)
    load_into_detector(detector, ckpt)
    with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
        tmp = Path(tmp)
        write_store([Path(images)], tmp / "frames", ExtractConfig(), progress=False)
        imported = import_labels(tmp / "frames", pd.DataFrame(columns=schema.LABELS.names), Path(labels), refine_config)
        store.write_table(tmp / "labels.parquet", imported.labels, schema.LABELS)
        origins = dict.fromkeys(imported.frames["frame_id"], "refined")
        config = dataclasses.replace(patches_config, size=ckpt.config.patch_size)
        (tmp / "patches").mkdir()
        cut_patches(tmp / "frames", tmp / "labels.parquet", tmp / "patches", config, progress=False,
                    frame_origins=origins)
        table = read_patches(tmp / "patches")
    data = PatchData.from_table(table)
    scores, _ = patch_metrics(detector, data, table["kind"].to_numpy(), checkpoint_task(ckpt.extra))
    kinds = table["kind"].to_numpy()
    return store.finite({"model": str(model), "images": str(images), "labels": str(labels),
                         "frames": int(len(imported.frames)), "protocol": _protocol(data, kinds), **scores})
