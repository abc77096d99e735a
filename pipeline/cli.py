"""``python -m pipeline COMMAND``: one thin command per stage (parse, read params, call the core,
print a summary). The cores live in their own modules and never parse arguments."""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from pipeline.errors import PipelineError
from pipeline.params import DEFAULT_PARAMS, stage_config


def _simulate(args: argparse.Namespace) -> None:
    from pipeline.simulate import SimulateConfig, simulate

    config = stage_config(SimulateConfig, args.params, "simulate")
    result = simulate(Path(args.out), Path(args.truth), config, progress=not args.quiet)
    print(result.summary())


def _extract(args: argparse.Namespace) -> None:
    from pipeline.extract import extract
    from pipeline.frames import ExtractConfig

    config = stage_config(ExtractConfig, args.params, "extract", {"every_nth": args.every_nth})
    inputs = [Path(p) for p in (args.input or [config.input])]
    result = extract(inputs, Path(args.out), config, Path(args.png) if args.png else None, progress=not args.quiet)
    for r in result.reports:
        if r.truncated or r.corrupt or r.problems:
            print(f"  {r.source}: {r.corrupt} corrupt, truncated={r.truncated}; " + "; ".join(r.problems[:3]),
                  file=sys.stderr)
    print(result.summary())


def _prelabel(args: argparse.Namespace) -> None:
    from pipeline.patchset import PatchesConfig
    from pipeline.prelabel import PrelabelConfig, prelabel, write_report
    from pipeline.proposals import DetectConfig

    config = stage_config(PrelabelConfig, args.params, "prelabel", {"backend": args.backend, "weights": args.weights})
    detect = replace(stage_config(DetectConfig, args.params, "detect"), proposals=config.proposals)
    ball_share = stage_config(PatchesConfig, args.params, "patches").ball_share
    result = prelabel(Path(args.frames), Path(args.out), config, Path(args.truth) if args.truth else None,
                      progress=not args.quiet, detect=detect, ball_share=ball_share)
    if args.report:
        write_report(result, config, Path(args.report))
    print(result.summary())


def _patches(args: argparse.Namespace) -> None:
    from pipeline.patches import patches_stage
    from pipeline.patchset import PatchesConfig

    config = stage_config(PatchesConfig, args.params, "patches")
    result = patches_stage(Path(args.frames), Path(args.labels), Path(args.out), config, progress=not args.quiet)
    print(result.summary())


def _export_labels(args: argparse.Namespace) -> None:
    from pipeline import schema, store
    from pipeline.refine import export_labels, truth_as_labels

    if args.from_truth:
        frame_ids = set(store.FramesStore(args.frames).index["frame_id"])
        labels = truth_as_labels(store.read_table(args.labels, schema.TRUTH), frame_ids)
    else:
        labels = store.read_table(args.labels, schema.LABELS)
    done = export_labels(Path(args.frames), labels, args.format, Path(args.out), images=not args.no_images,
                         progress=not args.quiet)
    print(f"export-labels: {done['frames']} frames, {done['boxes']} boxes as {done['format']} in {args.out}")


def _import_labels(args: argparse.Namespace) -> None:
    from pipeline import schema, store
    from pipeline.labels import RefineConfig, import_labels
    from pipeline.refine import write_report

    config = stage_config(RefineConfig, args.params, "refine", {"refined": args.refined})
    pseudo = store.read_table(args.pseudo, schema.LABELS)
    result = import_labels(Path(args.frames), pseudo, Path(config.refined), config)
    out = Path(args.out)
    with store.atomic_dir(out) as tmp:
        store.write_table(tmp / "labels.parquet", result.labels, schema.LABELS)
        store.write_table(tmp / "frames.parquet", result.frames, schema.LABELLED_FRAMES)
    if args.report:
        write_report(result, Path(args.report))
    for line in result.skipped_shapes:
        print(f"  {line}", file=sys.stderr)
    ball = result.audit["classes"]["ball"]
    print(f"import-labels: {result.audit['frames_reviewed']} frames reviewed, {len(result.labels)} boxes; ball "
          f"pseudo-labels kept {ball['kept']}, moved {ball['moved']}, deleted {ball['deleted']}, added "
          f"{ball['added']} (precision {ball['precision']:.3f}, recall {ball['recall']:.3f})")


