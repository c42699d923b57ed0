"""The option grammar the commands share: the parser, number types and common options.

Only argparse and the standard library are imported here, so that ``pointgrasp --help``
and ``pointgrasp COMMAND --help`` stay fast; what an option turns into (a
:class:`~pointgrasp.perception.scene.PerceptionParams`) is imported when a command runs.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from pointgrasp.errors import UsageError

EXIT_OK, EXIT_INCOMPLETE, EXIT_BAD_INPUT = 0, 1, 2


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are a :class:`~pointgrasp.errors.UsageError`.

    :func:`pointgrasp.cli.main` prints it on one line and exits 2, instead of argparse's
    usage block.
    """

    def error(self, message: str):
        raise UsageError(message)


class Number:
    """An argparse type: the text as an ``int`` or ``float`` that passes some checks.

    Parameters
    ----------
    name : str
        What argparse calls the type in ``invalid NAME value: 'TEXT'`` when the text is
        not a number and ``unparsable`` is None.
    parse : callable
        ``int`` or ``float``; its ``ValueError`` means the text is not a number.
    checks : sequence of (callable, str)
        Each a test of the value and the message when it fails, formatted with ``text``
        (the argument as given) and ``value``.
    unparsable : str, optional
        The message, formatted with ``text``, for text that is not a number.
    """

    def __init__(self, name: str, parse: Callable[[str], float],
                 checks: tuple[tuple[Callable[[float], bool], str], ...],
                 unparsable: str | None = None) -> None:
        self.__name__ = name
        self.parse, self.checks, self.unparsable = parse, checks, unparsable

    def __call__(self, text: str) -> float:
        try:
            value = self.parse(text)
        except ValueError:
            if self.unparsable is None:
                raise                   # argparse says "invalid NAME value: 'TEXT'"
            raise argparse.ArgumentTypeError(self.unparsable.format(text=text)) from None
        for accepts, message in self.checks:
            if not accepts(value):
                raise argparse.ArgumentTypeError(message.format(text=text, value=value))
        return value


_FINITE = (math.isfinite, "must be a finite number, got {text}")
_NOT_A_NUMBER = "not a number: {text!r}"

positive_int = Number("_positive_int", int, ((lambda v: v >= 1,
                                              "must be at least 1, got {value}"),))
seed = Number("_seed", int, ((lambda v: v >= 0, "must not be negative, got {value}"),))
positive_float = Number("_positive_float", float, (
    (lambda v: math.isfinite(v) and v > 0, "must be a positive number, got {text}"),))
# The jog command's, which name the text that is not a number.
finite_float = Number("_finite_float", float, (_FINITE,), _NOT_A_NUMBER)
finite_positive = Number("_positive", float, (_FINITE, (lambda v: v > 0,
                                                        "must be positive, got {text}")),
                         _NOT_A_NUMBER)
speed_fraction = Number("_speed", float, (_FINITE, (lambda v: 0 < v <= 2,
                                                    "must be in (0, 2], got {text}")),
                        _NOT_A_NUMBER)
baudrate = Number("_baudrate", int, ((lambda v: v > 0, "must be positive, got {text}"),),
                  "not a whole number: {text!r}")


def add_json(parser: argparse.ArgumentParser, help: str | None = None) -> None:
    """``--json``: print JSON instead of text."""
    parser.add_argument("--json", action="store_true", help=help)


def add_seed(parser: argparse.ArgumentParser, help: str | None = None) -> None:
    """``--seed``: a non-negative integer, default 0."""
    parser.add_argument("--seed", type=seed, default=0, help=help)


def add_profile(parser: argparse.ArgumentParser, help: str | None = None) -> None:
    """``--profile``: the simulated rig's error sources, realistic (default) or ideal."""
    parser.add_argument("--profile", choices=("realistic", "ideal"), default="realistic",
                        help=help)


def add_rig_options(parser: argparse.ArgumentParser, rig_help: str) -> None:
    """``--rig`` (default sim) and the hardware rig's ``--port``, ``--baudrate``, ``--camera``."""
    parser.add_argument("--rig", default="sim", help=rig_help)
    parser.add_argument("--port", help="hardware: the arm's serial port")
    parser.add_argument("--baudrate", type=positive_int, help="hardware: baud rate")
    parser.add_argument("--camera", help="hardware: realsense, astra or orbbec")
    parser.add_argument("--firmware", choices=("marlin", "open-dobot"),
                        help="simulated rig: the real firmware on a simulated board under the "
                             "driver (VICRA: marlin, Dobot: open-dobot; needs the firmware "
                             "bundle)")


MARKER_DEFAULTS = {"dictionary": "DICT_4X4_50", "size": 0.04, "refine": "edges"}
REFINE_CHOICES = ("edges", "subpix", "none", "contour", "apriltag")


def add_marker_options(parser, with_defaults: bool = True) -> None:
    """``--dictionary``, ``--size`` and ``--refine`` of the marker detector (``parser`` or an
    argument group), with :data:`MARKER_DEFAULTS`, or None when ``with_defaults`` is false
    (so that a command can tell whether one was given)."""
    default = MARKER_DEFAULTS if with_defaults else dict.fromkeys(MARKER_DEFAULTS)
    parser.add_argument("--dictionary", default=default["dictionary"],
                        help=f"OpenCV ArUco dictionary (default {MARKER_DEFAULTS['dictionary']})")
    parser.add_argument("--size", type=positive_float, default=default["size"],
                        help=f"side of the black square in metres (default "
                             f"{MARKER_DEFAULTS['size']})")
    parser.add_argument("--refine", choices=REFINE_CHOICES, default=default["refine"],
                        help="corner refinement (default edges: fits the black square's "
                             "edges with their own blur and levels; the others are OpenCV's)")


def add_perception_options(parser: argparse.ArgumentParser) -> None:
    """The options :func:`perception_params` reads, and the RANSAC ``--seed``."""
    parser.add_argument("--seed", type=seed, default=0, help="RANSAC seed (default 0)")
    parser.add_argument("--stride", type=positive_int, default=2,
                        help="pixel step of the point grid (default 2)")
    parser.add_argument("--z-min", type=positive_float, default=0.3,
                        help="near limit, m (0.3)")
    parser.add_argument("--z-max", type=positive_float, default=2.0,
                        help="far limit, m (2.0)")
    parser.add_argument("--gripper-width", type=positive_float, default=0.15,
                        help="largest gripper opening, m (0.15)")


def perception_params(args: argparse.Namespace):
    """The :class:`~pointgrasp.perception.scene.PerceptionParams` of the parsed options.

    Raises
    ------
    pointgrasp.errors.ParameterError
        When the options contradict each other (e.g. ``--z-min`` beyond ``--z-max``).
    """
    from dataclasses import replace

    from pointgrasp.perception.scene import PerceptionParams

    params = PerceptionParams(stride=args.stride, z_range=(args.z_min, args.z_max))
    params = replace(params, grasp=replace(params.grasp, max_width=args.gripper_width))
    params.validate()
    return params
