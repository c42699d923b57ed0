"""``pointgrasp batch``: every frame of datasets perceived into files, resumably, in parallel."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pointgrasp.cli import options, output
from pointgrasp.errors import UsageError

NAME = "batch"
HELP = "perceive every frame of datasets into files, resumably, in parallel"
DESCRIPTION = """Writes DIR/frames/ID.json per frame (the frame objects of perceive
--json; with --markers also "markers" and "markers_rejected", as marker --json gives
them), DIR/summary.csv and DIR/summary.parquet, and DIR/failures.jsonl. A rerun skips the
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
    parser.add_argument("--calibration", metavar="FILE",
                        help="a calibration file (pointgrasp calibrate or calibrate-camera): "
                             "take out the depth bend and scale it measured, use its "
                             "intrinsics and distortion when it holds a lens, for perception "
                             "and markers alike")
    options.add_json(parser, "print the run's counts as JSON")
    options.add_perception_options(parser)
    markers = parser.add_argument_group("markers (as pointgrasp marker measures them)")
    markers.add_argument("--markers", action="store_true",
                         help="measure the ArUco markers of every frame too")
    # no defaults here, so that one given without --markers is caught
    options.add_marker_options(markers, with_defaults=False)


def run(args: argparse.Namespace) -> int:
    """Run the batch; exit 1 when some frames failed or it stopped early."""
    from pointgrasp.apps.batch import BatchSettings, MarkerOptions, run_batch

    given = {k: getattr(args, k) for k in options.MARKER_DEFAULTS if getattr(args, k) is not None}
    if given and not args.markers:
        raise UsageError(", ".join(f"--{k}" for k in given) + " measure markers: add --markers")
    markers = MarkerOptions(**{**options.MARKER_DEFAULTS, **given}) if args.markers else None
    settings = BatchSettings(options.perception_params(args), args.seed, args.overlay, markers)
    report = run_batch([Path(d) for d in args.datasets], Path(args.out), args.workers,
                       args.executor, args.address, settings, calibration=args.calibration)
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