def _split(args: argparse.Namespace) -> None:
    from pipeline.patchset import PatchesConfig
    from pipeline.split import SplitConfig, split

    patches_config = stage_config(PatchesConfig, args.params, "patches")
    config = stage_config(SplitConfig, args.params, "split", {"seed": args.seed})
    result = split(Path(args.frames), Path(args.labels), Path(args.out), patches_config, config,
                   progress=not args.quiet)
    if args.report:
        from pipeline import store

        store.write_json(Path(args.report) / "summary.json", result.summary)
    print(result.text())


def _pretrain(args: argparse.Namespace) -> None:
    from pipeline.pretrain import load_config, pretrain

    config = load_config(args.params, args.task, {"epochs": args.epochs, "seed": args.seed, "device": args.device})
    result = pretrain(Path(args.splits), args.task, Path(args.out), Path(args.metrics), Path(args.figure), config,
                      resume=args.resume, progress=not args.quiet, live_dir=Path(args.live) if args.live else None)
    print(result.summary())


def _finetune(args: argparse.Namespace) -> None:
    from pipeline.finetune import finetune, load_config

    config, train, model = load_config(args.params)
    runs = finetune(Path(args.splits), args.init, args.seeds or config.seeds, Path(args.out), Path(args.curves), config,
                    train, model, pretext_dir=Path(args.pretext), resume=args.resume, progress=not args.quiet)
    _print_runs(runs)


def _final(args: argparse.Namespace) -> None:
    from pipeline.finetune import chosen_run, finetune, load_config

    config, train, model = load_config(args.params)
    init, seed = chosen_run(args.results)
    miner = None
    if config.hard_negatives.rounds:
        from pipeline.hard_negatives import store_miner
        from pipeline.patchset import PatchesConfig
        from pipeline.proposals import DetectConfig

        if not args.frames or not args.labels:
            raise PipelineError("final: finetune.hard_negatives.rounds > 0 mines the training frames; give --frames "
                                "(the frames store) and --labels (the refined labels table), or set rounds to 0")
        miner = store_miner(Path(args.frames), Path(args.labels), Path(args.splits) / "manifest.csv",
                            config.final_splits, stage_config(DetectConfig, args.params, "detect"),
                            stage_config(PatchesConfig, args.params, "patches"), config.hard_negatives)
    runs = finetune(Path(args.splits), init, [seed], Path(args.out), Path(args.curves), config, train, model,
                    pretext_dir=Path(args.pretext), resume=args.resume, progress=not args.quiet, final=True,
                    miner=miner)
    _print_runs(runs)


def _print_runs(runs) -> None:
    for r in runs:
        hard = f" ({' + '.join(map(str, r.hard_negatives))} of them mined hard negatives)" if r.hard_negatives else ""
        print(f"finetune {r.name}: {r.train_patches} train patches{hard}, best val loss {r.best_val_loss:.4f} at "
              f"epoch {r.best_epoch} ({r.seconds:.0f} s)")


def _proposer(args: argparse.Namespace) -> None:
    from pipeline.proposer import coverage_lines, proposer_stage

    result = proposer_stage(Path(args.frames), Path(args.labels), Path(args.manifest), Path(args.out),
                            Path(args.curves), Path(args.report), Path(args.params), resume=args.resume,
                            progress=not args.quiet)
    print(f"proposer: {args.out}")
    for line in coverage_lines(result):
        print(f"  {line}")


def _evaluate(args: argparse.Namespace) -> None:
    import json

    from pipeline import evaluate as ev

    if args.model:
        from pipeline.patchset import PatchesConfig
        from pipeline.labels import RefineConfig

        if not (args.images and args.labels):
            raise PipelineError("evaluate --model needs --images and --labels")
        scores = ev.evaluate_images(Path(args.model), Path(args.images), Path(args.labels),
                                    stage_config(PatchesConfig, args.params, "patches"),
                                    stage_config(RefineConfig, args.params, "refine"), fmt=args.format)
        if args.json:
            print(json.dumps(scores, indent=2, sort_keys=True))
        else:
            p = scores["protocol"]
            print(f"evaluate {args.model} on {scores['frames']} frames: {p['test_patches']} patches "
                  f"({p['balls']} balls, {p['random_negatives']} random + {p['hard_negatives']} hard negatives)")
            print("  " + "  ".join(f"{k} {scores[k]:.4f}" if isinstance(scores[k], float) else f"{k} -"
                                   for k in ev.REPORTED))
            print(f"  F1 with hard negatives only: {scores['hard_negatives']['f1']:.4f}")
        return
    if not (args.splits and args.models and args.results and args.predictions):
        raise PipelineError("evaluate needs --splits, --models, --results and --predictions (the study), "
                            "or --model, --images and --labels (a labelled image set)")
    from pipeline.finetune import load_config

    finetune = load_config(args.params)[0]
    runs = [(i, s, f) for i in finetune.inits for s in finetune.seeds for f in finetune.label_fractions]
    result = ev.evaluate(Path(args.splits), Path(args.models), runs)
    ev.write(result, Path(args.results), Path(args.predictions))
    print(result.text())


