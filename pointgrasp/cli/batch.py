"""``pointgrasp batch``: every frame of datasets perceived into files, resumably, in parallel."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pointgrasp.cli import options, output

NAME = "batch"
HELP = "perceive every frame of datasets into files, resumably, in parallel"
DESCRIPTION = """Writes DIR/frames/ID.json per frame (the frame objects of perceive
--json), DIR/summary.csv and DIR/summary.parquet, and DIR/failures.jsonl. A rerun skips the
frames already done. Exit 0 when every frame succeeded, 1 when some failed, 2 for bad
arguments."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``batch``; :func:`run` runs it."""
    parser.add_argument("datasets", nargs="+", help="dataset folders")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.add_argument("--workers", type=options.positive_int, default=None,
                        help="worker processes (default: all cores)")
    parser.add_argument("--executor", choices=("local", "ray"), default="local",
                        help="local processes (default) or Ray")
    parser.add_argument("--address", help="Ray cluster address (default: a local Ray)")
    parser.add_argument("--overlay", action="store_true", help="write DIR/overlays/ID.png")
    options.add_json(parser, "print the run's counts as JSON")
    options.add_perception_options(parser)


def run(args: argparse.Namespace) -> int:
    """Run the batch; exit 1 when some frames failed or it stopped early."""
    from pointgrasp.apps.batch import run_batch

    report = run_batch([Path(d) for d in args.datasets], Path(args.out), args.workers,
                       args.executor, args.address, options.perception_params(args), args.seed,
                       args.overlay)
    if args.json:
        output.print_json(report.to_dict())
    else:
        summary = report.to_dict()
        print(f"{summary['frames']} frames: {summary['processed']} processed, "
              f"{summary['skipped']} already done, {summary['failed']} failed "
              f"({summary['frames_per_second']} frames/s); results in {args.out}")
    for failure in report.failures:
        print(f"pointgrasp: frame {failure['id']} failed: {failure['reason']}", file=sys.stderr)
    if report.aborted:
        print(f"pointgrasp: the run stopped early: {report.aborted}", file=sys.stderr)
    return options.EXIT_INCOMPLETE if report.failures or report.aborted else options.EXIT_OK
