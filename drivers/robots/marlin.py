"""VICRA on an Arduino Mega 2560 with RAMPS 1.4, running Marlin 2.x in joint space.

:class:`MarlinRobot` is the :class:`~drivers.robots.base.Robot` over G-code on a serial
port (pyserial). It opens the port and waits out the board's reset (an Arduino
reboots when the port opens), drops the banner, resets the line numbers with
``M110``, checks ``M115`` for Marlin, sends ``M84 S0`` so the motors keep
holding, declares the connection pose with ``G92`` and switches to relative
moves with ``G91``. It then reads ``M114``'s ``Count`` as the starting point of
the step check.

The host protocol it speaks
---------------------------
- Lines: every command goes out as ``N<n> <command>*<xor>``, once the line before
  it was answered, so one line is outstanding at a time (``stop()``'s ``M410`` and
  ``M112`` excepted: unnumbered, for the emergency parser).
- Replies are tied to lines: each ``ok`` answers the oldest outstanding line. The
  first ``ok`` (``M110``'s) tells whether the board has ADVANCED_OK: if it reads
  ``ok N<n> P<planner> B<buffer>``, every ``ok`` must have that shape and its ``N``
  must be the outstanding line's; a board that changes shape, an ``N`` of another
  line, or an ``ok`` with no line outstanding is an
  :class:`~drivers.robots.serial_link.UnexplainedReplyError` (without ADVANCED_OK a stray
  ``ok`` shows as replies out of step: an ``M114`` answered without its report).
- Before a line goes out, whatever came unasked must be ``echo:`` or busy. Lines
  before an ``ok`` are output only for ``M114`` and ``M115``; for any other command
  they, and bytes no Marlin prints (control or non-ASCII: line noise), are
  unexplained.
- ``Resend: <n>`` (or ``rs <n>``) after a line error (``Error:checksum mismatch``,
  ...): the bare ``ok`` that follows is not an acknowledgement, and the line is sent
  again, at most ``max_resends`` times
  (:class:`~drivers.robots.serial_link.RobotProtocolError` beyond). A request for a line
  other than the outstanding one means the board reset: a RobotProtocolError.
- ``echo:busy: processing``: counted and ignored; it does not extend the wait. Every
  line must be answered within ``timeout_s`` plus twice the time its work should take
  (the move's duration for the ``M400`` after a move), else
  :class:`~drivers.robots.serial_link.RobotTimeoutError`. ``busy: paused for user`` /
  ``input`` (the board waits for a person): a
  :class:`~drivers.robots.serial_link.FirmwareError`.
- The step check: after each move's ``M400`` the driver sends ``M114`` and requires
  ``Count`` (machine steps) to equal ``round(native x steps per unit)``, Marlin's
  own rounding of the native position (``G92`` shifts only the logical one), one
  step either way allowed only within 1e-3 of a half step. A mismatch (a move lost or
  cut short) is a :class:`~drivers.robots.serial_link.StepCountError`; a move is believed
  only once its count checks out.
- ``Error:Move out of range: ...`` (the fake firmware's soft-endstop refusal):
  :class:`~drivers.robots.serial_link.FirmwareLimitError`, a
  :class:`~drivers.robots.base.JointLimitError`; nothing moved and the driver goes on.
- ``Error:Printer halted. kill() called!`` (``!!``, ``Printer stopped due to
  errors``): :class:`~drivers.robots.serial_link.FirmwareHaltedError`. ``start``
  mid-session (the board rebooted, its position is lost):
  :class:`~drivers.robots.serial_link.FirmwareRestartError`. Any other ``Error:`` or
  ``echo:Unknown command``: a FirmwareError. A failed read or write:
  :class:`~drivers.robots.serial_link.RobotLinkError`.
- Every error above but FirmwareLimitError is a fault: the driver sends ``M112``
  (acted on at once by Marlin's emergency parser), raises the typed
  :class:`~drivers.robots.serial_link.RobotError` naming the port and the last command,
  and then refuses every call (``RobotFaultedError``) until a new one connects.
- ``stop()`` (any thread) sends ``M410`` (quick stop: planned moves dropped) and waits
  for its ``ok`` until :data:`STOP_ANSWER_S` after the call; without one (a silent,
  halted or rebooted board, a port that takes no bytes) it sends ``M112`` within
  :data:`STOP_WRITE_S` more. Both go out on a line of their own (``\\nM410\\n``), so
  Marlin's emergency parser, which reads byte by byte and starts again at each
  newline, sees them even after a line cut off mid-write. ``stop()`` returns within
  :data:`STOP_BOUND_S` whatever the port does: no write waits for the port to drain
  (``tcdrain`` has no timeout), each waits only until its deadline. No numbered line
  goes out once a stop was asked for; an ``ok`` while ``M410`` is the oldest line
  unanswered is ``M410``'s. A move under way raises
  :class:`~drivers.robots.serial_link.RobotStoppedError`; the driver is then stopped like
  after a fault. ``stop()`` itself never raises.
- Writes: every line must be taken by the port within :data:`WRITE_TIMEOUT_S`
  (else a :class:`~drivers.robots.serial_link.RobotLinkError`).

Moves: ``move_joints`` checks every target against the rig's soft limits
before sending anything, then sends one ``G1`` (relative, ``G91``) with ``F``
chosen so the slowest joint takes ``|delta| / (speed x max_speed)`` and no
joint goes faster than ``speed x max_speed``, then ``M400`` as the barrier: it
returns once the move is done. ``set_gripper`` and ``rotate_tool`` send
``M280`` and wait ``servo_wait_s`` for the servo to travel (Marlin acts on
``M280`` at once and does not report when the servo is there).

The Marlin configuration it expects
-----------------------------------
Marlin 2.1 on a RAMPS 1.4 (``MOTHERBOARD BOARD_RAMPS_14_EFB`` or a sibling),
without kinematics: a "Cartesian" machine whose axes are the joints.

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

Marlin's own soft endstops clamp rather than refuse, and may apply only to
axes it considers homed; this arm never homes, so the driver's own check
before sending is the guard that counts. (The simulated board,
:class:`drivers.sim.firmware.FakeMarlin`, refuses such moves with an error.)

Power the arm up in its start pose (the rig's ``start``: VICRA shoulder 0 deg,
elbow 90 deg, z 250 mm) or pass ``position=`` for where it is. The driver
declares that pose with ``G92`` on connection; vision re-zeroes it later with
:meth:`MarlinRobot.set_position`.
"""

