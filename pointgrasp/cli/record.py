"""``pointgrasp record``: RGB-D frames from a camera (or the simulated rig) into a dataset."""

from __future__ import annotations

import argparse
from pathlib import Path

from pointgrasp.cli import options, output
from pointgrasp.errors import UsageError

NAME = "record"
HELP = "record RGB-D frames into a dataset folder"
DESCRIPTION = """Record frames in the dataset layout, with the device's intrinsics and
depth scale. With --camera sim each frame is a new scene of the simulated rig that --seed
draws (the camera and table that calibrate --rig sim and run --rig sim with that seed
have; each frame's scene and noise its own), and DATASET/truth.json holds its ground
truth (camera frame, metres; "camera" the true intrinsics and distortion, "errors"
every error drawn); --rig, --profile, --objects and --targets apply to it. With --board
COLSxROWS it records a ChArUco board held in front of that camera at varied poses
instead (truth.json: the board and each frame's T_cam_board), for calibrate-camera."""
BOARD_DEFAULTS = (0.035, 0.026, "DICT_6X6_250")     # a 5x7 board of these fits on A4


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
    _add_board_options(parser.add_argument_group("simulated calibration board"))
    _add_hardware_options(parser.add_argument_group("hardware cameras"))
    options.add_json(parser)


def _add_board_options(board) -> None:
    """The options of ``--board``, into the argument group ``board``."""
    square, marker, dictionary = BOARD_DEFAULTS
    board.add_argument("--board", metavar="COLSxROWS",
                       help="--camera sim: record a ChArUco board of these squares at "
                            "varied poses instead of the rig's scenes")
    board.add_argument("--square", type=options.positive_float, default=square, metavar="M",
                       help=f"side of a square, m (default {square})")
    board.add_argument("--marker", type=options.positive_float, default=marker, metavar="M",
                       help=f"side of a marker, m (default {marker})")
    board.add_argument("--dictionary", default=dictionary, metavar="NAME",
                       help=f"OpenCV ArUco dictionary (default {dictionary})")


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
        return _record_board(args, out) if args.board else _record_sim(args, out)
    if args.board:
        raise UsageError("--board records the simulated camera: use it with --camera sim")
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


def _record_board(args: argparse.Namespace, out: Path) -> int:
    from calibration.lens import BoardSpec, BoardSpecError, parse_grid
    from drivers.rigs import load_rig
    from drivers.sim.board import CharucoSpec, record_board

    try:
        cols, rows = parse_grid(args.board)
        BoardSpec(cols, rows, args.square, args.marker, args.dictionary)
    except BoardSpecError as exc:
        raise UsageError(f"--board {args.board}: {exc}") from None
    spec = CharucoSpec(cols, rows, args.square, args.marker, args.dictionary)
    rig = load_rig(args.rig)
    with output.progress_bar(desc="record", total=args.frames) as bar:
        truth = record_board(out, rig, args.seed, args.frames, spec, profile=args.profile,
                             progress=bar.update)
    if args.json:
        output.print_json({"dataset": str(out), "camera": "sim", "rig": rig.name,
                           "board": args.board, "frames": len(truth["frames"]),
                           "truth": str(out / "truth.json")})
    else:
        print(f"wrote {len(truth['frames'])} views of a {cols}x{rows} ChArUco board seen by "
              f"the simulated {rig.name} camera to {out}")
    return options.EXIT_OK
