"""``pointgrasp bench``: pointgrasp's pipeline timed against a plain Open3D pipeline."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pointgrasp.cli import options
from pointgrasp.errors import UsageError

NAME = "bench"
HELP = "time the pipeline against a plain Open3D pipeline"
DESCRIPTION = """Per-frame median time of pointgrasp's pipeline and of the plain Open3D
pipeline (voxel 5 mm, segment_plane, estimate_normals, detect_planar_patches,
cluster_dbscan, get_oriented_bounding_box) on the same frames, in one run."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``bench``; :func:`run` runs it."""
    parser.add_argument("datasets", nargs="*", help="dataset folders")
    parser.add_argument("--repeat", type=options.positive_int, default=5,
                        help="runs per frame (passes over the frames with --batch)")
    parser.add_argument("--batch", action="store_true",
                        help="instead: batch frames per second at 1 and 2 workers")
    parser.add_argument("--sim", action="store_true",
                        help="time the simulated camera (10 x --repeat frames) instead")
    parser.add_argument("--rig", default="vicra",
                        help="simulated rig for --sim (default vicra)")
    parser.add_argument("--marker", action="store_true",
                        help="time marker measurement on simulated frames instead")
    options.add_json(parser)
    options.add_perception_options(parser)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark the options choose and print its report."""
    from pointgrasp.apps.bench import (
        format_report,
        run_batch_benchmark,
        run_benchmark,
        run_marker_benchmark,
        run_sim_benchmark,
    )

    datasets = [Path(d) for d in args.datasets]
    if args.sim:
        report = run_sim_benchmark(args.rig, args.repeat * 10, args.seed)
    elif args.marker:
        report = run_marker_benchmark(repeat=args.repeat, seed=args.seed)
    elif not datasets:
        raise UsageError("bench needs dataset folders, or --sim")
    elif args.batch:
        report = run_batch_benchmark(datasets, args.repeat, options.perception_params(args))
    else:
        report = run_benchmark(datasets, args.repeat, args.seed, options.perception_params(args))
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return options.EXIT_OK