from __future__ import annotations

import enum
import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

from drivers.robots.serial_link import (
    FirmwareError,
    FirmwareHaltedError,
    FirmwareLimitError,
    FirmwareRestartError,
    RobotError,
    RobotLimitError,
    RobotLinkError,
    RobotProtocolError,
    RobotStoppedError,
    RobotTimeoutError,
    SerialArm,
    StepCountError,
    UnexplainedReplyError,
    outside,
    send_whole,
)

if TYPE_CHECKING:
    from drivers.rigs.spec import RigSpec

__all__ = [
    "MarlinReply", "MarlinReplyParser", "MarlinRobot", "MarlinStats", "ReplyKind",
    "classify_reply", "format_number", "gcode_checksum", "numbered_line",
]

_log = logging.getLogger(__name__)

DEFAULT_BAUDRATE = 250000
AXIS_LETTERS = "XYZ"
SERVO_TOOL, SERVO_GRIPPER = 0, 1
SERVO_MAX_DEG = 180             # a hobby servo's travel, M280's S range (deg)
MAX_REPLY_LINE = 1024           # longer lines (noise without newlines) are cut
READ_POLL_S = 0.05             # pyserial read timeout: how often deadlines are checked

_LINE_ERRORS = ("checksum mismatch", "line number is not last line number+1",
                "no checksum with line number", "no line number with checksum")
_RESEND_RE = re.compile(r"(?:resend:|rs)\s*n?\s*(\d+)", re.IGNORECASE)
_M114_RE = re.compile(r"([XYZE]):\s*([-+]?\d+(?:\.\d*)?)")
_COMMANDS_WITH_OUTPUT = ("M114", "M115")   # lines before their ok are their output
STOP_ANSWER_S = 0.5             # how long stop() waits for M410's ok before M112
STOP_WRITE_S = 0.1              # how long M112 may take to go out after that
STOP_BOUND_S = STOP_ANSWER_S + READ_POLL_S + STOP_WRITE_S   # stop() returns by then
WRITE_TIMEOUT_S = 1.0           # a line the port does not take by then: the link failed


# ----------------------------------------------------------------------------- replies

class ReplyKind(enum.Enum):
    """What a line from the board means to the host."""

    OK = "ok"                     # a line was taken (``MarlinReply.line``: its N, ADVANCED_OK)
    RESEND = "resend"             # send line ``MarlinReply.line`` again (after the ok)
    BUSY = "busy"                 # keepalive while a command runs (busy: processing)
    PAUSED = "paused"             # busy: paused for user / input: waits for a person
    LINE_ERROR = "line_error"     # checksum or sequence error; a Resend follows
    LIMIT = "limit"               # a move refused at the soft endstops
    HALTED = "halted"             # killed (M112 or a fault) or stopped: no ok ever again
    ERROR = "error"               # any other Error:
    UNKNOWN_COMMAND = "unknown"   # the firmware does not know the command
    START = "start"               # the board (re)booted
    POSITION = "position"         # M114's report: X:.. Y:.. Z:.. E:.. Count X:.. Y:.. Z:..
    ECHO = "echo"                 # echo: (and //) lines: information, no answer
    GARBAGE = "garbage"           # bytes no Marlin prints (control or non-ASCII): noise
    INFO = "info"                 # anything else: command output (M115), or unexplained


