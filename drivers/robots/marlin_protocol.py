"""Marlin 2.x as the VICRA driver sees it: replies, numbered lines, the configuration.

Pure functions and constants, no port: :func:`classify_reply` and
:class:`MarlinReplyParser` read the board's lines, :func:`numbered_line` and
:func:`format_number` write the host's. How the driver uses them is told in
:mod:`drivers.robots.marlin_link` (the line protocol) and
:mod:`drivers.robots.marlin` (moves, servos, connection).

The Marlin configuration it expects
-----------------------------------
Marlin 2.1 on a RAMPS 1.4 (``MOTHERBOARD BOARD_RAMPS_14_EFB`` or a sibling),
without kinematics: a "Cartesian" machine whose axes are the joints
(:data:`AXIS_LETTERS`). ``pointgrasp marlin-config --rig vicra|FILE.yaml`` prints it,
derived from the rig file by :mod:`drivers.robots.marlin_config`: the firmware
bundle's settings file (the default), or with ``--format header`` the ``#define``
lines for ``Configuration.h`` / ``Configuration_adv.h``.

==========================================  =========================================
``Configuration.h`` / ``_adv.h``            value (VICRA, ``drivers/rigs/vicra.yaml``)
==========================================  =========================================
``BAUDRATE``                                250000 (the driver's default; any rate
                                            works if both sides agree)
axes                                        X = shoulder (deg), Y = elbow (deg),
                                            Z = vertical joint (mm); no E (``EXTRUDERS
                                            0``, ``TEMP_SENSOR_0 0``)
``DEFAULT_AXIS_STEPS_PER_UNIT``             ``{ 44.444, 44.444, 400 }``: the rig file's
                                            ``steps_per_unit`` (microsteps per deg, mm)
``DEFAULT_MAX_FEEDRATE``                    ``{ 180, 180, 120 }`` units/s: at least the
                                            rig's ``max_speed`` (60 deg/s, 40 mm/s) times
                                            the largest ``speed`` used (2 at most), so
                                            Marlin never slows the driver's ``F``
``DEFAULT_MAX_ACCELERATION``                what the arm tolerates; a move then takes
                                            somewhat longer than its nominal duration
                                            (``marlin-config``: ``max_speed`` in 0.2 s,
                                            ``{ 300, 300, 200 }``)
``MIN/MAX_SOFTWARE_ENDSTOPS``               on, ``X_MIN_POS -120 X_MAX_POS 120``,
                                            ``Y_MIN_POS -140 Y_MAX_POS 140``,
                                            ``Z_MIN_POS 0 Z_MAX_POS 550``: the rig
                                            file's ``limits``
``NO_MOTION_BEFORE_HOMING``                 off: the arm has no endstops and never
                                            homes (``G28`` is not used)
``DEFAULT_STEPPER_DEACTIVE_TIME``           any: the driver sends ``M84 S0``
``NUM_SERVOS 2``                            servo 0 = tool (joint 4) on D11, servo 1 =
                                            gripper on D6; ``M280 P1 S0`` closed,
                                            ``S180`` open to ``gripper.max_width_mm``,
                                            width linear in the angle
``EMERGENCY_PARSER``                        on, so ``M112`` acts while a command waits
``HOST_KEEPALIVE_FEATURE``                  on (the default, ``busy`` every 2 s)
``BLOCK_BUFFER_SIZE``, ``MAX_CMD_SIZE``     16, 96 (the defaults)
``INVERT_[XYZ]_DIR``                        so that positive X, Y turn the shoulder and
                                            elbow counter-clockwise seen from above and
                                            positive Z lifts, as in the rig file
==========================================  =========================================

Marlin never refuses a move for its soft endstops: it clamps, and only on axes
it considers homed. This arm never homes, so nothing stops a move past a limit
(measured on Marlin 2.1.2.1: after ``G92 X0``, ``G1 X300`` reached X 300 with
``X_MAX_POS 120``): the driver's own check before sending is the only guard.
``pointgrasp marlin-config`` prints this configuration from the rig file.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass

__all__ = [
    "AXIS_LETTERS", "COMMANDS_WITH_OUTPUT", "M114_RE", "MAX_REPLY_LINE", "MarlinReply",
    "MarlinReplyParser", "POSITION_REPORTERS", "ReplyKind", "SERVO_GRIPPER", "SERVO_MAX_DEG",
    "SERVO_TOOL",
    "classify_reply", "format_number", "gcode_checksum", "numbered_line",
]

AXIS_LETTERS = "XYZ"            # the joints in rig order: Marlin's axes
SERVO_TOOL, SERVO_GRIPPER = 0, 1
SERVO_MAX_DEG = 180             # a hobby servo's travel, M280's S range (deg)
MAX_REPLY_LINE = 1024           # longer lines (noise without newlines) are cut
COMMANDS_WITH_OUTPUT = ("M114", "M115")   # lines before their ok are their output
POSITION_REPORTERS = ("G92",)   # print M114's report before their ok (Marlin 2.1's G92 does)
M114_RE = re.compile(r"([XYZE]):\s*([-+]?\d+(?:\.\d*)?)")   # one axis of M114's report


# ----------------------------------------------------------------------------- replies

class ReplyKind(enum.Enum):
    """What a line from the board means to the host."""

    OK = "ok"                     # a line was taken (``MarlinReply.line``: its N, ADVANCED_OK)
    RESEND = "resend"             # send line ``MarlinReply.line`` again (after the ok)
    BUSY = "busy"                 # keepalive while a command runs (busy: processing)
    PAUSED = "paused"             # busy: paused for user / input: waits for a person
    LINE_ERROR = "line_error"     # checksum or sequence error; a Resend follows
    HALTED = "halted"             # killed (M112 or a fault) or stopped: no ok ever again
    ERROR = "error"               # any other Error:
    UNKNOWN_COMMAND = "unknown"   # the firmware does not know the command
    START = "start"               # the board (re)booted
    POSITION = "position"         # M114's report: X:.. Y:.. Z:.. E:.. Count X:.. Y:.. Z:..
    ECHO = "echo"                 # echo: (and //) lines: information, no answer
    GARBAGE = "garbage"           # bytes no Marlin prints (control or non-ASCII): noise
    INFO = "info"                 # anything else: command output (M115), or unexplained


_LINE_ERRORS = ("checksum mismatch", "line number is not last line number+1",
                "no checksum with line number", "no line number with checksum")


def _words(pattern: str) -> re.Pattern[str]:
    """A pattern matched at the start of a line, case-insensitive (the line is ASCII)."""
    return re.compile(pattern, re.IGNORECASE | re.ASCII)


# What each line means, first match wins; matched at the line's start, after the line was
# stripped. GARBAGE comes first, so the others only ever see printable ASCII and tabs.
_REPLY_PATTERNS: tuple[tuple[re.Pattern[str], ReplyKind], ...] = (
    (re.compile(r".*[^\t -~]", re.DOTALL), ReplyKind.GARBAGE),
    (_words(r"ok(?: |\Z)"), ReplyKind.OK),
    (_words(r"resend:|rs "), ReplyKind.RESEND),
    (_words(r"(?:echo:)?busy:.*paused for"), ReplyKind.PAUSED),
    (_words(r"(?:echo:)?busy:"), ReplyKind.BUSY),
    (_words(r"!!|error:printer halted|printer stopped due to errors|.*kill\(\) called"),
     ReplyKind.HALTED),
    (_words(r"error:\s*(?:" + "|".join(map(re.escape, _LINE_ERRORS)) + ")"),
     ReplyKind.LINE_ERROR),
    (_words(r"error:"), ReplyKind.ERROR),
    (_words(r"echo:unknown command"), ReplyKind.UNKNOWN_COMMAND),
    (_words(r"start\Z"), ReplyKind.START),
    (_words(r"echo:|//"), ReplyKind.ECHO),
    (re.compile(r"X:\s*-?\d.*\sCount\s+X:\s*(-?\d+)"), ReplyKind.POSITION),
)
_ADVANCED_OK_RE = re.compile(r"ok(?:\s+N(-?\d+))?\s+P(\d+)\s+B(\d+)\s*$", re.IGNORECASE)
_RESEND_RE = re.compile(r"(?:resend:|rs)\s*n?\s*(\d+)", re.IGNORECASE)


@dataclass(frozen=True)
class MarlinReply:
    """One line from the board, classified.

    Attributes
    ----------
    kind : ReplyKind
    text : str
        The line without its terminator, decoded as Latin-1 (any byte decodes).
    line : int or None
        For ``RESEND``: the line number to send again (None when unreadable). For an
        ADVANCED_OK ``OK`` (``ok N<line> P<planner> B<buffer>``): the line it answers,
        None when that line had no number.
    planner_free, buffer_free : int or None
        ADVANCED_OK's ``P`` (planner blocks free) and ``B`` (command slots free); None
        for a plain ``ok``.
    """

    kind: ReplyKind
    text: str
    line: int | None = None
    planner_free: int | None = None
    buffer_free: int | None = None

    @property
    def advanced(self) -> bool:
        """Whether this is an ``ok`` in ADVANCED_OK's shape (it carries P and B)."""
        return self.planner_free is not None