def _maml(args: argparse.Namespace) -> None:
    from pipeline.maml import load_config, maml_stage

    params = load_config(args.params, {"device": args.device})
    result = maml_stage(Path(args.splits), Path(args.out), Path(args.metrics), Path(args.figure), params,
                        report_json=Path(args.report) if args.report else None, resume=args.resume,
                        progress=not args.quiet, live_dir=Path(args.live) if args.live else None)
    print(result.summary())


def _adapt(args: argparse.Namespace) -> None:
    import json

    from pipeline.maml import adapt

    result = adapt(Path(args.init), Path(args.splits), Path(args.out), condition=args.condition, shots=args.shots,
                   steps=args.steps, lr=args.lr, seed=args.seed, device=args.device)
    print(json.dumps(result.to_dict(), indent=2) if args.json else result.summary())


def _report(args: argparse.Namespace) -> None:
    from pipeline.report import write_report

    result = write_report(Path(args.results), Path(args.predictions), Path(args.splits), Path(args.curves),
                          Path(args.audit), Path(args.quality), Path(args.split_summary), Path(args.markdown),
                          Path(args.plots), Path(args.html), pretext_dir=Path(args.pretext) if args.pretext else None,
                          detect_metrics=args.detect or [], overlays=args.overlays or [],
                          headline_json=Path(args.headline) if args.headline else None,
                          coverage_json=Path(args.coverage) if args.coverage else None)
    print(result.text())


def _detect(args: argparse.Namespace) -> None:
    from pipeline import store
    from pipeline.detect import run_detect
    from pipeline.export import best_checkpoint
    from pipeline.labels import RefineConfig
    from pipeline.patchset import PatchesConfig
    from pipeline.proposals import DetectConfig

    config = stage_config(DetectConfig, args.params, "detect", {"proposals": args.proposals, "proposer": args.proposer,
                          "score_threshold": args.score_threshold, "every_nth": args.every_nth})
    ball_share = stage_config(PatchesConfig, args.params, "patches").ball_share
    frame_ids = None
    if args.split:
        if not args.manifest:
            raise PipelineError("detect --split needs --manifest (the split stage's manifest.csv)")
        frame_ids = store.split_frame_ids(Path(args.manifest), args.split)
    missing = [p for p in [*args.input, *([args.labels] if args.labels else [])] if not Path(p).exists()]
    if missing and args.skip_missing:
        # An optional evaluation set (detect.real_images in dvc.yaml) that this machine lacks.
        note = f"skipped: {', '.join(map(str, missing))} not present"
        with store.atomic_dir(Path(args.out)) as tmp:
            store.write_json(tmp / "summary.json", {"name": args.name, "skipped": note})
        if args.metrics:
            store.write_json(Path(args.metrics), {"name": args.name, "skipped": note})
        print(f"detect: {note}")
        return
    model = Path(args.model) if args.model else best_checkpoint(Path(args.chosen))[0]
    refine_config = stage_config(RefineConfig, args.params, "refine") if args.labels else None
    result = run_detect(model, [Path(p) for p in args.input], Path(args.out), config,
                        ball_share=ball_share, draw_overlays=args.draw, video=args.video,
                        labels=Path(args.labels) if args.labels else None, refine_config=refine_config,
                        frame_ids=frame_ids,
                        metrics_path=Path(args.metrics) if args.metrics else None, fps=args.fps,
                        progress=not args.quiet, name=args.name)
    print(result.summary())


def _export(args: argparse.Namespace) -> None:
    from pipeline.export import ExportConfig, export

    config = stage_config(ExportConfig, args.params, "export")
    result = export(Path(args.results), Path(args.out), Path(args.card), config,
                    Path(args.torchscript) if args.torchscript else None, detect_metrics=args.detect or [],
                    model=Path(args.model) if args.model else None,
                    proposer=Path(args.proposer) if args.proposer else None,
                    proposer_onnx=Path(args.proposer_out) if args.proposer_out else None,
                    robot=Path(args.robot_out) if args.robot_out else None)
    print(result.summary())


