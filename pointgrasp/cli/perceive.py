"""``pointgrasp perceive``: the table, the objects, their boxes and grasps in a dataset."""

from __future__ import annotations

import argparse
from pathlib import Path

from pointgrasp.cli import options, output

NAME = "perceive"
HELP = "find the table, objects, boxes and grasps in a dataset"
DESCRIPTION = """Run the perception pipeline on every frame of DATASET (the project's
layout or a TUM RGB-D folder). Results are in the camera frame, metres."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``perceive``; :func:`run` runs it."""
    parser.add_argument("dataset", help="dataset folder")
    options.add_json(parser, "print one JSON document")
    parser.add_argument("--overlay", metavar="DIR", help="write an overlay PNG per frame")
    parser.add_argument("--calibration", metavar="FILE",
                        help="a calibration file (pointgrasp calibrate or calibrate-camera): "
                             "take out the depth bend and scale it measured, use its "
                             "intrinsics and distortion when it holds a lens")
    options.add_perception_options(parser)


def run(args: argparse.Namespace) -> int:
    """Perceive every frame; exit 2 when some frame was skipped (the others are printed)."""
    from drivers.dataset import DatasetCamera
    from drivers.errors import DriverError
    from pointgrasp.errors import PointgraspError
    from pointgrasp.perception.overlay import write_overlay
    from pointgrasp.perception.scene import perceive
    from pointgrasp.tasks.camera_correction import load_correction

    params = options.perception_params(args)
    camera = DatasetCamera(args.dataset)
    correction = load_correction(args.calibration, camera.intrinsics)
    if args.overlay:
        Path(args.overlay).mkdir(parents=True, exist_ok=True)    # fail before any work
    frames, failures = [], 0
    for frame_id in output.progress_bar(camera.ids, desc="perceive"):
        try:
            frame = correction.apply(camera.load(frame_id))
            scene = perceive(frame, params, seed=args.seed)
        except (DriverError, PointgraspError) as exc:
            failures += 1
            output.print_skipped(frame_id, exc)
            continue
        if args.overlay:
            write_overlay(Path(args.overlay) / f"{frame_id}.png", frame, scene)
        if args.json:
            frames.append(scene.to_dict())
        else:
            print(format_scene(scene))
    if args.json:
        output.print_json({"frames": frames})
    return options.EXIT_BAD_INPUT if failures else options.EXIT_OK


def format_scene(scene) -> str:
    """One line for the frame's plane, then one per object (camera frame, m and mm)."""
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
