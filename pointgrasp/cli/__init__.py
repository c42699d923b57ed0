"""The ``pointgrasp`` command.

Every sub-command exits 0 on success and 2 on bad input, with a one-line
reason on stderr and never a traceback for a user's mistake; ``batch`` exits 1
when some frames failed (or the run stopped early) and the others are done.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from calibration.scara import CalibrationError
from calibration.store import CalibrationFileError
from drivers.errors import DriverError
from drivers.files import OwnedFolder
from pointgrasp.errors import Interrupted, PerceptionError, PointgraspError, UsageError

EXIT_OK, EXIT_INCOMPLETE, EXIT_BAD_INPUT = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line instead of argparse's usage block
        raise UsageError(message)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _seed(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must not be negative, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def _perception_params(args):
    from dataclasses import replace

    from pointgrasp.perception.scene import PerceptionParams

    params = PerceptionParams(stride=args.stride, z_range=(args.z_min, args.z_max))
    params = replace(params, grasp=replace(params.grasp, max_width=args.gripper_width))
    params.validate()
    return params


def _format_scene(scene) -> str:
    plane = scene.plane
    lines = [f"frame {scene.frame_id}: plane n=({plane.normal[0]:+.3f}, {plane.normal[1]:+.3f}, "
             f"{plane.normal[2]:+.3f}) ±{plane.normal_sigma_deg:.3f}° d={plane.offset:.3f} m, "
             f"{plane.inlier_ratio:.0%} inliers, "
             f"{len(scene.objects)} objects, {scene.timing_ms['total']:.1f} ms"]
    for index, obj in enumerate(scene.objects):
        c, s, g = obj.box.center, obj.box.size * 1000, obj.grasp
        lines.append(f"  {index:2d}  centre ({c[0]:+.3f}, {c[1]:+.3f}, {c[2]:.3f}) m  "
                     f"size {s[0]:5.1f} x {s[1]:5.1f} x {s[2]:5.1f} mm  grasp width "
                     f"{g.width * 1000:5.1f} mm  {'feasible' if g.feasible else 'too wide'}")
    return "\n".join(lines)


def cmd_perceive(args) -> int:
    from drivers.dataset import DatasetCamera
    from pointgrasp.perception.overlay import write_overlay
    from pointgrasp.perception.scene import perceive

    params = _perception_params(args)
    camera = DatasetCamera(args.dataset)
    if args.overlay:
        Path(args.overlay).mkdir(parents=True, exist_ok=True)    # fail before any work
    frames, failures = [], 0
    for frame_id in tqdm(camera.ids, desc="perceive", unit="frame", disable=None,
                         file=sys.stderr):
        try:
            frame = camera.load(frame_id)
            scene = perceive(frame, params, seed=args.seed)
        except (DriverError, PointgraspError) as exc:
            failures += 1
            print(f"pointgrasp: frame {frame_id} skipped: {exc}", file=sys.stderr)
            continue
        if args.overlay:
            write_overlay(Path(args.overlay) / f"{frame_id}.png", frame, scene)
        if args.json:
            frames.append(scene.to_dict())
        else:
            print(_format_scene(scene))
    if args.json:
        json.dump({"frames": frames}, sys.stdout)
        sys.stdout.write("\n")
    return EXIT_BAD_INPUT if failures else EXIT_OK


def cmd_marker(args) -> int:
    from drivers.dataset import DatasetCamera
    from pointgrasp.markers.detection import MarkerDetector
    from pointgrasp.markers.overlay import draw_markers
    from pointgrasp.perception.overlay import write_image

    detector = MarkerDetector(args.dictionary, args.size, refine=args.refine)
    camera = DatasetCamera(args.dataset)
    if args.overlay:
        Path(args.overlay).mkdir(parents=True, exist_ok=True)
    frames, failures = [], 0
    for frame_id in tqdm(camera.ids, desc="marker", unit="frame", disable=None,
                         file=sys.stderr):
        try:
            frame = camera.load(frame_id)
            found = detector.measure(frame)
        except (DriverError, PointgraspError) as exc:   # one bad frame; the others go on
            failures += 1
            print(f"pointgrasp: frame {frame_id} skipped: {exc}", file=sys.stderr)
            continue
        if args.overlay:
            write_image(Path(args.overlay) / f"{frame_id}.png", draw_markers(frame, found))
        markers = [m.to_dict() for m in found.markers.values()
                   if args.id is None or m.id == args.id]
        rejected = [{"id": i, "reason": r} for i, r in found.rejected
                    if args.id is None or i == args.id]
        frames.append({"id": frame_id, "markers": markers, "rejected": rejected})
        if not args.json:
            for m in markers:
                x, y, z = m["position"]
                depth = "no depth" if m["depth_z"] is None else f"depth {m['depth_z']:.3f}"
                print(f"frame {frame_id}: marker {m['id']} at ({x:+.4f}, {y:+.4f}, {z:.4f}) m "
                      f"+-{1000 * m['sigma'][2]:.1f} mm in z, {m['status']} (ArUco z "
                      f"{m['position_rgb'][2]:.4f}, {depth})")
            for r in rejected:
                print(f"frame {frame_id}: marker {r['id']} rejected: {r['reason']}")
            if not markers and not rejected:
                print(f"frame {frame_id}: no marker")
    if args.json:
        json.dump({"frames": frames}, sys.stdout)
        sys.stdout.write("\n")
    return EXIT_BAD_INPUT if failures else EXIT_OK


def cmd_synth(args) -> int:
    from drivers.dataset import DatasetWriter
    from drivers.synthetic import ASTRA_INTRINSICS, random_tabletop, render

    out = Path(args.out)
    writer = DatasetWriter(out, ASTRA_INTRINSICS, depth_scale=1000.0)
    truth = {}
    for index in tqdm(range(args.frames), desc="synth", unit="frame", disable=None,
                      file=sys.stderr):
        rng = np.random.default_rng([args.seed, index])
        scene = random_tabletop(rng, n_objects=args.objects)
        frame_id = f"{index:06d}"
        writer.write(render(scene, rng=rng, frame_id=frame_id))
        truth[frame_id] = scene.truth()
    writer.owner.write_json(out / "truth.json", {"frames": truth})
    if args.json:
        print(json.dumps({"dataset": str(out), "frames": args.frames}))
    else:
        print(f"wrote {args.frames} frames to {out}")
    return EXIT_OK


def cmd_record(args) -> int:
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise UsageError(f"{out} is not empty (pass --overwrite to record into it anyway)")
    if args.camera == "sim":
        return _record_sim(args, out)
    from drivers.cameras import open_camera
    from drivers.record import record

    name, _, path = args.camera.partition(":")
    options = {"device": args.device, "playback": args.playback, "width": args.width,
               "height": args.height, "fps": args.fps, "timeout_s": args.timeout,
               "openni_lib": args.openni_lib, "registration": args.registration,
               "calibration": args.calibration, "align": args.align}
    if name == "dataset":
        if not path:
            raise UsageError("--camera dataset:PATH needs the dataset folder")
        options = {"path": path}
    with open_camera(name, **options) as camera, tqdm(
            total=args.frames, desc="record", unit="frame", disable=None,
            file=sys.stderr) as bar:
        count = record(camera, out, args.frames, progress=bar.update)
    if args.json:
        print(json.dumps({"dataset": str(out), "camera": args.camera, "frames": count}))
    else:
        ended = "" if count == args.frames else " (the recording ended early)"
        print(f"wrote {count} frames from {args.camera} to {out}{ended}")
    return EXIT_OK


def _record_sim(args, out: Path) -> int:
    from drivers.rigs.spec import load_rig
    from drivers.sim.record import record_sim

    rig = load_rig(args.rig)
    with tqdm(total=args.frames, desc="record", unit="frame", disable=None,
              file=sys.stderr) as bar:
        truth = record_sim(out, rig, args.seed, args.frames, profile=args.profile,
                           objects=args.objects, targets=args.targets, progress=bar.update)
    if args.json:
        print(json.dumps({"dataset": str(out), "camera": "sim", "rig": rig.name,
                          "frames": len(truth["frames"]), "truth": str(out / "truth.json")}))
    else:
        print(f"wrote {len(truth['frames'])} frames of the simulated {rig.name} rig to {out}")
    return EXIT_OK


def cmd_calibrate(args) -> int:
    from calibration.store import write_calibration
    from pointgrasp.markers.detection import MarkerDetector
    from pointgrasp.tasks.calibrate import calibrate_rig, check_stored
    from pointgrasp.tasks.rigs import open_rig
    from pointgrasp.tasks.run import json_ready

    with open_rig(args.rig, args.seed, args.profile, port=args.port, camera=args.camera,
                  baudrate=args.baudrate) as rig:
        spec = rig.spec
        methods = (("least_squares", "two_step") if spec.kind == "scara"
                   else ("least_squares", "three_point"))
        if args.method not in methods:
            raise UsageError(f"--method {args.method}: the {spec.name} rig's methods are "
                             f"{', '.join(methods)}")
        out = Path(args.out)
        reason = "no calibration yet"
        if out.exists() and not args.force:
            # Another rig's file, a newer format or a damaged one is not overwritten unasked.
            stored, reason = check_stored(out, rig)
            if stored is not None:
                print(json.dumps({"calibration": str(out), "status": "valid"}) if args.json
                      else f"{out}: still valid (the supporting plane has not moved); "
                           f"--force recalibrates")
                return EXIT_OK
            print(f"pointgrasp: {reason}; recalibrating", file=sys.stderr)
        elif out.exists():
            reason = "forced"
        detector = MarkerDetector(spec.marker.dictionary, spec.marker.size)
        record, summary = calibrate_rig(rig, detector, args.method, args.seed)
        write_calibration(out, record)
    summary = {"calibration": str(out), "status": "calibrated", "reason": reason, **summary}
    if args.json:
        print(json.dumps(json_ready(summary)))
    else:
        truth = ", ".join(f"{k.removeprefix('simulated_')} {v:.3f}" for k, v in summary.items()
                          if k.startswith("simulated_"))
        print(f"{out}: {summary['method']} calibration ({reason})"
              + (f"; on the simulated rig it is {truth}" if truth else ""))
    return EXIT_OK


def cmd_run(args) -> int:
    from pointgrasp.tasks.rigs import open_rig
    from pointgrasp.tasks.run import GraspRun

    out = Path(args.out or time.strftime("runs/%Y%m%d-%H%M%S"))
    files = OwnedFolder(out)
    if out.exists() and any(out.iterdir()):
        if not args.overwrite:
            raise UsageError(f"{out} is not empty: choose another --out, or --overwrite")
        files.check_replaceable()       # before the rig opens: nothing foreign is touched
    simulated = args.rig == "sim" or args.rig.startswith("sim:")
    if not simulated and (args.objects is not None or args.targets is not None):
        raise UsageError("--objects and --targets lay out the simulated table (--rig sim)")
    objects = 3 if args.objects is None else args.objects
    targets = objects if args.targets is None else args.targets

    def progress(message: str) -> None:
        if not args.quiet:
            print(f"pointgrasp: {message}", file=sys.stderr)

    with open_rig(args.rig, args.seed, args.profile, port=args.port, camera=args.camera,
                  baudrate=args.baudrate, objects=objects, targets=targets) as rig:
        if args.overwrite:
            files.clear()
        # Leaving the run on any exception (a signal, a bad file) stops the arm first.
        with GraspRun(rig, out, seed=args.seed, progress=progress) as run:
            try:
                run.calibrate(args.calibration, args.method)
            except (DriverError, PerceptionError, CalibrationError) as exc:
                run.stop(f"calibration: {exc}")      # a fault, not bad input: exit 1
            else:
                run.run()
    report = run.report()
    if args.json:
        print(json.dumps(report))
    else:
        _print_picks(report)
    if run.stopped:
        print(f"pointgrasp: the run stopped: {run.stopped}", file=sys.stderr)
    placed = sum(p["placed"] for p in report["picks"])
    return EXIT_OK if report["picks"] and placed == len(report["picks"]) and not run.stopped \
        else EXIT_INCOMPLETE


def _print_picks(report: dict) -> None:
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


def cmd_experiment(args) -> int:
    from pointgrasp.apps import experiments
    from pointgrasp.tasks.run import json_ready

    trials = args.trials or {"calibration": 20, "servo": 75, "grasp": 60, "dobot": 30}[
        args.name]
    if args.out and args.name == "grasp" and Path(args.out).is_dir() and \
            any(Path(args.out).iterdir()):
        raise UsageError(f"{args.out} is not empty: choose another --out")
    if args.plot and args.name == "calibration":
        raise UsageError("--plot draws the servo, grasp and dobot experiments")
    grid = 10
    total = grid * grid + trials if args.name == "dobot" else trials
    with tqdm(total=total, desc=args.name, unit="trial", disable=None,
              file=sys.stderr) as bar:
        if args.name == "calibration":
            report = experiments.calibration_experiment(trials, args.seed, progress=bar.update)
        elif args.name == "servo":
            report = experiments.servo_experiment(trials, args.seed, progress=bar.update)
        elif args.name == "grasp":
            report = experiments.grasp_experiment(trials, args.seed, folder=args.out,
                                                  progress=bar.update)
        else:
            report = experiments.dobot_experiment(args.seed, grid, trials,
                                                  progress=bar.update)
    if args.plot:
        if args.name == "grasp":
            experiments.plot_outcomes(report, args.plot)
        else:
            errors = report["errors_mm"] if args.name == "servo" else \
                report.get("servo", {}).get("errors_mm", [])
            title = ("servo trials (paper 002, Figure 9)" if args.name == "servo"
                     else "Dobot servo targets (paper 001, Table III)")
            experiments.plot_cumulative(errors, args.plot, f"{len(errors)} {title}")
    if args.json:
        print(json.dumps(json_ready(report)))
    else:
        {"servo": _print_servo, "calibration": _print_calibration, "grasp": _print_grasp,
         "dobot": _print_dobot}[args.name](report)
    return EXIT_OK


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


def cmd_bench(args) -> int:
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
        report = run_batch_benchmark(datasets, args.repeat, _perception_params(args))
    else:
        report = run_benchmark(datasets, args.repeat, args.seed, _perception_params(args))
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return EXIT_OK


EXIT_SOME_FAILED = 1


def cmd_batch(args) -> int:
    from pointgrasp.apps.batch import run_batch

    report = run_batch([Path(d) for d in args.datasets], Path(args.out), args.workers,
                       args.executor, args.address, _perception_params(args), args.seed,
                       args.overlay)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        summary = report.to_dict()
        print(f"{summary['frames']} frames: {summary['processed']} processed, "
              f"{summary['skipped']} already done, {summary['failed']} failed "
              f"({summary['frames_per_second']} frames/s); results in {args.out}")
    for failure in report.failures:
        print(f"pointgrasp: frame {failure['id']} failed: {failure['reason']}", file=sys.stderr)
    if report.aborted:
        print(f"pointgrasp: the run stopped early: {report.aborted}", file=sys.stderr)
    return EXIT_SOME_FAILED if report.failures or report.aborted else EXIT_OK


def _add_perception_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=_seed, default=0, help="RANSAC seed (default 0)")
    parser.add_argument("--stride", type=_positive_int, default=2,
                        help="pixel step of the point grid (default 2)")
    parser.add_argument("--z-min", type=_positive_float, default=0.3,
                        help="near limit, m (0.3)")
    parser.add_argument("--z-max", type=_positive_float, default=2.0,
                        help="far limit, m (2.0)")
    parser.add_argument("--gripper-width", type=_positive_float, default=0.15,
                        help="largest gripper opening, m (0.15)")


def _add_rig_options(parser: argparse.ArgumentParser, rig_help: str) -> None:
    parser.add_argument("--rig", default="sim", help=rig_help)
    parser.add_argument("--port", help="hardware: the arm's serial port")
    parser.add_argument("--baudrate", type=_positive_int, help="hardware: baud rate")
    parser.add_argument("--camera", help="hardware: realsense, astra or orbbec")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="pointgrasp", description="Vision-only grasping for low-cost "
                     "robot arms with an RGB-D camera.")
    parser.add_argument("--version", action="version", version="pointgrasp 0.1.0")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    perceive = commands.add_parser(
        "perceive", help="find the table, objects, boxes and grasps in a dataset",
        description="Run the perception pipeline on every frame of DATASET (the project's "
                    "layout or a TUM RGB-D folder). Results are in the camera frame, metres.")
    perceive.add_argument("dataset", help="dataset folder")
    perceive.add_argument("--json", action="store_true", help="print one JSON document")
    perceive.add_argument("--overlay", metavar="DIR", help="write an overlay PNG per frame")
    _add_perception_options(perceive)
    perceive.set_defaults(handler=cmd_perceive)

    batch = commands.add_parser(
        "batch", help="perceive every frame of datasets into files, resumably, in parallel",
        description="Writes DIR/frames/ID.json per frame (the frame objects of perceive "
                    "--json), DIR/summary.csv and DIR/summary.parquet, and DIR/failures.jsonl. "
                    "A rerun skips the frames already done. Exit 0 when every frame "
                    "succeeded, 1 when some failed, 2 for bad arguments.")
    batch.add_argument("datasets", nargs="+", help="dataset folders")
    batch.add_argument("--out", required=True, metavar="DIR", help="output folder")
    batch.add_argument("--workers", type=_positive_int, default=None,
                       help="worker processes (default: all cores)")
    batch.add_argument("--executor", choices=("local", "ray"), default="local",
                       help="local processes (default) or Ray")
    batch.add_argument("--address", help="Ray cluster address (default: a local Ray)")
    batch.add_argument("--overlay", action="store_true", help="write DIR/overlays/ID.png")
    batch.add_argument("--json", action="store_true", help="print the run's counts as JSON")
    _add_perception_options(batch)
    batch.set_defaults(handler=cmd_batch)

    marker = commands.add_parser(
        "marker", help="measure ArUco markers with depth fusion in a dataset",
        description="ArUco pose (IPPE_SQUARE, two-fold ambiguity resolved by depth), depth "
                    "around the centre, and their fusion (paper 002, eqs 1-2). Positions "
                    "in the camera frame, metres.")
    marker.add_argument("dataset", help="dataset folder")
    marker.add_argument("--dictionary", default="DICT_4X4_50",
                        help="OpenCV ArUco dictionary (default DICT_4X4_50)")
    marker.add_argument("--size", type=_positive_float, default=0.04,
                        help="side of the black square in metres (default 0.04)")
    marker.add_argument("--id", type=int, default=None, help="only this marker id")
    marker.add_argument("--refine", choices=("subpix", "none", "contour", "apriltag"),
                        default="subpix", help="corner refinement (default subpix)")
    marker.add_argument("--overlay", metavar="DIR", help="write an overlay PNG per frame")
    marker.add_argument("--json", action="store_true", help="print one JSON document")
    marker.set_defaults(handler=cmd_marker)

    synth = commands.add_parser(
        "synth", help="generate a synthetic tabletop dataset with ground truth",
        description="Render random tables with boxes and cylinders through an Astra-like "
                    "depth model; writes the dataset layout plus truth.json.")
    synth.add_argument("out", help="dataset folder to write")
    synth.add_argument("--frames", type=_positive_int, default=4)
    synth.add_argument("--objects", type=_positive_int, default=4)
    synth.add_argument("--seed", type=_seed, default=0)
    synth.add_argument("--json", action="store_true")
    synth.set_defaults(handler=cmd_synth)

    record = commands.add_parser(
        "record", help="record RGB-D frames into a dataset folder",
        description="Record frames in the dataset layout, with the device's intrinsics and "
                    "depth scale. With --camera sim each frame is a new seeded scene of the "
                    "simulated rig, and DATASET/truth.json holds its ground truth (camera "
                    "frame, metres); --rig, --profile, --objects and --targets apply to it.")
    record.add_argument("--camera", default="sim",
                        metavar="sim|realsense|astra|orbbec|dataset:PATH",
                        help="camera to record from (default sim); a hardware camera needs "
                             "its extra: pip install '.[realsense]', '.[openni]' or "
                             "'.[orbbec]'")
    record.add_argument("--out", required=True, metavar="DATASET", help="dataset folder")
    record.add_argument("--frames", type=_positive_int, default=10)
    record.add_argument("--seed", type=_seed, default=0)
    record.add_argument("--rig", default="vicra",
                        help="simulated rig: vicra, dobot or a rig YAML file (default vicra)")
    record.add_argument("--profile", choices=("realistic", "ideal"), default="realistic",
                        help="simulated error sources (default realistic)")
    record.add_argument("--objects", type=_positive_int, default=3,
                        help="objects per simulated scene (default 3)")
    record.add_argument("--targets", type=int, default=1, choices=range(0, 6),
                        metavar="{0..5}", help="target markers on the table (default 1)")
    record.add_argument("--overwrite", action="store_true",
                        help="record into a folder that is not empty")
    hardware = record.add_argument_group("hardware cameras")
    hardware.add_argument("--device", help="serial number (or OpenNI2 URI) of the camera")
    hardware.add_argument("--playback", metavar="FILE",
                          help="replay a recording (.bag/.db3, .oni for astra)")
    hardware.add_argument("--width", type=_positive_int)
    hardware.add_argument("--height", type=_positive_int)
    hardware.add_argument("--fps", type=_positive_int)
    hardware.add_argument("--timeout", type=_positive_float, metavar="S",
                          help="seconds a frame may take")
    hardware.add_argument("--openni-lib", metavar="PATH",
                          help="astra: folder with Orbbec's libOpenNI2.so")
    hardware.add_argument("--registration", choices=("auto", "device", "software"),
                          help="astra: depth-to-colour registration")
    hardware.add_argument("--calibration", metavar="FILE",
                          help="astra: JSON calibration for software registration")
    hardware.add_argument("--align", choices=("software", "hardware"),
                          help="orbbec: alignment of depth to colour")
    record.add_argument("--json", action="store_true")
    record.set_defaults(handler=cmd_record)

    from pointgrasp.tasks.jog import add_jog_parser

    add_jog_parser(commands)

    calibrate = commands.add_parser(
        "calibrate", help="hand-eye calibration of a SCARA rig (the shoulder axis)",
        description="Move the arm, measure the marker and the supporting plane, fit the "
                    "shoulder axis in the camera frame and write a calibration file. An "
                    "existing file is kept while the supporting plane has not moved in the "
                    "camera's view; when it has (the camera was moved), it recalibrates.")
    _add_rig_options(calibrate, "sim, sim:dobot, sim:FILE.yaml (simulated; default sim), or "
                                "vicra, dobot, FILE.yaml (hardware: with --port and --camera)")
    calibrate.add_argument("--method", choices=("least_squares", "two_step", "three_point"),
                           default="least_squares",
                           help="SCARA: least_squares or two_step; Dobot: least_squares or "
                                "three_point (default least_squares)")
    calibrate.add_argument("--out", default="out/calibration.json", metavar="FILE")
    calibrate.add_argument("--force", action="store_true", help="recalibrate even if valid")
    calibrate.add_argument("--seed", type=_seed, default=0, help="simulated rig seed")
    calibrate.add_argument("--profile", choices=("realistic", "ideal"), default="realistic")
    calibrate.add_argument("--json", action="store_true")
    calibrate.set_defaults(handler=cmd_calibrate, drives_robot=True)

    run = commands.add_parser(
        "run", help="grasp every object on the table and place each on a target marker",
        description="Calibrate (or load a calibration that still holds), perceive the "
                    "objects, and for each: servo above its grasp point, turn the tool, "
                    "open, descend, close, lift, check by vision that it left the table "
                    "(one retry), carry it to a free target marker and release it. Writes "
                    "a run folder (frames, overlays, the calibration, log.txt, run.json). "
                    "Exit 0 when every object was placed, 1 when some were not or the robot "
                    "was stopped (the reason is printed), 2 for bad input.")
    _add_rig_options(run, "sim (the simulated VICRA, default), sim:FILE.yaml, or vicra, "
                          "FILE.yaml (hardware: with --port and --camera)")
    run.add_argument("--calibration", metavar="FILE",
                     help="use this calibration while it holds; calibrate and write it "
                          "otherwise (default: calibrate for this run only)")
    run.add_argument("--method", choices=("least_squares", "two_step"),
                     default="least_squares", help="calibration method (default least_squares)")
    run.add_argument("--out", metavar="DIR", help="run folder (default runs/DATE-TIME)")
    run.add_argument("--overwrite", action="store_true", help="replace a run folder")
    run.add_argument("--seed", type=_seed, default=0,
                     help="simulated rig and perception seed (default 0)")
    run.add_argument("--profile", choices=("realistic", "ideal"), default="realistic",
                     help="simulated error sources (default realistic)")
    run.add_argument("--objects", type=int, choices=range(1, 6), metavar="{1..5}",
                     help="objects on the simulated table (default 3)")
    run.add_argument("--targets", type=int, choices=range(0, 6), metavar="{0..5}",
                     help="target markers on the simulated table (default: one per object)")
    run.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    run.add_argument("--json", action="store_true",
                     help='print {"calibration", "picks", "stopped", "folder"}')
    run.set_defaults(handler=cmd_run, drives_robot=True)

    experiment = commands.add_parser(
        "experiment", help="experiments on the simulated rig",
        description="calibration: the hand-eye methods side by side (paper 002's two-step, "
                    "paper 001's three-point, the least-squares axis fit, OpenCV's solvers). "
                    "servo: paper 002's Table 1 and Figure 9 (5 calibrations x 15 targets, the "
                    "camera re-aimed between calibrations). grasp: paper 002's Table 2 (12 "
                    "sets of a calibration and 5 grasps). dobot: paper 001's Tables I-III "
                    "on the simulated Dobot (a 10x10 grid before and after the linear "
                    "correction, 30 servo targets).")
    experiment.add_argument("name", choices=("calibration", "servo", "grasp", "dobot"))
    experiment.add_argument("--trials", type=_positive_int, default=None,
                            help="trials (default: calibration 20, servo 75, grasp 60, "
                                 "dobot 30 servo targets)")
    experiment.add_argument("--plot", metavar="PNG",
                            help="servo, dobot: the cumulative error histogram (paper 002's "
                                 "Figure 9); grasp: the outcomes")
    experiment.add_argument("--out", metavar="DIR",
                            help="grasp: keep the run folders here (default: a temporary "
                                 "folder)")
    experiment.add_argument("--seed", type=_seed, default=0)
    experiment.add_argument("--json", action="store_true")
    experiment.set_defaults(handler=cmd_experiment, drives_robot=True)

    bench = commands.add_parser(
        "bench", help="time the pipeline against a plain Open3D pipeline",
        description="Per-frame median time of pointgrasp's pipeline and of the plain Open3D "
                    "pipeline (voxel 5 mm, segment_plane, estimate_normals, "
                    "detect_planar_patches, cluster_dbscan, get_oriented_bounding_box) "
                    "on the same frames, in one run.")
    bench.add_argument("datasets", nargs="*", help="dataset folders")
    bench.add_argument("--repeat", type=_positive_int, default=5,
                       help="runs per frame (passes over the frames with --batch)")
    bench.add_argument("--batch", action="store_true",
                       help="instead: batch frames per second at 1 and 2 workers")
    bench.add_argument("--sim", action="store_true",
                       help="time the simulated camera (10 x --repeat frames) instead")
    bench.add_argument("--rig", default="vicra", help="simulated rig for --sim (default vicra)")
    bench.add_argument("--marker", action="store_true",
                       help="time marker measurement on simulated frames instead")
    bench.add_argument("--json", action="store_true")
    _add_perception_options(bench)
    bench.set_defaults(handler=cmd_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if not getattr(args, "drives_robot", False):
            return args.handler(args)
        from pointgrasp.tasks.signals import stop_on_signals

        with stop_on_signals():
            return args.handler(args)
    except Interrupted as exc:
        print(f"pointgrasp: stopped by {exc.signal_name}", file=sys.stderr)
        return exc.exit_code
    except UsageError as exc:
        print(f"pointgrasp: error: {exc}", file=sys.stderr)
    except (DriverError, PointgraspError, CalibrationError, CalibrationFileError) as exc:
        print(f"pointgrasp: {exc}", file=sys.stderr)
    except BrokenPipeError:            # the reader (e.g. `head`) has gone: not our error
        sys.stderr.close()
        return EXIT_OK
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"pointgrasp: {where}{exc.strerror or exc}", file=sys.stderr)
    except KeyboardInterrupt:
        print("pointgrasp: interrupted", file=sys.stderr)
        return 130
    return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