def _import_spqr(args: argparse.Namespace) -> None:
    from pipeline.models import count_parameters
    from pipeline.import_spqr import import_spqr

    out = Path(args.out)
    detector = import_spqr(Path(args.model), out)
    hint = (f"; finetune.inits: [{out.stem}, ...] fine-tunes from it" if out.parent == Path("models/pretext") else
            "; finetune.inits names checkpoints of models/pretext/")
    print(f"import-spqr: {args.model} -> {out} ({count_parameters(detector):,} weights{hint})")


def _check_params(args: argparse.Namespace) -> None:
    from pipeline import store
    from pipeline.check import SECTIONS, check_file

    problems = check_file(args.params)
    if problems:
        # `dvc exp run -S` writes its values into params.yaml before this stage runs, and leaves
        # them there when the run fails: say how to get the file back.
        raise PipelineError(f"{args.params}: {len(problems)} invalid setting(s):\n  " + "\n  ".join(problems)
                            + f"\n(after a failed `dvc exp run -S ...`: `git checkout {args.params}"
                              f"{' ' + args.out if args.out else ''}` restores what DVC changed)")
    if args.out:
        store.write_json(Path(args.out), {"params": str(args.params), "sections": list(SECTIONS), "ok": True})
    print(f"check-params: {args.params} is valid ({len(SECTIONS)} sections)")


def _prog() -> str:
    """How the user called us: ``ssl-ball`` (the console script) or ``python -m pipeline``."""
    name = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else ""
    return "python -m pipeline" if name in ("", "__main__.py", "-c") else name