_ADVANCED_OK_RE = re.compile(r"ok(?:\s+N(-?\d+))?\s+P(\d+)\s+B(\d+)\s*$", re.IGNORECASE)
_POSITION_RE = re.compile(r"X:\s*-?\d.*\sCount\s+X:\s*(-?\d+)")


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
    lower = line.lower()
    if any(not " " <= c <= "~" for c in line.replace("\t", " ")):
        return MarlinReply(ReplyKind.GARBAGE, line)
    if lower == "ok" or lower.startswith("ok "):
        advanced = _ADVANCED_OK_RE.match(line)
        if advanced:
            number = advanced.group(1)
            return MarlinReply(ReplyKind.OK, line, int(number) if number else None,
                               int(advanced.group(2)), int(advanced.group(3)))
        return MarlinReply(ReplyKind.OK, line)
    if lower.startswith(("resend:", "rs ")):
        match = _RESEND_RE.match(lower)
        return MarlinReply(ReplyKind.RESEND, line, int(match.group(1)) if match else None)
    if lower.startswith(("echo:busy:", "busy:")):
        waits_for_person = "paused for" in lower
        return MarlinReply(ReplyKind.PAUSED if waits_for_person else ReplyKind.BUSY, line)
    if lower.startswith("!!") or "kill() called" in lower or lower.startswith(
            ("error:printer halted", "printer stopped due to errors")):
        return MarlinReply(ReplyKind.HALTED, line)
    if lower.startswith("error:"):
        message = lower[len("error:"):].strip()
        if message.startswith(_LINE_ERRORS):
            return MarlinReply(ReplyKind.LINE_ERROR, line)
        if message.startswith("move out of range"):
            return MarlinReply(ReplyKind.LIMIT, line)
        return MarlinReply(ReplyKind.ERROR, line)
    if lower.startswith("echo:unknown command"):
        return MarlinReply(ReplyKind.UNKNOWN_COMMAND, line)
    if lower == "start":
        return MarlinReply(ReplyKind.START, line)
    if lower.startswith(("echo:", "//")):
        return MarlinReply(ReplyKind.ECHO, line)
    if _POSITION_RE.match(line):
        return MarlinReply(ReplyKind.POSITION, line)
    return MarlinReply(ReplyKind.INFO, line)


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


@dataclass
class MarlinStats:
    """Counters of the link since connection."""

    lines_sent: int = 0           # numbered lines written, resends included
    resends: int = 0              # lines sent again after a Resend request
    busy: int = 0                 # keepalive lines received
    replies: int = 0              # lines received


# ----------------------------------------------------------------------------- the driver

