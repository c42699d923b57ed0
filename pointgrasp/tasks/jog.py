"""``pointgrasp jog``: move one joint of a real arm and wait until it is done.

What a user runs first to check the wiring: it connects (the board resets),
moves one joint relative to where the firmware believes it is (degrees, or mm
for a linear joint), sets the tool servo or the gripper to an absolute value,
prints what it did, and disconnects. VICRA (``kind: scara``) goes through
:class:`drivers.robots.marlin.MarlinRobot`, the Dobot through
:class:`drivers.robots.dobot.DobotRobot`.

Wire it into the CLI with ``add_jog_parser(subparsers)``; the parser's handler
is :func:`cmd_jog`.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

TOOL, GRIPPER = "tool", "gripper"
STEPPER_JOINTS = ("shoulder", "elbow", "z", "base", "rear_arm", "forearm")


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text}")
    return value


def _speed(text: str) -> float:
    value = _finite_float(text)
    if not 0 < value <= 2:
        raise argparse.ArgumentTypeError(f"must be in (0, 2], got {text}")
    return value


def _positive(text: str) -> float:
    value = _finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def _baudrate(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {text}")
    return value


def add_jog_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``jog`` sub-command to ``subparsers`` (from ``add_subparsers()``).

    Returns
    -------
    argparse.ArgumentParser
        The sub-command's parser; its ``handler`` default is :func:`cmd_jog`.
    """
    jog = subparsers.add_parser(
        "jog", help="move one joint of a real arm and wait until the move is done",
        description="Connect to the arm's board (it resets), move one joint and wait until "
                    "it is done, print what was done, disconnect. Stepper joints move "
                    "RELATIVE to where the firmware believes they are (the rig's start pose "
                    "after the reset): --by in degrees, or mm for z. For the tool servo "
                    "--by is the ABSOLUTE servo angle in degrees; for the gripper the "
                    "ABSOLUTE opening in mm. VICRA speaks Marlin G-code (X = shoulder deg, "
                    "Y = elbow deg, Z = vertical mm), the Dobot the open-dobot protocol.")
    jog.add_argument("--rig", required=True, metavar="vicra|dobot|FILE.yaml",
                     help="rig description: vicra, dobot or a rig YAML file")
    jog.add_argument("--port", required=True, help="serial port, e.g. /dev/ttyACM0")
    jog.add_argument("--joint", required=True, choices=(*STEPPER_JOINTS, TOOL, GRIPPER),
                     help="joint to move (the rig's steppers, tool or gripper)")
    jog.add_argument("--by", required=True, type=_finite_float, metavar="VALUE",
                     help="steppers: relative move in degrees (mm for z); tool: absolute "
                          "servo angle in degrees; gripper: absolute opening in mm")
    jog.add_argument("--speed", type=_speed, default=0.5,
                     help="fraction of the joint's configured speed, (0, 2] (default 0.5)")
    jog.add_argument("--baudrate", type=_baudrate, default=None,
                     help="serial baud rate (default: 250000 for Marlin, 115200 for "
                          "open-dobot)")
    jog.add_argument("--timeout", type=_positive, default=None, metavar="S",
                     help="seconds a reply may take (default: the driver's)")
    jog.add_argument("--json", action="store_true", help="print one JSON document")
    jog.set_defaults(handler=cmd_jog, drives_robot=True)
    return jog


def _robot_class(kind: str):
    if kind == "scara":
        from drivers.robots.marlin import DEFAULT_BAUDRATE, MarlinRobot

        return MarlinRobot, DEFAULT_BAUDRATE
    from drivers.robots.dobot import DEFAULT_BAUDRATE, DobotRobot

    return DobotRobot, DEFAULT_BAUDRATE


def cmd_jog(args) -> int:
    """Run ``pointgrasp jog``; returns the exit status (0).

    Raises
    ------
    pointgrasp.errors.UsageError
        When the joint is not one of the rig's.
    drivers.errors.DriverError
        When the rig file is bad, the move is refused (limits) or the link fails.
    """
    from drivers.rigs.spec import load_rig
    from pointgrasp.errors import UsageError

    rig = load_rig(args.rig)
    steppers = [j.name for j in rig.joints]
    if args.joint not in (*steppers, TOOL, GRIPPER):
        raise UsageError(f"rig {rig.name} has no joint {args.joint!r}; it has "
                         f"{', '.join(steppers)}, {TOOL} and {GRIPPER}")
    robot_class, default_baudrate = _robot_class(rig.kind)
    baudrate = args.baudrate or default_baudrate
    options = {} if args.timeout is None else {"timeout_s": args.timeout}
    scale = {j.name: (math.degrees(1.0) if j.unit == "rad" else 1000.0) for j in rig.joints}
    units = {j.name: ("deg" if j.unit == "rad" else "mm") for j in rig.joints}
    started = time.monotonic()
    with robot_class(rig, args.port, baudrate, **options) as robot:
        connected = time.monotonic()
        if args.joint == TOOL:
            robot.rotate_tool(math.radians(args.by))
            unit, relative, did = "deg", False, f"tool servo turned to {args.by:g} deg"
        elif args.joint == GRIPPER:
            robot.set_gripper(args.by / 1000.0)
            unit, relative, did = "mm", False, f"gripper opened to {args.by:g} mm"
        else:
            robot.move_joints({args.joint: args.by / scale[args.joint]}, speed=args.speed)
            unit, relative = units[args.joint], True
            did = f"{args.joint} moved by {args.by:+g} {unit} at speed {args.speed:g}"
        done = time.monotonic()
        position = {name: value * scale[name]
                    for name, value in robot.logical_position().items()}
    if args.json:
        json.dump({"rig": rig.name, "port": args.port, "baudrate": baudrate,
                   "joint": args.joint, "value": args.by, "unit": unit, "relative": relative,
                   "speed": args.speed, "connect_s": round(connected - started, 3),
                   "move_s": round(done - connected, 3), "position": position,
                   "units": units}, sys.stdout)
        sys.stdout.write("\n")
    else:
        belief = ", ".join(f"{name} {value:.3f} {units[name]}" for name, value in position.items())
        print(f"{rig.name} on {args.port}: {did}, done in {done - connected:.2f} s "
              f"(connecting took {connected - started:.2f} s)")
        print(f"  the firmware now believes: {belief}")
    return 0