@contextlib.contextmanager
def logging_to_stderr(quiet: bool = False, verbose: bool = False) -> Iterator[None]:
    """The package's messages (what a stage is doing, resumes, the fused-kernel build) on stderr
    while a command runs; per-epoch lines only with ``verbose`` (the progress bar shows them).
    The logger is left as it was afterwards (``main`` may run inside another program or a test)."""
    logger = logging.getLogger("pipeline")
    level = logger.level
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    logger.setLevel(logging.WARNING if quiet else logging.DEBUG if verbose else logging.INFO)
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=_prog(), description="The stages of the self-supervised ball-detection study, one command each "
                                  "(dvc repro runs them as dvc.yaml says); settings come from the params file.")
    parser.add_argument("--params", default=str(DEFAULT_PARAMS), help="params file (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars; warnings only")
    parser.add_argument("--verbose", action="store_true", help="also log every epoch and other details")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("check-params", help="check every setting of the params file (types, ranges, names)",
                       description="Check every section of the params file as its stage would, plus unknown "
                                   "sections and cross-section names; list every problem in one message.")
    p.add_argument("--out", help="write a small JSON record here when all is well (the stage's output)")
    p.set_defaults(run=_check_params)

    p = sub.add_parser("simulate", help="render the demo logs (B-Human .log and .mcap) and their ground truth",
                       description="Render synthetic NAO head-camera sequences of an SPL field into real log "
                                   "files, with ground truth (ball circles, robot and post boxes) in a table.")
    p.add_argument("--out", required=True, help="folder for the log files")
    p.add_argument("--truth", required=True, help="Parquet file for the ground truth")
    p.set_defaults(run=_simulate)

    p = sub.add_parser("extract", help="logs / videos / image folders -> frames store (every Nth frame)",
                       description="Read B-Human/SimRobot .log, MCAP, video files and image folders (format "
                                   "detected from content), keep every Nth upper image with the lower images "
                                   "after it (SimRobot's rule), and write the frames store.")
    p.add_argument("--input", nargs="+", metavar="PATH", help="log files or folders (default: extract.input)")
    p.add_argument("--out", required=True, help="frames store folder (replaced atomically)")
    p.add_argument("--every-nth", type=int, help="override extract.every_nth (default 20)")
    p.add_argument("--png", metavar="DIR", help="also write upper_%%06d.png / lower_%%06d.png per source, by timestamp")
    p.set_defaults(run=_extract)

    p = sub.add_parser("prelabel", help="pseudo-label every frame (classical, a trained detector, YOLO-World, "
                                        "or existing YOLO/COCO detections)",
                       description="Run a labeller backend over the frames store and write one row per box "
                                   "(ball, robot) to a Parquet table; with --truth, print ball precision/recall. "
                                   "Backend detector: a model this pipeline trained (--weights "
                                   "models/ball_detector.onnx) on the detect section's candidates, balls only.")
    p.add_argument("--frames", required=True, help="frames store folder")
    p.add_argument("--out", required=True, help="labels Parquet file (replaced atomically)")
    p.add_argument("--backend", help="override prelabel.backend (classical, yolo_world, labels, detector)")
    p.add_argument("--weights", help="override prelabel.weights (detector: models/ball_detector.onnx or a checkpoint)")
    p.add_argument("--truth", help="ground-truth table (the simulator's) to measure pseudo-label quality")
    p.add_argument("--report", metavar="DIR", help="write quality.json, report.md and scores.png here")
    p.set_defaults(run=_prelabel)

    p = sub.add_parser("patches", help="ball / no-ball patches from frames and any labels table",
                       description="Cut positives around every labelled ball (jittered scale and offset, "
                                   "x/y/r normalised) and random + hard negatives; write Parquet and a contact sheet.")
    p.add_argument("--frames", required=True, help="frames store folder")
    p.add_argument("--labels", required=True, help="labels Parquet file (pseudo or refined)")
    p.add_argument("--out", required=True, help="patches folder (replaced atomically)")
    p.set_defaults(run=_patches)

    p = sub.add_parser("export-labels", help="frames + labels -> CVAT / COCO / YOLO / Label Studio for refinement",
                       description="Write every frame as an image file and its labels in an annotation tool's "
                                   "format (scores as attributes, the ball also as an ellipse where the format "
                                   "has one), for people to correct.")
    p.add_argument("--frames", required=True, help="frames store folder")
    p.add_argument("--labels", required=True, help="labels Parquet file (or the simulator's truth with --from-truth)")
    p.add_argument("--format", required=True, choices=["cvat", "coco", "yolo", "labelstudio"])
    p.add_argument("--out", required=True, help="export folder (replaced atomically)")
    p.add_argument("--from-truth", action="store_true", help="--labels is the simulator's truth table")
    p.add_argument("--no-images", action="store_true", help="annotations only, no image files")
    p.set_defaults(run=_export_labels)

    p = sub.add_parser("import-labels", help="refined annotations (any of the four formats) -> final labels + audit",
                       description="Read a refined export (format told from its content), match its images to "
                                   "frames by file name, replace the pseudo-labels of reviewed frames and audit "
                                   "what people changed.")
    p.add_argument("--frames", required=True, help="frames store folder")
    p.add_argument("--pseudo", required=True, help="the pseudo-labels Parquet file the export was made from")
    p.add_argument("--refined", help="override refine.refined: the refined export (file or folder)")
    p.add_argument("--out", required=True, help="folder for labels.parquet + frames.parquet (replaced atomically)")
    p.add_argument("--report", metavar="DIR", help="write audit.json, audit.md and per_frame.csv here")
    p.set_defaults(run=_import_labels)

    p = sub.add_parser("split", help="patches from the final labels -> grouped, stratified train / val / test",
                       description="Cut patches from the frames the final labels cover and deal whole groups "
                                   "(logs, image sequences) out to train / val / test per condition; writes the "
                                   "patches, a manifest (patch id -> split) and a summary.")
    p.add_argument("--frames", required=True, help="frames store folder")
    p.add_argument("--labels", required=True, help="folder written by import-labels")
    p.add_argument("--out", required=True, help="splits folder (replaced atomically)")
    p.add_argument("--seed", type=int, help="override split.seed")
    p.add_argument("--report", metavar="DIR", help="also write summary.json here (for dvc metrics)")
    p.set_defaults(run=_split)

    p = sub.add_parser("pretrain", help="self-supervised pretraining of the feature extractor on one pretext task",
                       description="Train the feature extractor on one pretext task (train split; val for early "
                                   "stopping); writes the checkpoint, per-epoch curves and a figure.")
    p.add_argument("--task", required=True, help="pretext task (one of pretext.tasks): colorization, edge, triplet")
    p.add_argument("--splits", required=True, help="folder written by split (patches.parquet + manifest.csv)")
    p.add_argument("--out", required=True, help="checkpoint file (replaced atomically)")
    p.add_argument("--metrics", required=True, help="per-epoch curves CSV")
    p.add_argument("--figure", required=True, help="PNG of inputs, targets and predictions")
    p.add_argument("--live", metavar="DIR", help="dvclive folder (plots/metrics/*.tsv, metrics.json)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from its saved state")
    p.add_argument("--epochs", type=int, help="override train.epochs")
    p.add_argument("--seed", type=int, help="override train.seed")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="override train.device")
    p.set_defaults(run=_pretrain)

    p = sub.add_parser("maml", help="MAML meta-training over deployment conditions (initialisation for fine-tuning)",
                       description="Meta-learn the detector's initialisation over conditions (metadata or colour "
                                   "clusters); writes the checkpoint, curves CSV, figure and report.")
    p.add_argument("--splits", required=True, help="folder written by split (patches.parquet + manifest.csv)")
    p.add_argument("--out", required=True, help="checkpoint file, e.g. models/pretext/maml.pt")
    p.add_argument("--metrics", required=True, help="per-iteration curves CSV")
    p.add_argument("--figure", required=True, help="PNG of the curves")
    p.add_argument("--report", metavar="JSON", help="summary: tasks and their sizes, final losses")
    p.add_argument("--live", metavar="DIR", help="dvclive folder")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from its saved state")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="override maml.device")
    p.set_defaults(run=_maml)

    p = sub.add_parser("adapt", help="few-shot adaptation of an initialisation to one condition",
                       description="A few gradient steps on N labelled patches of one condition; prints loss and "
                                   "F1 on a held-out part of it before and after; writes the adapted detector.")
    p.add_argument("--init", required=True, help="checkpoint (maml.pt, a pretext or detector checkpoint)")
    p.add_argument("--splits", "--labels", dest="splits", required=True,
                   help="split folder (with --condition) or any patches folder (all one condition)")
    p.add_argument("--condition", help="condition to adapt to (needed when the folder holds several)")
    p.add_argument("--shots", type=int, default=16, help="labelled patches, half balls where possible (default 16)")
    p.add_argument("--steps", type=int, help="gradient steps (default: the checkpoint's adapt_steps, else 5)")
    p.add_argument("--lr", type=float, help="SGD step (default: the checkpoint's inner_lr, else 0.05)")
    p.add_argument("--out", required=True, help="adapted checkpoint (kind adapted)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(run=_adapt)

    p = sub.add_parser("finetune", help="train the ball detector from one initialisation: every seed, label fraction",
                       description="Fine-tune the detector (BCE + x/y/r L1) on the train split from an "
                                   "initialisation (random, or models/pretext/<init>.pt) with the budget of "
                                   "finetune.train; one model and curve per seed of finetune.seeds and entry "
                                   "of finetune.label_fractions.")
    p.add_argument("--init", required=True, help="random, or the name of a checkpoint in --pretext (e.g. edge, maml)")
    p.add_argument("--seeds", type=int, nargs="+",
                   help="seeds of the runs (weights, data order, label subsets; default: finetune.seeds)")
    p.add_argument("--splits", required=True, help="folder written by split")
    p.add_argument("--pretext", default="models/pretext", help="folder of the initialisations (default: %(default)s)")
    p.add_argument("--out", required=True, help="folder for <init>-<seed>-<fraction>.pt")
    p.add_argument("--curves", required=True, help="folder for the per-epoch CSVs")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from its saved state")
    p.set_defaults(run=_finetune)

    p = sub.add_parser("final", help="the deployed model: the chosen initialisation and seed on finetune.final_splits",
                       description="Train the initialisation and seed the evaluate stage chose once more, on "
                                   "every split of finetune.final_splits, then finetune.hard_negatives.rounds "
                                   "rounds of retraining with its own wrong detections on those frames.")
    p.add_argument("--results", required=True, help="the evaluate stage's results.json (its chosen run)")
    p.add_argument("--splits", required=True, help="folder written by split")
    p.add_argument("--pretext", default="models/pretext", help="folder of the initialisations (default: %(default)s)")
    p.add_argument("--out", required=True, help="folder for final.pt")
    p.add_argument("--curves", required=True, help="folder for the per-epoch CSVs")
    p.add_argument("--frames", help="the frames store to mine hard negatives on (with finetune.hard_negatives.rounds > 0)")
    p.add_argument("--labels", help="the refined labels table (labels.parquet) of those frames")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from its saved state")
    p.set_defaults(run=_final)

    p = sub.add_parser("proposer", help="train the ball proposer on whole frames; candidate coverage",
                       description="Train the network that proposes ball candidates on whole frames "
                                   "(detect.proposals learned) on the frames of proposer.splits with every ball "
                                   "of the labels, validated on the val split; then the coverage of the learned "
                                   "and the classical candidates on the val and test frames (labelled balls a "
                                   "window presents at a trained scale, per radius and cause of miss).")
    p.add_argument("--frames", required=True, help="frames store folder (extract)")
    p.add_argument("--labels", required=True, help="labels Parquet (LABELS schema; import-labels' labels.parquet)")
    p.add_argument("--manifest", required=True, help="split manifest.csv (which frame is in which split)")
    p.add_argument("--out", required=True, help="proposer checkpoint (models/proposer.pt)")
    p.add_argument("--curves", required=True, help="per-epoch CSV")
    p.add_argument("--report", required=True, help="coverage JSON")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run from its saved state")
    p.set_defaults(run=_proposer)

    p = sub.add_parser("evaluate", help="fine-tuned models on the test split, or one model on labelled images",
                       description="Study mode (--splits, --models): every fine-tuned model on the val and test "
                                   "splits, intervals over seeds, the best initialisation by val loss. Image-set "
                                   "mode (--model, --images, --labels): one model on another team's labelled "
                                   "frames, cut into patches as the pipeline does.")
    p.add_argument("--splits", help="folder written by split")
    p.add_argument("--models", help="folder of fine-tuned models (models/finetuned)")
    p.add_argument("--results", help="results JSON (DVC metrics)")
    p.add_argument("--predictions", help="per-patch predictions Parquet")
    p.add_argument("--model", help="one checkpoint to evaluate on --images / --labels")
    p.add_argument("--images", help="a folder of camera images")
    p.add_argument("--labels", help="their labels: YOLO folder, COCO / CVAT / Label Studio file")
    p.add_argument("--format", choices=["yolo", "coco", "cvat", "labelstudio"], help="check the labels' format")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(run=_evaluate)

    p = sub.add_parser("report", help="the study report: results.md, plots, reports/index.html",
                       description="The paper's tables beside ours, label efficiency, per-condition results, "
                                   "curves, precision-recall, the pseudo-label audit and galleries of the best "
                                   "model's worst errors, as Markdown, PNG + CSV plots and one static HTML page.")
    p.add_argument("--results", required=True, help="metrics/results.json from evaluate")
    p.add_argument("--predictions", required=True, help="predictions Parquet from evaluate")
    p.add_argument("--splits", required=True, help="folder written by split (patch pixels for the galleries)")
    p.add_argument("--curves", required=True, help="folder of the fine-tuning curves (metrics/finetuned)")
    p.add_argument("--pretext", help="folder of the pretext curves (metrics/pretext)")
    p.add_argument("--audit", required=True, help="refinement audit JSON")
    p.add_argument("--quality", required=True, help="pseudo-label quality JSON")
    p.add_argument("--split-summary", required=True, help="split summary JSON")
    p.add_argument("--markdown", required=True, help="Markdown tables (metrics/results.md)")
    p.add_argument("--plots", required=True, help="folder of plot data for dvc plots (metrics/plots)")
    p.add_argument("--html", required=True, help="the HTML report (reports/index.html); figures beside it")
    p.add_argument("--detect", nargs="+", metavar="JSON", help="full-frame AP files of detect runs (--metrics): "
                                                               "the report's first section")
    p.add_argument("--overlays", nargs="+", metavar="DIR", help="detect output folders whose overlays to show")
    p.add_argument("--headline", help="write the few figures compared across experiments here (JSON; the "
                                      "study's dvc metrics)")
    p.add_argument("--coverage", help="the proposer stage's candidate coverage (reports/proposer/coverage.json)")
    p.set_defaults(run=_report)

    p = sub.add_parser("detect", help="full-frame ball detection with the patch model (+ overlays, full-frame AP)",
                       description="Generate ball candidates on every frame (logs, videos, image folders or a "
                                   "frames store), classify and regress them with the model in batches, merge "
                                   "with NMS; write detections.parquet, frames.csv, summary.json, optional overlays.")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--model", help="detector checkpoint (.pt) or exported model (.onnx)")
    which.add_argument("--chosen", metavar="RESULTS", help="the checkpoint the evaluate stage chose on validation "
                                                           "(best.checkpoint of its results.json)")
    p.add_argument("--input", required=True, nargs="+", metavar="PATH",
                   help="logs / videos / image folders / frames stores")
    p.add_argument("--out", required=True, help="output folder (replaced atomically)")
    p.add_argument("--proposals", choices=["learned", "classical", "sliding"], help="override detect.proposals")
    p.add_argument("--proposer", help="override detect.proposer (the proposer checkpoint of proposals learned)")
    p.add_argument("--score-threshold", type=float, help="override detect.score_threshold")
    p.add_argument("--every-nth", type=int, help="override detect.every_nth (logs / videos)")
    p.add_argument("--draw", action="store_true", help="write overlays/<frame id>.png (truth in cyan with --labels)")
    p.add_argument("--video", action="store_true", help="write video/<source>_<camera>.mp4 (mp4v)")
    p.add_argument("--fps", type=float, default=10.0, help="frame rate of --video (default: %(default)s)")
    p.add_argument("--labels", help="labels Parquet (LABELS schema) or an annotation export (CVAT, COCO, YOLO, "
                                    "Label Studio; classes through refine.class_map): full-frame AP@0.5 and "
                                    "mAP@0.70:0.95 over the labelled frames")
    p.add_argument("--manifest", help="split manifest.csv, with --split: only that split's frames")
    p.add_argument("--split", choices=["train", "val", "test"], help="only frames of this split (needs --manifest)")
    p.add_argument("--metrics", help="also write the full-frame AP here (JSON, for dvc metrics)")
    p.add_argument("--name", help="what the frames are, for the report (default: the input paths)")
    p.add_argument("--skip-missing", action="store_true",
                   help="an absent --input or --labels path is not an error: write a 'skipped' summary and metrics")
    p.set_defaults(run=_detect)

    p = sub.add_parser("export", help="the validation-chosen detector -> ONNX (+ model card, optional TorchScript)",
                       description="Export the model that evaluate chose on validation loss (results.json best."
                                   "checkpoint) to ONNX with a dynamic batch axis, check ONNX Runtime parity, "
                                   "and write the model card.")
    p.add_argument("--results", default="metrics/results.json", help="evaluate's results (default: %(default)s)")
    p.add_argument("--model", help="export this checkpoint instead of the chosen one: the final model "
                                   "(stage final) of the chosen run")
    p.add_argument("--out", default="models/ball_detector.onnx", help="ONNX file (default: %(default)s)")
    p.add_argument("--card", default="models/model_card.md", help="model card (default: %(default)s)")
    p.add_argument("--torchscript", help="TorchScript path when export.torchscript (default: beside --out, .pt)")
    p.add_argument("--proposer", help="also export this proposer checkpoint (models/proposer.pt)")
    p.add_argument("--proposer-out", help="its ONNX file (default: ball_proposer.onnx beside --out)")
    p.add_argument("--robot-out", help="folder for the robots' files: SPQR's three ONNX files (spqr/) and "
                                       "CompiledNN's Keras HDF5 (compiled_nn/), with their contract (README.md)")
    p.add_argument("--detect", nargs="+", metavar="JSON", help="full-frame AP files of detect runs (--metrics), "
                                                               "for the model card")
    p.set_defaults(run=_export)

    p = sub.add_parser("import-spqr", help="a model in SPQR's three-file layout -> an initialisation checkpoint",
                       description="Read a ball detector in SPQR's three-file ONNX layout (their published "
                                   "feature_extractor_spqr.onnx, classification_spqr.onnx, detection_spqr.onnx, or "
                                   "ours from export) into this pipeline's detector, checked against the files in "
                                   "ONNX Runtime, and write it as a checkpoint that finetune.inits can name.")
    p.add_argument("--model", required=True, help="folder of the three ONNX files")
    p.add_argument("--out", default="models/pretext/spqr.pt", help="checkpoint (default: %(default)s)")
    p.set_defaults(run=_import_spqr)
    return parser


class _Terminated(KeyboardInterrupt):
    """SIGTERM (a CI job cancelled, ``kill``), raised like Ctrl-C so the atomic writes in flight
    remove their temporaries (Python's default for SIGTERM is to die on the spot)."""


def _terminate(signum, frame) -> None:
    raise _Terminated


def main(argv: list[str] | None = None) -> int:
    from pipeline import numerics

    numerics.pin()  # before any command imports torch
    args = build_parser().parse_args(argv)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        with logging_to_stderr(args.quiet, args.verbose):
            args.run(args)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # disk full, permission denied, ... outside pipeline.store: no traceback either
        where = " -> ".join(str(p) for p in (exc.filename, exc.filename2) if p is not None)
        print(f"error: {where + ': ' if where else ''}{exc.strerror or exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt as exc:
        print("interrupted; outputs left as they were", file=sys.stderr)
        return 128 + signal.SIGTERM if isinstance(exc, _Terminated) else 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0
