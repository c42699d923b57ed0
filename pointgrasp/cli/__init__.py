"""The ``pointgrasp`` command.

Every sub-command exits 0 on success and 2 on bad input, with a one-line
reason on stderr and never a traceback for a user's mistake; ``batch`` exits 1
when some frames failed (or the run stopped early) and the others are done.

Each sub-command is a module here with ``NAME``, ``HELP``, ``DESCRIPTION`` (and
``DRIVES_ROBOT`` where it moves an arm: SIGINT and SIGTERM then stop the arm first),
``add_arguments(parser)`` and ``run(args)``; :mod:`pointgrasp.cli.options` holds the
option grammar they share. A module imports
what its command needs (Open3D, MuJoCo, OpenCV, the tasks and apps) only when the
command runs, so that ``pointgrasp --help`` and ``pointgrasp COMMAND --help`` are fast.
"""

from __future__ import annotations

import argparse
import sys

from pointgrasp.cli import (
    batch,
    bench,
    board,
    calibrate,
    calibrate_camera,
    experiment,
    jog,
    marker,
    marlin_config,
    perceive,
    record,
    run,
    synth,
)
from pointgrasp.cli.options import EXIT_BAD_INPUT, EXIT_OK, Parser
from pointgrasp.errors import Interrupted, PointgraspError, UsageError

# In the order ``pointgrasp --help`` lists them.
COMMANDS = (perceive, batch, marker, synth, record, jog, marlin_config, calibrate,
            calibrate_camera, board, run, experiment, bench)


def build_parser() -> argparse.ArgumentParser:
    """The ``pointgrasp`` parser; a parsed command's ``handler(args)`` runs it."""
    parser = Parser(prog="pointgrasp", description="Vision-only grasping for low-cost "
                    "robot arms with an RGB-D camera.")
    parser.add_argument("--version", action="version", version="pointgrasp 0.1.0")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for command in COMMANDS:
        sub = commands.add_parser(command.NAME, help=command.HELP,
                                  description=command.DESCRIPTION)
        command.add_arguments(sub)
        sub.set_defaults(handler=command.run,
                         drives_robot=getattr(command, "DRIVES_ROBOT", False))
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``pointgrasp`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit status.

    A user's mistake (:class:`~pointgrasp.errors.UsageError`, a bad file, a driver's
    fault) is one line on stderr and exit 2; SIGINT and SIGTERM stop a command that
    drives a robot with 130 and 1.
    """
    try:
        return _run(build_parser().parse_args(argv))
    except Interrupted as exc:
        print(f"pointgrasp: stopped by {exc.signal_name}", file=sys.stderr)
        return exc.exit_code
    except UsageError as exc:
        print(f"pointgrasp: error: {exc}", file=sys.stderr)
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


def _run(args: argparse.Namespace) -> int:
    """Run the parsed command; the errors of bad input or a fault are one line and exit 2.

    The drivers' and calibration's errors are imported here, once a command runs: not
    for ``--help``.
    """
    from calibration.scara import CalibrationError
    from calibration.store import CalibrationFileError
    from drivers.errors import DriverError

    try:
        if not getattr(args, "drives_robot", False):
            return args.handler(args)
        from pointgrasp.tasks.signals import stop_on_signals

        with stop_on_signals():
            return args.handler(args)
    except UsageError:
        raise                          # main says "error:" for it
    except (DriverError, PointgraspError, CalibrationError, CalibrationFileError) as exc:
        print(f"pointgrasp: {exc}", file=sys.stderr)
    return EXIT_BAD_INPUT