def classify_reply(text: str) -> MarlinReply:
    """Classify one line from a Marlin board (without its line terminator).

    The words are Marlin 2.1's (``language.h``, ``queue.cpp``, ``gcode.cpp``): ``ok``
    and ADVANCED_OK's ``ok N<n> P<p> B<b>``, ``Resend: <n>``, ``echo:busy: processing``
    / ``paused for user`` / ``paused for input``, ``Error:<line error>Last Line: <n>``,
    ``Error:Printer halted. kill() called!``, ``Printer stopped due to errors...``,
    ``echo:Unknown command: "<cmd>"``, ``start``, M114's ``... Count X:<steps> ...``.
    """
    line = text.strip()
    kind = next((kind for pattern, kind in _REPLY_PATTERNS if pattern.match(line)),
                ReplyKind.INFO)
    if kind is ReplyKind.OK:
        advanced = _ADVANCED_OK_RE.match(line)
        if advanced:
            number = advanced.group(1)
            return MarlinReply(kind, line, int(number) if number else None,
                               int(advanced.group(2)), int(advanced.group(3)))
    elif kind is ReplyKind.RESEND:
        match = _RESEND_RE.match(line)
        return MarlinReply(kind, line, int(match.group(1)) if match else None)
    return MarlinReply(kind, line)