class MarlinRobot(SerialArm):
    """The VICRA arm on a RAMPS 1.4 running Marlin in joint space (see the module docstring).

    Parameters
    ----------
    rig : RigSpec
        Up to three stepper joints, X, Y, Z in ``rig.joints`` order (VICRA: shoulder,
        elbow, z), plus the tool and gripper servos.
    port : str
        Serial port, e.g. ``/dev/ttyACM0``.
    baudrate : int
        The firmware's ``BAUDRATE``.
    timeout_s : float
        How long any reply may take beyond the work its command waits for (s).
    boot_timeout_s : float
        How long to wait for the ``start`` banner after opening the port (s); a board
        without auto-reset prints none and the driver goes on after this long.
    banner_quiet_s : float
        Silence that ends the banner (s).
    servo_wait_s : float
        Time a servo takes to travel after ``M280`` (s).
    max_resends : int
        How often one line may be sent again before it is a fault.
    position : mapping of str to float, optional
        Joint positions at connection (rad or m), declared with ``G92``; default the
        rig's ``start``.

    Raises
    ------
    RobotLinkError
        When the port cannot be opened.
    RobotError
        When the board does not answer as Marlin (timeout, protocol, firmware errors).

    Examples
    --------
    >>> with MarlinRobot(load_rig("vicra"), "/dev/ttyACM0") as robot:   # doctest: +SKIP
    ...     robot.move_joints({"shoulder": math.radians(10)}, speed=0.5)
    """

    def __init__(self, rig: RigSpec, port: str, baudrate: int = DEFAULT_BAUDRATE,
                 timeout_s: float = 5.0, *, boot_timeout_s: float = 5.0,
                 banner_quiet_s: float = 0.3, servo_wait_s: float = 0.5, max_resends: int = 5,
                 position: Mapping[str, float] | None = None):
        if not 1 <= len(rig.joints) <= len(AXIS_LETTERS):
            raise ValueError(f"Marlin drives 1 to 3 joints (X, Y, Z), rig {rig.name} has "
                             f"{len(rig.joints)}")
        for value, name in ((timeout_s, "timeout_s"), (boot_timeout_s, "boot_timeout_s"),
                            (banner_quiet_s, "banner_quiet_s"), (servo_wait_s, "servo_wait_s")):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value}")
        super().__init__(rig, port, position)
        self.baudrate = int(baudrate)
        self.timeout_s = float(timeout_s)
        self.boot_timeout_s = float(boot_timeout_s)
        self.banner_quiet_s = float(banner_quiet_s)
        self.servo_wait_s = float(servo_wait_s)
        self.max_resends = int(max_resends)
        self.stats = MarlinStats()
        self.banner: list[str] = []
        self.firmware_name = ""
        self.emergency_parser = False
        self._axis = dict(zip(self.joint_names, AXIS_LETTERS, strict=False))
        # Marlin's units per SI unit: deg per rad, mm per m.
        self._scale = {j.name: (math.degrees(1.0) if j.unit == "rad" else 1000.0)
                       for j in rig.joints}
        self._unit = {j.name: ("deg" if j.unit == "rad" else "mm") for j in rig.joints}
        self._fw = {name: self.logical[name] * self._scale[name] for name in self.joint_names}
        self._max_speed = {j.name: j.max_speed * self._scale[j.name] for j in rig.joints}
        self._parser = MarlinReplyParser()
        self._pending: deque[MarlinReply] = deque()
        self._write_lock = threading.Lock()
        self._next_line = 0
        self._halted = False
        self._stop_requested = False
        # Machine steps per Marlin unit, computed as the firmware computes them.
        self._spu = {j.name: j.steps_per_unit * (math.pi / 180.0 if j.unit == "rad" else 1e-3)
                     for j in rig.joints}
        self._native: dict[str, float] = {}     # Marlin's native position (G92 leaves it)
        self._counts: dict[str, int] = {}       # M114's Count at the last check
        self._outstanding: deque[int | None] = deque()   # lines sent, not yet answered
        self._advanced_ok: bool | None = None   # learnt from the first ok's shape
        self._io = threading.Lock()             # held by whoever reads the port
        self._stop_lock = threading.Lock()
        self._quick_stop_answered = threading.Event()   # M410's ok came (any reader)
        self._write_fd: int | None = None       # select()ed for room before each write
        self._open(READ_POLL_S)

    # --- the Robot protocol ---------------------------------------------------------------
    def move_joints(self, delta: Mapping[str, float], speed: float = 0.5) -> None:
        """Move joints by ``delta`` (rad or m, relative) and wait until the move is done.

        Raises
        ------
        RobotLimitError
            When a target leaves the rig's soft limits; nothing is sent.
        FirmwareLimitError
            When the firmware refuses the move at its soft endstops; nothing moved.
        RobotError
            On a fault (the arm is stopped with ``M112`` first).
        """
        self._check_usable()
        self._check_speed(speed)
        self._check_names(delta, "move_joints")
        words, changes, targets = [], {}, {}
        for name in self.joint_names:
            if name not in delta:
                continue
            text = format_number(float(delta[name]) * self._scale[name])
            change = float(text)
            if change != 0.0:
                words.append(f"{self._axis[name]}{text}")
                changes[name] = change
                targets[name] = self._fw[name] + change
        if not changes:
            return
        duration_s = max(abs(c) / (speed * self._max_speed[n]) for n, c in changes.items())
        length = math.sqrt(sum(c * c for c in changes.values()))
        command = f"G1 {' '.join(words)} F{format_number(60.0 * length / duration_s, 3)}"
        for name, target in targets.items():
            self._check_fw_limit(name, target, command)
        native = {n: self._native[n] + changes.get(n, 0.0) for n in self.joint_names}
        self._command(command)
        self._command("M400", work_s=duration_s)
        # Believe the move only once the board's step count says it happened.
        self._verify_counts(native, command)
        for name, target in targets.items():
            self._fw[name] = target
            self.logical[name] = target / self._scale[name]

    def rotate_tool(self, angle: float) -> None:
        """Turn the tool servo (``M280 P0``) to ``angle`` (rad, absolute), whole degrees."""
        self._check_usable()
        degrees = round(math.degrees(angle)) if math.isfinite(angle) else angle
        command = f"M280 P{SERVO_TOOL} S{degrees}"
        self._check_tool(angle, command)
        if not 0 <= degrees <= SERVO_MAX_DEG:
            raise self._error(RobotLimitError, f"servo angle {degrees} deg outside "
                              f"0..{SERVO_MAX_DEG}", command=command)
        self._command(command)
        time.sleep(self.servo_wait_s)

    def set_gripper(self, width: float) -> None:
        """Open the gripper (``M280 P1``, S0 closed, S180 fully open) to ``width`` (m)."""
        self._check_usable()
        top = self.rig.gripper_max_width
        angle = round(SERVO_MAX_DEG * width / top) if math.isfinite(width) else width
        command = f"M280 P{SERVO_GRIPPER} S{angle}"
        self._check_gripper(width, command)
        self._command(command)
        time.sleep(self.servo_wait_s)

    def stop(self) -> None:
        """Stop the arm: ``M410`` (quick stop: the planner's moves are dropped) at once,
        and ``M112`` if the board does not answer it within :data:`STOP_ANSWER_S`.

        Safe from another thread during a move (that move raises
        :class:`~drivers.robots.serial_link.RobotStoppedError`), and from a second caller
        while a stop is under way (it waits for that one). Returns within
        :data:`STOP_BOUND_S` whatever the port does (each write waits for room only
        until its deadline, never for the port to drain); a port that is already gone
        or takes no bytes is logged, not raised, so that the error that made the caller
        stop is the one it sees. The driver then refuses every call until a new one
        connects (after ``M112`` the board is halted until it is reset).
        """
        if self._closed:
            return
        if not self._stop_lock.acquire(blocking=False):
            if self._stop_lock.acquire(timeout=STOP_BOUND_S):   # let that stop finish
                self._stop_lock.release()
            return
        try:
            self._stop_requested = True        # before M410: no numbered line after it
            answered = False
            if not self._halted:
                try:
                    answered = self._quick_stop(time.monotonic() + STOP_ANSWER_S)
                except Exception:
                    _log.warning("%s: M410 failed", self.port, exc_info=True)
            if not answered:
                self._halted = True
                try:
                    self._write_raw(b"\nM112\n", deadline=time.monotonic() + STOP_WRITE_S)
                except Exception:
                    _log.warning("%s: M112 could not be sent", self.port, exc_info=True)
            if self._fault is None:
                self._fault = (
                    self._error(RobotStoppedError, "stopped by stop() (M410): the planned moves "
                                "were dropped, the arm stands where it was", command="M410")
                    if answered else
                    self._error(FirmwareHaltedError, "stopped by stop() (M112): the board is "
                                "halted until it is reset", command="M112"))
        finally:
            self._stop_lock.release()

    def _quick_stop(self, deadline: float) -> bool:
        """Send ``M410`` and wait until its ``ok`` (after those of the lines before it).

        The leading newline ends a line that a failed write cut off, so that the
        emergency parser reads ``M410`` on a line of its own. Whoever reads the port
        takes M410's ``ok`` (:meth:`_take_quick_stop_ok`).
        """
        self._quick_stop_answered.clear()
        self._write_raw(b"\nM410\n", answer=None, deadline=deadline)
        if not self._io.acquire(timeout=max(deadline - time.monotonic(), 0.0)):
            return False                       # a reader that does not let go: no answer
        try:
            while not self._quick_stop_answered.is_set() and time.monotonic() < deadline:
                if not self._pending:
                    self._pending.extend(self._read_some())
                while self._pending:
                    reply = self._pending.popleft()
                    if reply.kind in (ReplyKind.HALTED, ReplyKind.START):
                        return False
                    if (reply.kind is ReplyKind.OK and not self._take_quick_stop_ok(reply)
                            and self._outstanding):
                        self._outstanding.popleft()    # the ok of a line sent before M410
                    if self._quick_stop_answered.is_set():
                        break
            return self._quick_stop_answered.is_set()
        finally:
            self._io.release()

    def _take_quick_stop_ok(self, reply: MarlinReply) -> bool:
        """Whether ``reply`` is M410's ``ok``: an ok while M410 is the oldest line
        unanswered (Marlin answers lines in order). It is taken if so."""
        if not (reply.kind is ReplyKind.OK and self._outstanding
                and self._outstanding[0] is None):
            return False
        self._outstanding.popleft()
        self._quick_stop_answered.set()
        return True

    def close(self) -> None:
        """Close the port (idempotent). Moves already finished; nothing is sent."""
        if self._closed:
            return
        self._closed = True
        self._close_port()

    # --- beyond the protocol --------------------------------------------------------------
    def set_position(self, q: Mapping[str, float]) -> None:
        """Re-zero: declare that joints are at ``q`` (rad or m) with ``G92``; nothing moves.

        Raises
        ------
        RobotLimitError
            When a position lies outside the joint's soft limits (every move would be
            refused there); nothing is sent.
        """
        self._check_usable()
        self._check_names(q, "set_position")
        words, values = [], {}
        for name in self.joint_names:
            if name in q:
                text = format_number(float(q[name]) * self._scale[name])
                words.append(f"{self._axis[name]}{text}")
                values[name] = float(text)
        if not words:
            return
        command = "G92 " + " ".join(words)
        for name, value in values.items():
            self._check_fw_limit(name, value, command)
        self._command(command)
        for name, value in values.items():
            self._fw[name] = value
            self.logical[name] = value / self._scale[name]

    def firmware_position(self) -> dict[str, float]:
        """The position the firmware reports (``M114``), rad or m per joint."""
        self._check_usable()
        for text in self._command("M114"):
            if classify_reply(text).kind is not ReplyKind.POSITION:
                continue
            report = text.split(" Count ")[0]
            values = dict(_M114_RE.findall(report))
            if all(self._axis[name] in values for name in self.joint_names):
                return {name: float(values[self._axis[name]]) / self._scale[name]
                        for name in self.joint_names}
        raise self._fail(self._error(RobotProtocolError, "M114 gave no position report"))

    # --- connection -----------------------------------------------------------------------
    def _connect(self) -> None:
        # Writes never block (write_timeout 0): send_whole waits for room itself, until
        # a deadline. pyserial's own write timeout also fires after every byte went when
        # the host was not scheduled for that long, and flush() (tcdrain) has no timeout
        # at all, so neither is used.
        try:
            self._write_fd = self._serial.fileno()
            self._serial.write_timeout = 0
        except (AttributeError, OSError, ValueError):    # no fileno (not POSIX)
            self._write_fd = None
            self._serial.write_timeout = WRITE_TIMEOUT_S
        self._wait_for_boot()
        self._exchange(0, "M110 N0")           # line numbers start again at 1
        self._next_line = 1
        info = self._command("M115")
        name = next((t for t in info if "FIRMWARE_NAME:" in t), "")
        if "marlin" not in name.lower():
            raise self._error(FirmwareError, f"M115 does not report Marlin: {info!r}")
        self.firmware_name = name.split("FIRMWARE_NAME:", 1)[1].split(" SOURCE_CODE_URL")[0]
        self.emergency_parser = any(t.upper().startswith("CAP:EMERGENCY_PARSER:1") for t in info)
        self._command("M84 S0")                 # motors keep holding: no idle timeout
        words = [f"{self._axis[n]}{format_number(self._fw[n])}" for n in self.joint_names]
        self._command("G92 " + " ".join(words))
        self._fw = {n: float(format_number(self._fw[n])) for n in self.joint_names}
        self.logical = {n: self._fw[n] / self._scale[n] for n in self.joint_names}
        self._command("G91")                    # every move is relative
        # The step counts from here on are checked against what is commanded; Marlin's
        # native position starts on the step grid (0 at boot), so steps / spu is exact.
        self._counts = self._read_counts()
        self._native = {n: self._counts[n] / self._spu[n] for n in self.joint_names}

    def _wait_for_boot(self) -> None:
        """Wait for ``start`` and the banner after it; give up on it after boot_timeout_s.

        The banner ends with ``banner_quiet_s`` of silence, judged only after a read
        that found nothing: a host that was itself held up (a loaded machine) finds the
        rest of the banner waiting, not a silence.
        """
        opened = time.monotonic()
        last_line: float | None = None
        while True:
            replies = self._read_some()
            for reply in replies:
                if reply.kind is ReplyKind.START:
                    self.banner = [reply.text]
                    last_line = time.monotonic()
                elif last_line is not None:
                    self.banner.append(reply.text)
                    last_line = time.monotonic()
            now = time.monotonic()
            if replies and now - opened < 2 * self.boot_timeout_s:
                continue
            if last_line is None and now - opened >= self.boot_timeout_s:
                _log.info("%s: no 'start' banner: a board without auto-reset?", self.port)
                return
            if last_line is not None and (now - last_line >= self.banner_quiet_s
                                          or now - opened >= 2 * self.boot_timeout_s):
                return

    # --- step counts ----------------------------------------------------------------------
    def _read_counts(self) -> dict[str, int]:
        """M114's ``Count`` (machine steps) per joint."""
        for text in self._command("M114"):
            reply = classify_reply(text)
            if reply.kind is ReplyKind.POSITION:
                counts = dict(_M114_RE.findall(text.split(" Count ", 1)[1]))
                if all(self._axis[n] in counts for n in self.joint_names):
                    return {n: int(float(counts[self._axis[n]])) for n in self.joint_names}
        raise self._fail(self._error(
            UnexplainedReplyError, "M114 was answered without its position report: the "
            "replies are out of step with the lines (an unexplained 'ok' came earlier)"))

    def _verify_counts(self, native: dict[str, float], command: str) -> None:
        """After ``M400``: Count must have changed by exactly the steps commanded.

        Marlin plans ``round(native x spu)`` minus the steps already planned; on a
        board with 32-bit floats a product within 1e-3 of a half step may round the
        other way, so one step either way is allowed there, and only there.
        """
        counts = self._read_counts()
        wrong = []
        for name in self.joint_names:
            exact = native[name] * self._spu[name]
            expected = round(exact)
            ambiguous = abs(abs(exact - math.floor(exact)) - 0.5) < 1e-3
            if counts[name] != expected and not (ambiguous and abs(counts[name] - expected) <= 1):
                wrong.append(f"{name} {counts[name] - self._counts[name]:+d} steps, "
                             f"{expected - self._counts[name]:+d} commanded")
        if wrong:
            raise self._fail(self._error(
                StepCountError, f"the board's step count (M114 Count) after {command!r} "
                f"disagrees: {'; '.join(wrong)}: the move did not happen as sent",
                command="M114"))
        self._counts = counts
        self._native = dict(native)

    # --- lines ----------------------------------------------------------------------------
    def _command(self, text: str, work_s: float = 0.0) -> list[str]:
        """Send one numbered line and wait for its ``ok``; returns the lines before it."""
        self._check_usable()
        if self._stop_requested:
            raise self._error(RobotStoppedError, "cut short by stop(): not sent", command=text)
        number = self._next_line
        self._next_line += 1
        return self._exchange(number, text, work_s)

    def _exchange(self, number: int, text: str, work_s: float = 0.0) -> list[str]:
        with self._io:
            return self._exchange_locked(number, text, work_s)

    def _unexplained(self, message: str) -> RobotError:
        return self._fail(self._error(UnexplainedReplyError, message))

    def _check_ok(self, reply: MarlinReply, number: int) -> None:
        """An ``ok`` must answer the outstanding line: ADVANCED_OK's N says which."""
        if self._advanced_ok is None:          # the first ok: M110's, on a fresh board
            self._advanced_ok = reply.advanced
        if reply.advanced != self._advanced_ok:
            raise self._unexplained(f"unexplained reply {reply.text!r}: this board's ok has "
                                    f"{'the' if self._advanced_ok else 'not the'} "
                                    "ADVANCED_OK shape 'ok N<line> P<planner> B<buffer>'")
        if reply.advanced and reply.line != number:
            raise self._unexplained(f"unexplained reply {reply.text!r}: it answers line "
                                    f"{reply.line}, while line {number} is outstanding")

    def _drain(self) -> None:
        """Before a line goes out: whatever came unasked must be harmless (echo, busy)."""
        try:
            waiting = self._serial.in_waiting
        except (OSError, ValueError):
            waiting = 0
        if waiting:
            self._pending.extend(self._read_some())
        while self._pending:
            reply = self._pending.popleft()
            if reply.kind in (ReplyKind.ECHO, ReplyKind.BUSY):
                continue
            if self._take_quick_stop_ok(reply):    # stop() came before this line went
                raise self._error(RobotStoppedError, "cut short by stop() (M410): not sent")
            if reply.kind is ReplyKind.START:
                raise self._fail(self._error(FirmwareRestartError, "the board restarted (it "
                                             "printed 'start'): its position is lost"))
            if reply.kind is ReplyKind.HALTED:
                self._halted = True
                raise self._fail(self._error(FirmwareHaltedError,
                                             f"the board halted: {reply.text}"))
            raise self._unexplained(f"unexplained reply {reply.text!r} with no line "
                                    "outstanding (a stray 'ok', or noise)")

    def _exchange_locked(self, number: int, text: str, work_s: float) -> list[str]:
        self.last_command = text
        self._drain()
        wire = numbered_line(number, text)
        allowance = self.timeout_s + 2.0 * work_s
        self._write_line(wire, number)
        deadline = time.monotonic() + allowance
        wants_output = text.split()[0] in _COMMANDS_WITH_OUTPUT
        info: list[str] = []
        problem: MarlinReply | None = None
        resend_from: int | None = None
        resends = 0
        while True:
            reply = self._next_reply(deadline, allowance)
            kind = reply.kind
            if kind is ReplyKind.OK:
                if self._take_quick_stop_ok(reply):
                    raise self._error(RobotStoppedError, "cut short by stop() (M410)")
                if resend_from is None:
                    self._check_ok(reply, number)
                    if self._outstanding:
                        self._outstanding.popleft()
                    break
                if reply.advanced:             # Marlin's ok after Resend is always bare
                    raise self._unexplained(f"unexplained reply {reply.text!r} where the "
                                            f"bare ok after 'Resend: {resend_from}' belongs")
                if resend_from != number:
                    raise self._fail(self._error(
                        RobotProtocolError, f"the board asked for line {resend_from} while "
                        f"only line {number} was outstanding: it may have reset"))
                resends += 1
                if resends > self.max_resends:
                    raise self._fail(self._error(
                        RobotProtocolError, f"line {number} was refused {resends} times"))
                resend_from = None
                self.stats.resends += 1
                self._write_line(wire, False)  # the same line again: still one outstanding
                deadline = time.monotonic() + allowance
            elif kind is ReplyKind.RESEND:
                if reply.line is None:
                    raise self._fail(self._error(RobotProtocolError,
                                                 f"unreadable resend request {reply.text!r}"))
                resend_from = reply.line
            elif kind is ReplyKind.BUSY:
                self.stats.busy += 1
            elif kind is ReplyKind.PAUSED:
                raise self._fail(self._error(FirmwareError, f"the board waits for a person "
                                             f"({reply.text!r}); this driver never asks that"))
            elif kind is ReplyKind.LINE_ERROR:
                _log.debug("%s: %s", self.port, reply.text)
            elif kind is ReplyKind.ECHO:
                _log.debug("%s: %s", self.port, reply.text)
            elif kind is ReplyKind.HALTED:
                self._halted = True
                if self._stop_requested:
                    raise self._fail(self._error(RobotStoppedError, "cut short by stop() "
                                                 "(M112): the board is halted until reset"))
                raise self._fail(self._error(FirmwareHaltedError,
                                             f"the board halted: {reply.text}"))
            elif kind is ReplyKind.START:
                raise self._fail(self._error(FirmwareRestartError, "the board restarted (it "
                                             "printed 'start'): its position is lost"))
            elif kind in (ReplyKind.LIMIT, ReplyKind.ERROR, ReplyKind.UNKNOWN_COMMAND):
                problem = problem or reply
            elif kind is ReplyKind.GARBAGE:
                raise self._unexplained(f"unexplained reply {reply.text!r}: line noise")
            elif wants_output:
                info.append(reply.text)
            else:
                raise self._unexplained(f"unexplained reply {reply.text!r}: {text} prints "
                                        "nothing")
        if problem is None:
            return info
        if problem.kind is ReplyKind.LIMIT:
            raise self._error(FirmwareLimitError, f"the firmware refused the move: "
                              f"{problem.text}; nothing moved")
        raise self._fail(self._error(FirmwareError, f"the firmware answered {problem.text!r}"))

    def _next_reply(self, deadline: float, allowance: float) -> MarlinReply:
        while not self._pending:
            if self._stop_requested:           # stop() takes over the port and the arm
                raise self._error(RobotStoppedError, "cut short by stop() (M410)")
            if time.monotonic() >= deadline:
                raise self._fail(self._error(RobotTimeoutError,
                                             f"no answer within {allowance:.1f} s"))
            self._pending.extend(self._read_some())
        return self._pending.popleft()

    def _read_some(self) -> list[MarlinReply]:
        """One read of what the port has (waits at most READ_POLL_S); classified lines."""
        import serial

        try:
            waiting = self._serial.in_waiting
            data = self._serial.read(min(max(waiting, 1), 4096))
        except (serial.SerialException, OSError) as error:
            raise self._fail(self._error(RobotLinkError, f"the serial link failed: {error}")
                             ) from None
        replies = self._parser.feed(data) if data else []
        self.stats.replies += len(replies)
        return replies

    def _write_line(self, wire: bytes, answer: int | bool) -> None:
        """Write a numbered line (``answer``: its number, False for a resend), unless a
        stop was asked for."""
        self.stats.lines_sent += 1
        try:
            self._write_raw(wire, answer=answer, unless_stopped=True)
        except RobotStoppedError:
            raise
        except RobotError as error:
            raise self._fail(error) from None

    def _write_raw(self, data: bytes, answer: int | None | bool = False, *,
                   deadline: float | None = None, unless_stopped: bool = False) -> None:
        """Write ``data`` whole by ``deadline`` (default :data:`WRITE_TIMEOUT_S` from now).

        ``answer`` (a line number, None for an unnumbered line) is counted as
        outstanding in the same breath, False for nothing to count. With
        ``unless_stopped`` nothing goes out once stop() was asked for: stop() sets
        that before it writes M410 under the same lock, so no line follows M410.
        """
        import serial

        if deadline is None:
            deadline = time.monotonic() + WRITE_TIMEOUT_S
        if not self._write_lock.acquire(timeout=max(deadline - time.monotonic(), 0.0)):
            raise self._error(RobotLinkError, "the port is still busy with another write")
        try:
            if unless_stopped and self._stop_requested:
                raise self._error(RobotStoppedError, "cut short by stop(): not sent")
            if answer is not False:
                self._outstanding.append(answer)
            send_whole(self._serial, self._write_fd, data, deadline)
        except (serial.SerialException, OSError) as error:
            raise self._error(RobotLinkError, f"the serial link failed: {error}") from None
        finally:
            self._write_lock.release()

    def _check_fw_limit(self, name: str, target: float, command: str) -> None:
        """The soft-limit check in Marlin's units, exactly as the firmware sums positions."""
        lo, hi = (v * self._scale[name] for v in self._joints[name].limits)
        if outside(target, lo, hi):
            unit = self._unit[name]
            raise self._error(
                RobotLimitError, f"move refused before sending: {name} would reach "
                f"{target:.2f} {unit}, outside its limits {lo:g}..{hi:g} {unit}", command=command)

    def _emergency_stop_on_fault(self) -> None:
        if not self._closed:                   # on a line of its own, as in stop()
            self._write_raw(b"\nM112\n", deadline=time.monotonic() + STOP_WRITE_S)

