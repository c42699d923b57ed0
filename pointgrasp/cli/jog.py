"""``pointgrasp jog``: move one joint of a real arm and wait until the move is done."""

from __future__ import annotations

import argparse

from pointgrasp.cli import options, output
from pointgrasp.tasks.jog import GRIPPER, TOOL

# The rigs' stepper joints (the rig file says which it has), the tool servo and the gripper.
JOINTS = ("shoulder", "elbow", "z", "base", "rear_arm", "forearm", TOOL, GRIPPER)

NAME = "jog"
HELP = "move one joint of a real arm and wait until the move is done"
DESCRIPTION = """Connect to the arm's board (it resets), move one joint and wait until it
is done, print what was done, disconnect. Stepper joints move RELATIVE to where the
firmware believes they are (the rig's start pose after the reset): --by in degrees, or mm
for z. For the tool servo --by is the ABSOLUTE servo angle in degrees; for the gripper the
ABSOLUTE opening in mm. VICRA speaks Marlin G-code (X = shoulder deg, Y = elbow deg, Z =
vertical mm), the Dobot the open-dobot protocol."""
DRIVES_ROBOT = True


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``jog``; :func:`run` runs it."""
    parser.add_argument("--rig", required=True, metavar="vicra|dobot|FILE.yaml",
                        help="rig description: vicra, dobot or a rig YAML file")
    parser.add_argument("--port", required=True, help="serial port, e.g. /dev/ttyACM0")
    parser.add_argument("--joint", required=True, choices=JOINTS,
                        help="joint to move (the rig's steppers, tool or gripper)")
    parser.add_argument("--by", required=True, type=options.finite_float, metavar="VALUE",
                        help="steppers: relative move in degrees (mm for z); tool: absolute "
                             "servo angle in degrees; gripper: absolute opening in mm")
    parser.add_argument("--speed", type=options.speed_fraction, default=0.5,
                        help="fraction of the joint's configured speed, (0, 2] (default 0.5)")
    parser.add_argument("--baudrate", type=options.baudrate, default=None,
                        help="serial baud rate (default: 250000 for Marlin, 115200 for "
                             "open-dobot)")
    parser.add_argument("--timeout", type=options.finite_positive, default=None, metavar="S",
                        help="seconds a reply may take (default: the driver's)")
    options.add_json(parser, "print one JSON document")


def run(args: argparse.Namespace) -> int:
    """Jog, print what was done and where the firmware believes the joints are; raises as
    :func:`pointgrasp.tasks.jog.jog` does."""
    from pointgrasp.tasks.jog import jog

    done = jog(args.rig, args.port, args.joint, args.by, speed=args.speed,
               baudrate=args.baudrate, timeout_s=args.timeout)
    if args.json:
        output.print_json(done.to_dict())
    else:
        belief = ", ".join(f"{name} {value:.3f} {done.units[name]}"
                           for name, value in done.position.items())
        print(f"{done.rig} on {done.port}: {done.did}, done in {done.move_s:.2f} s "
              f"(connecting took {done.connect_s:.2f} s)")
        print(f"  the firmware now believes: {belief}")
    return options.EXIT_OK
