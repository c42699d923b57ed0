"""``pointgrasp record``: RGB-D frames from a camera (or the simulated rig) into a dataset."""

from __future__ import annotations

import argparse
from pathlib import Path

from pointgrasp.cli import options, output
from pointgrasp.errors import UsageError

NAME = "record"
HELP = "record RGB-D frames into a dataset folder"
DESCRIPTION = """Record frames in the dataset layout, with the device's intrinsics and
depth scale. With --camera sim each frame is a new seeded scene of the simulated rig, and
DATASET/truth.json holds its ground truth (camera frame, metres); --rig, --profile,
--objects and --targets apply to it."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``record``; :func:`run` runs it."""
    parser.add_argument("--camera", default="sim",
                        metavar="sim|realsense|astra|orbbec|dataset:PATH",
                        help="camera to record from (default sim); a hardware camera needs "
                             "its extra: pip install '.[realsense]', '.[openni]' or "
                             "'.[orbbec]'")
    parser.add_argument("--out", required=True, metavar="DATASET", help="dataset folder")
    parser.add_argument("--frames", type=options.positive_int, default=10)
    options.add_seed(parser)
    parser.add_argument("--rig", default="vicra",
                        help="simulated rig: vicra, dobot or a rig YAML file (default vicra)")
    options.add_profile(parser, "simulated error sources (default realistic)")
    parser.add_argument("--objects", type=options.positive_int, default=3,
                        help="objects per simulated scene (default 3)")
    parser.add_argument("--targets", type=int, default=1, choices=range(0, 6),
                        metavar="{0..5}", help="target markers on the table (default 1)")
    parser.add_argument("--overwrite", action="store_true",
                        help="record into a folder that is not empty")
    _add_hardware_options(parser.add_argument_group("hardware cameras"))
    options.add_json(parser)


def _add_hardware_options(hardware) -> None:
    """The hardware cameras' options, into the argument group ``hardware``."""
    hardware.add_argument("--device", help="serial number (or OpenNI2 URI) of the camera")
    hardware.add_argument("--playback", metavar="FILE",
                          help="replay a recording (.bag/.db3, .oni for astra)")
    hardware.add_argument("--width", type=options.positive_int)
    hardware.add_argument("--height", type=options.positive_int)
    hardware.add_argument("--fps", type=options.positive_int)
    hardware.add_argument("--timeout", type=options.positive_float, metavar="S",
                          help="seconds a frame may take")
    hardware.add_argument("--openni-lib", metavar="PATH",
                          help="astra: folder with Orbbec's libOpenNI2.so")
    hardware.add_argument("--registration", choices=("auto", "device", "software"),
                          help="astra: depth-to-colour registration")
    hardware.add_argument("--calibration", metavar="FILE",
                          help="astra: JSON calibration for software registration")
    hardware.add_argument("--align", choices=("software", "hardware"),
                          help="orbbec: alignment of depth to colour")


def run(args: argparse.Namespace) -> int:
    """Record ``--frames`` frames into ``--out`` (fewer where a recording ends early)."""
    out = Path(args.out)
    if out.exists() and any(out.iterdir()) and not args.overwrite:
        raise UsageError(f"{out} is not empty (pass --overwrite to record into it anyway)")
    if args.camera == "sim":
        return _record_sim(args, out)
    from drivers.cameras import open_camera
    from drivers.record import record

    name, _, path = args.camera.partition(":")
    camera_options = {"device": args.device, "playback": args.playback, "width": args.width,
                      "height": args.height, "fps": args.fps, "timeout_s": args.timeout,
                      "openni_lib": args.openni_lib, "registration": args.registration,
                      "calibration": args.calibration, "align": args.align}
    if name == "dataset":
        if not path:
            raise UsageError("--camera dataset:PATH needs the dataset folder")
        camera_options = {"path": path}
    with open_camera(name, **camera_options) as camera, \
            output.progress_bar(desc="record", total=args.frames) as bar:
        count = record(camera, out, args.frames, progress=bar.update)
    if args.json:
        output.print_json({"dataset": str(out), "camera": args.camera, "frames": count})
    else:
        ended = "" if count == args.frames else " (the recording ended early)"
        print(f"wrote {count} frames from {args.camera} to {out}{ended}")
    return options.EXIT_OK


def _record_sim(args: argparse.Namespace, out: Path) -> int:
    from drivers.rigs import load_rig
    from drivers.sim.record import record_sim

    rig = load_rig(args.rig)
    with output.progress_bar(desc="record", total=args.frames) as bar:
        truth = record_sim(out, rig, args.seed, args.frames, profile=args.profile,
                           objects=args.objects, targets=args.targets, progress=bar.update)
    if args.json:
        output.print_json({"dataset": str(out), "camera": "sim", "rig": rig.name,
                           "frames": len(truth["frames"]), "truth": str(out / "truth.json")})
    else:
        print(f"wrote {len(truth['frames'])} frames of the simulated {rig.name} rig to {out}")
    return options.EXIT_OK
