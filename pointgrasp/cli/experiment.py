"""``pointgrasp experiment``: the papers' experiments on the simulated rigs."""

from __future__ import annotations

import argparse
from pathlib import Path

from pointgrasp.cli import options, output
from pointgrasp.errors import UsageError

DEFAULT_TRIALS = {"calibration": 20, "servo": 75, "grasp": 60, "dobot": 30}
DOBOT_GRID = 10                 # the Dobot experiment's grid is DOBOT_GRID x DOBOT_GRID


NAME = "experiment"
HELP = "experiments on the simulated rig"
DESCRIPTION = """calibration: the hand-eye methods side by side (paper 002's two-step,
paper 001's three-point, the least-squares axis fit, OpenCV's solvers). servo: paper 002's
Table 1 and Figure 9 (5 calibrations x 15 targets, the camera re-aimed between
calibrations). grasp: paper 002's Table 2 (12 sets of a calibration and 5 grasps). dobot:
paper 001's Tables I-III on the simulated Dobot (a 10x10 grid before and after the linear
correction, 30 servo targets)."""
DRIVES_ROBOT = True


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``experiment``; :func:`run` runs it."""
    parser.add_argument("name", choices=tuple(DEFAULT_TRIALS))
    parser.add_argument("--trials", type=options.positive_int, default=None,
                        help="trials (default: calibration 20, servo 75, grasp 60, "
                             "dobot 30 servo targets)")
    parser.add_argument("--plot", metavar="PNG",
                        help="servo, dobot: the cumulative error histogram (paper 002's "
                             "Figure 9); grasp: the outcomes")
    parser.add_argument("--out", metavar="DIR",
                        help="grasp: keep the run folders here (default: a temporary "
                             "folder)")
    parser.add_argument("--grid", type=options.positive_int, default=DOBOT_GRID, metavar="N",
                        help=f"dobot: the grid's side (default {DOBOT_GRID})")
    parser.add_argument("--firmware", choices=("open-dobot",),
                        help="dobot: the real open-dobot firmware on a simulated board under "
                             "the driver (needs the firmware bundle)")
    options.add_seed(parser)
    options.add_json(parser)


def run(args: argparse.Namespace) -> int:
    """Run the experiment ``args.name``, draw ``--plot`` and print its report."""
    from pointgrasp.tasks.run import json_ready

    trials = args.trials or DEFAULT_TRIALS[args.name]
    if args.out and args.name == "grasp" and Path(args.out).is_dir() and \
            any(Path(args.out).iterdir()):
        raise UsageError(f"{args.out} is not empty: choose another --out")
    if args.plot and args.name == "calibration":
        raise UsageError("--plot draws the servo, grasp and dobot experiments")
    if args.name != "dobot" and (args.firmware or args.grid != DOBOT_GRID):
        raise UsageError("--grid and --firmware are the dobot experiment's")
    total = args.grid * args.grid + trials if args.name == "dobot" else trials
    with output.progress_bar(desc=args.name, unit="trial", total=total) as bar:
        report = _experiment(args, trials, bar.update)
    if args.plot:
        _plot(args.name, report, args.plot)
    if args.json:
        output.print_json(json_ready(report))
    else:
        {"servo": _print_servo, "calibration": _print_calibration, "grasp": _print_grasp,
         "dobot": _print_dobot}[args.name](report)
    return options.EXIT_OK


def _experiment(args: argparse.Namespace, trials: int, progress) -> dict:
    """The report of the experiment ``args.name``; ``progress()`` after each trial."""
    from pointgrasp.apps import experiments

    if args.name == "calibration":
        return experiments.calibration_experiment(trials, args.seed, progress=progress)
    if args.name == "servo":
        return experiments.servo_experiment(trials, args.seed, progress=progress)
    if args.name == "grasp":
        return experiments.grasp_experiment(trials, args.seed, folder=args.out,
                                            progress=progress)
    return experiments.dobot_experiment(args.seed, args.grid, trials, progress=progress,
                                        firmware=args.firmware)


def _plot(name: str, report: dict, path: str) -> None:
    """The grasp outcomes, or the cumulative histogram of the servo errors, into ``path``."""
    from pointgrasp.apps import experiments

    if name == "grasp":
        experiments.plot_outcomes(report, path)
        return
    errors = report["errors_mm"] if name == "servo" else \
        report.get("servo", {}).get("errors_mm", [])
    title = ("servo trials (paper 002, Figure 9)" if name == "servo"
             else "Dobot servo targets (paper 001, Table III)")
    experiments.plot_cumulative(errors, path, f"{len(errors)} {title}")


def _print_grasp(report: dict) -> None:
    paper = report["paper"]
    print(f"{report['trials']} grasps in {report['sets']} sets (a calibration each, seed "
          f"{report['seed']}): {report['successes']} placed on the target, success rate "
          f"{100 * (report['success_rate'] or 0):.1f} % (paper 002: {paper['successes']} of "
          f"{paper['trials']}, {100 * paper['success_rate']:.2f} %, recognition failures "
          f"excluded)")
    for failure in report["failures"]:
        print(f"failed (set {failure['set']}, {failure['object']} "
              f"{'x'.join(f'{v:.0f}' for v in failure['size_mm'])} mm): {failure['reason']}")
    if report["folder"]:
        print(f"run folders: {report['folder']}")


def _print_dobot(report: dict) -> None:
    paper = report["paper"]
    grid = report.get("grid")
    if grid:
        before, after = grid["before"], grid["after"]
        print(f"Table I, vision against truth over a {grid['size']}x{grid['size']} grid: max "
              f"{before['max_mm']:.2f} mm before the linear correction, {after['max_mm']:.2f} "
              f"mm after (held-out points; paper 001: "
              f"{paper['table_I_vision']['before']['max_mm']:.2f} and "
              f"{paper['table_I_vision']['after']['max_mm']:.2f} mm)")
    servo = report.get("servo")
    if servo and servo["trials"]:
        print(f"Table III, {servo['trials']} servo targets: mean {servo['mean_error_mm']:.2f} "
              f"mm, max {servo['max_error_mm']:.2f} mm, under 5 mm "
              f"{100 * servo['fraction_under_5mm']:.0f} %, median iterations "
              f"{servo['median_iterations']:.0f} (paper 001: max "
              f"{paper['table_III_servo']['max_error_mm']:.0f} mm)")
    for failure in report["failures"]:
        print(f"failed ({failure.get('stage', '?')}): {failure['reason']}")


def _print_servo(report: dict) -> None:
    print(f"{report['trials']} servo trials over {report['calibrations']} calibrations "
          f"(seed {report['seed']}), marker {report['marker_height_above_target_m'] * 1000:.0f} "
          f"mm above the target, tolerance {report['tolerance_mm']:.1f} mm:")
    if not report["trials"]:
        print("no trial completed")
        return
    print(f"mean error {report['mean_error_mm']:.2f} mm (paper 002: 3.65), max "
          f"{report['max_error_mm']:.2f} mm, under 5 mm {100 * report['fraction_under_5mm']:.1f} "
          f"% (paper: 87.67 %), median iterations {report['median_iterations']:.0f}")
    for failure in report["failures"]:
        print(f"failed: {failure['reason']}")


def _print_calibration(report: dict) -> None:
    print(f"{report['trials']} calibrations of the simulated {report['rig']} (seed "
          f"{report['seed']}), positioning error with the marker "
          f"{report['marker_height_above_target_m'] * 1000:.0f} mm above the target:")
    print(f"{'method':20s} {'axis median':>11s} {'axis p95':>9s} {'pos median':>10s} "
          f"{'pos p95':>8s} failed")
    for name, m in report["methods"].items():
        axis, position = m["axis_error_deg"], m["position_error_mm"]
        if axis["median"] is None:
            print(f"{name:20s} {'-':>11s} {'-':>9s} {'-':>10s} {'-':>8s} {m['failed']}")
            continue
        print(f"{name:20s} {axis['median']:9.3f}° {axis['p95']:8.3f}° {position['median']:8.2f}"
              f"mm {position['p95']:6.2f}mm {m['failed']}")