class MarlinReplyParser:
    """Turns the board's bytes, in chunks of any size, into classified lines.

    Lines end at ``\\n`` or ``\\r``; empty lines are dropped; bytes decode as
    Latin-1, so no input can fail; a line is cut at :data:`MAX_REPLY_LINE`
    characters, so noise without newlines cannot grow the buffer.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[MarlinReply]:
        """The complete lines that ``data`` finishes, in order."""
        replies = []
        for byte in data:
            if byte in (0x0A, 0x0D):
                text = self._buffer.decode("latin-1").strip()
                self._buffer.clear()
                if text:
                    replies.append(classify_reply(text))
            elif len(self._buffer) < MAX_REPLY_LINE:
                self._buffer.append(byte)
        return replies


# ----------------------------------------------------------------------------- lines

def gcode_checksum(text: str) -> int:
    """Marlin's line checksum: the XOR of every byte before ``*`` (0..255)."""
    value = 0
    for byte in text.encode("latin-1"):
        value ^= byte
    return value


def numbered_line(number: int, command: str) -> bytes:
    """``N<number> <command>*<checksum>\\n``, as Marlin's host protocol wants it."""
    body = f"N{number} {command}"
    return f"{body}*{gcode_checksum(body)}\n".encode("latin-1")


def format_number(value: float, decimals: int = 4) -> str:
    """A G-code number: fixed point, no trailing zeros, no ``-0``."""
    text = f"{value:.{decimals}f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text
