"""``pointgrasp run``: grasp every object on the table and place each on a target marker."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from pointgrasp.cli import options, output
from pointgrasp.errors import UsageError

NAME = "run"
HELP = "grasp every object on the table and place each on a target marker"
DESCRIPTION = """Calibrate (or load a calibration that still holds), perceive the objects,
and for each: servo above its grasp point, turn the tool, open, descend, close, lift, check
by vision that it left the table (one retry), carry it to a free target marker and release
it. Writes a run folder (frames, overlays, the calibration, log.txt, run.json). Exit 0 when
every object was placed, 1 when some were not or the robot was stopped (the reason is
printed), 2 for bad input."""
DRIVES_ROBOT = True


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``run``; :func:`run` runs it."""
    options.add_rig_options(parser, "sim (the simulated VICRA, default), sim:FILE.yaml, or vicra, "
                            "FILE.yaml (hardware: with --port and --camera)")
    parser.add_argument("--calibration", metavar="FILE",
                        help="use this calibration while it holds; calibrate and write it "
                             "otherwise (default: calibrate for this run only)")
    parser.add_argument("--method", choices=("least_squares", "two_step"),
                        default="least_squares",
                        help="calibration method (default least_squares)")
    parser.add_argument("--out", metavar="DIR", help="run folder (default runs/DATE-TIME)")
    parser.add_argument("--overwrite", action="store_true", help="replace a run folder")
    options.add_seed(parser, "simulated rig and perception seed (default 0)")
    options.add_profile(parser, "simulated error sources (default realistic)")
    parser.add_argument("--objects", type=int, choices=range(1, 6), metavar="{1..5}",
                        help="objects on the simulated table (default 3)")
    parser.add_argument("--targets", type=int, choices=range(0, 6), metavar="{0..5}",
                        help="target markers on the simulated table (default: one per object)")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    options.add_json(parser, 'print {"calibration", "picks", "stopped", "folder"}')


def run(args: argparse.Namespace) -> int:
    """Run the grasps; exit 0 when every object was placed, 1 when not or stopped."""
    from calibration.scara import CalibrationError
    from drivers.errors import DriverError
    from drivers.files import OwnedFolder
    from pointgrasp.errors import PerceptionError
    from pointgrasp.tasks.rigs import open_rig
    from pointgrasp.tasks.run import GraspRun

    out = Path(args.out or time.strftime("runs/%Y%m%d-%H%M%S"))
    files = OwnedFolder(out)
    if out.exists() and any(out.iterdir()):
        if not args.overwrite:
            raise UsageError(f"{out} is not empty: choose another --out, or --overwrite")
        files.check_replaceable()       # before the rig opens: nothing foreign is touched
    objects, targets = _table(args)

    def progress(message: str) -> None:
        if not args.quiet:
            print(f"pointgrasp: {message}", file=sys.stderr)

    with open_rig(args.rig, args.seed, args.profile, port=args.port, camera=args.camera,
                  firmware=args.firmware,
                  baudrate=args.baudrate, objects=objects, targets=targets) as rig:
        if args.overwrite:
            files.clear()
        # Leaving the run on any exception (a signal, a bad file) stops the arm first.
        with GraspRun(rig, out, seed=args.seed, progress=progress) as grasps:
            try:
                grasps.calibrate(args.calibration, args.method)
            except (DriverError, PerceptionError, CalibrationError) as exc:
                grasps.stop(f"calibration: {exc}")      # a fault, not bad input: exit 1
            else:
                grasps.run()
    report = grasps.report()
    if args.json:
        output.print_json(report)
    else:
        _print_picks(report)
    if grasps.stopped:
        print(f"pointgrasp: the run stopped: {grasps.stopped}", file=sys.stderr)
    placed = sum(p["placed"] for p in report["picks"])
    all_placed = report["picks"] and placed == len(report["picks"]) and not grasps.stopped
    return options.EXIT_OK if all_placed else options.EXIT_INCOMPLETE


def _table(args: argparse.Namespace) -> tuple[int, int]:
    """The simulated table's objects and target markers (``--objects``, ``--targets``)."""
    simulated = args.rig == "sim" or args.rig.startswith("sim:")
    if not simulated and (args.objects is not None or args.targets is not None):
        raise UsageError("--objects and --targets lay out the simulated table (--rig sim)")
    objects = 3 if args.objects is None else args.objects
    return objects, objects if args.targets is None else args.targets


def _print_picks(report: dict) -> None:
    """A table row per pick (sizes and errors in mm), then the run folder."""
    print(f"{'object':>6s} {'size (mm)':>18s} {'width':>6s} {'iter':>4s} {'error':>8s} "
          f"{'tool':>6s} {'grasped':>7s} {'placed':>6s}  reason")
    for p in report["picks"]:
        error = "-" if p["final_error_mm"] is None else f"{p['final_error_mm']:.2f}mm"
        tool = "-" if p["tool_angle_deg"] is None else f"{p['tool_angle_deg']:.0f}°"
        size = "x".join(f"{v:.0f}" for v in p["shape_mm"])
        print(f"{p['object']:6d} {size:>18s} {p['width_mm']:6.1f} {p['servo_iterations']:4d} "
              f"{error:>8s} {tool:>6s} {'yes' if p['grasped'] else 'no':>7s} "
              f"{'yes' if p['placed'] else 'no':>6s}  {p['reason']}")
    if not report["picks"]:
        print("no object to pick was found")
    print(f"run folder: {report['folder']}")
