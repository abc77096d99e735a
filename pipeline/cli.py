"""``python -m pipeline COMMAND``: one thin command per stage (parse, read params, call the core,
print a summary). The cores live in their own modules and never parse arguments."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.errors import PipelineError
from pipeline.params import DEFAULT_PARAMS, stage_config


def _simulate(args: argparse.Namespace) -> None:
    from pipeline.simulate import SimulateConfig, simulate

    config = stage_config(SimulateConfig, args.params, "simulate", {"seed": args.seed, "logs": args.logs,
                                                                   "frames_per_log": args.frames_per_log})
    result = simulate(Path(args.out), Path(args.truth), config, progress=not args.quiet)
    print(result.summary())


def _extract(args: argparse.Namespace) -> None:
    from pipeline.extract import ExtractConfig, extract

    config = stage_config(ExtractConfig, args.params, "extract", {"every_nth": args.every_nth, "codec": args.codec,
                                                                 "workers": args.workers})
    inputs = [Path(p) for p in (args.input or [config.input])]
    result = extract(inputs, Path(args.out), config, Path(args.png) if args.png else None, progress=not args.quiet)
    for r in result.reports:
        if r.truncated or r.corrupt or r.problems:
            print(f"  {r.source}: {r.corrupt} corrupt, truncated={r.truncated}; " + "; ".join(r.problems[:3]), file=sys.stderr)
    print(result.summary())


def _prelabel(args: argparse.Namespace) -> None:
    from pipeline.prelabel import PrelabelConfig, prelabel

    config = stage_config(PrelabelConfig, args.params, "prelabel", {"backend": args.backend})
    from pipeline.prelabel import write_report

    result = prelabel(Path(args.frames), Path(args.out), config, Path(args.truth) if args.truth else None,
                      progress=not args.quiet)
    if args.report:
        write_report(result, config, Path(args.report))
    print(result.summary())


def _patches(args: argparse.Namespace) -> None:
    from pipeline.patches import PatchesConfig, cut_patches

    config = stage_config(PatchesConfig, args.params, "patches", {"seed": args.seed})
    print(cut_patches(Path(args.frames), Path(args.labels), Path(args.out), config, progress=not args.quiet).summary())


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m pipeline", description=__doc__.split("\n")[0])
    parser.add_argument("--params", default=str(DEFAULT_PARAMS), help="params file (default: %(default)s)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("simulate", help="render the demo logs (B-Human .log and .mcap) and their ground truth",
                       description="Render synthetic NAO head-camera sequences of an SPL field into real log "
                                   "files, with ground truth (ball circles, robot and post boxes) in a table.")
    p.add_argument("--out", required=True, help="folder for the log files")
    p.add_argument("--truth", required=True, help="Parquet file for the ground truth")
    p.add_argument("--seed", type=int, help="override simulate.seed")
    p.add_argument("--logs", type=int, help="override simulate.logs")
    p.add_argument("--frames-per-log", type=int, help="override simulate.frames_per_log")
    p.set_defaults(run=_simulate)

    p = sub.add_parser("extract", help="logs / videos / image folders -> frames store (every Nth frame)",
                       description="Read B-Human/SimRobot .log, MCAP, video files and image folders (format "
                                   "detected from content), keep every Nth upper image with the lower images "
                                   "after it (SimRobot's rule), and write the frames store.")
    p.add_argument("--input", nargs="+", metavar="PATH", help="log files or folders (default: extract.input)")
    p.add_argument("--out", required=True, help="frames store folder (replaced atomically)")
    p.add_argument("--every-nth", type=int, help="override extract.every_nth (default 20)")
    p.add_argument("--png", metavar="DIR", help="also write upper_%%06d.png / lower_%%06d.png per source, by timestamp")
    p.add_argument("--codec", help="override extract.codec (png, webp, zstd)")
    p.add_argument("--workers", type=int, help="override extract.workers (0 = all cores)")
    p.set_defaults(run=_extract)

    p = sub.add_parser("prelabel", help="pseudo-label every frame (classical, or existing YOLO/COCO detections)",
                       description="Run a labeller backend over the frames store and write one row per box "
                                   "(ball, robot) to a Parquet table; with --truth, print ball precision/recall.")
    p.add_argument("--frames", required=True, help="frames store folder")
    p.add_argument("--out", required=True, help="labels Parquet file (replaced atomically)")
    p.add_argument("--backend", help="override prelabel.backend")
    p.add_argument("--truth", help="ground-truth table (the simulator's) to measure pseudo-label quality")
    p.add_argument("--report", metavar="DIR", help="write quality.json, report.md and scores.png here")
    p.set_defaults(run=_prelabel)

    p = sub.add_parser("patches", help="ball / no-ball patches from frames and any labels table",
                       description="Cut positives around every labelled ball (jittered scale and offset, "
                                   "x/y/r normalised) and random + hard negatives; write Parquet and a contact sheet.")
    p.add_argument("--frames", required=True, help="frames store folder")
    p.add_argument("--labels", required=True, help="labels Parquet file (pseudo or refined)")
    p.add_argument("--out", required=True, help="patches folder (replaced atomically)")
    p.add_argument("--seed", type=int, help="override patches.seed")
    p.set_defaults(run=_patches)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.run(args)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted; outputs left as they were", file=sys.stderr)
        return 130
    return 0
