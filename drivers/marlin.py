"""VICRA on an Arduino Mega 2560 with RAMPS 1.4, running Marlin 2.x in joint space.

:class:`MarlinRobot` is the :class:`~drivers.robot.Robot` over G-code on a serial
port (pyserial). It opens the port and waits out the board's reset (an Arduino
reboots when the port opens), drops the banner, resets the line numbers with
``M110``, checks ``M115`` for Marlin, sends ``M84 S0`` so the motors keep
holding, declares the connection pose with ``G92`` and switches to relative
moves with ``G91``. From then on every line is numbered and checksummed
(``N<n> <command>*<xor>``) and sent once the previous one was acknowledged.

The host protocol it speaks
---------------------------
- ``ok`` (or ``ok ...``) acknowledges a line. Lines that come before it are the
  command's output (``M114``, ``M115``).
- ``Resend: <n>`` (or ``rs <n>``) after a line error (``Error:checksum
  mismatch``, ``Error:Line Number is not Last Line Number+1``, ...): the ``ok``
  that follows is not an acknowledgement, and line ``n`` is sent again, at most
  ``max_resends`` times. Only one line is ever outstanding, so a request for
  any other line means the board reset: a fault.
- ``echo:busy: processing`` (Marlin's host keepalive) while a command waits:
  counted and ignored. The wait is bounded all the same: every command must be
  answered within ``timeout_s`` plus twice the time its work should take (the
  move's duration for the ``M400`` after a move), busy or not.
- ``Error:Move out of range: ...`` (the fake firmware's soft-endstop refusal):
  :class:`~drivers.serial_robot.FirmwareLimitError`, a
  :class:`~drivers.robot.JointLimitError`; nothing moved and the driver goes on.
- ``Error:Printer halted. kill() called!`` (or ``!!``): the board is dead until
  reset: :class:`~drivers.serial_robot.FirmwareHaltedError`.
- Any other ``Error:``, ``echo:Unknown command``, a ``start`` banner mid-session,
  a timeout, a failed read or write: a fault. The driver sends ``M112`` (acted
  on at once by Marlin's emergency parser) and raises a typed
  :class:`~drivers.serial_robot.RobotError` naming the port and the last
  command; the driver then refuses every call until a new one connects.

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
``Configuration.h`` / ``_adv.h``            value (VICRA, ``data/rigs/vicra.yaml``)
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

from drivers.serial_robot import (
    FirmwareError,
    FirmwareHaltedError,
    FirmwareLimitError,
    RobotError,
    RobotLimitError,
    RobotLinkError,
    RobotProtocolError,
    RobotStoppedError,
    RobotTimeoutError,
    SerialArm,
    outside,
)

if TYPE_CHECKING:
    from drivers.rig import RigSpec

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
_READ_POLL_S = 0.05             # pyserial read timeout: how often deadlines are checked

_LINE_ERRORS = ("checksum mismatch", "line number is not last line number+1",
                "no checksum with line number", "no line number with checksum")
_RESEND_RE = re.compile(r"(?:resend:|rs)\s*n?\s*(\d+)", re.IGNORECASE)
_M114_RE = re.compile(r"([XYZE]):\s*([-+]?\d+(?:\.\d*)?)")


# ----------------------------------------------------------------------------- replies

class ReplyKind(enum.Enum):
    """What a line from the board means to the host."""

    OK = "ok"                     # the line was taken
    RESEND = "resend"             # send line ``MarlinReply.line`` again (after the ok)
    BUSY = "busy"                 # keepalive while a command waits
    LINE_ERROR = "line_error"     # checksum or sequence error; a Resend follows
    LIMIT = "limit"               # a move refused at the soft endstops
    HALTED = "halted"             # killed (M112 or a fault): no ok ever again
    ERROR = "error"               # any other Error:
    UNKNOWN_COMMAND = "unknown"   # the firmware does not know the command
    START = "start"               # the board (re)booted
    INFO = "info"                 # anything else: command output, echo lines


@dataclass(frozen=True)
class MarlinReply:
    """One line from the board, classified.

    Attributes
    ----------
    kind : ReplyKind
    text : str
        The line without its terminator, decoded as Latin-1 (any byte decodes).
    line : int or None
        For ``RESEND``: the line number to send again (None when unreadable).
    """

    kind: ReplyKind
    text: str
    line: int | None = None


def classify_reply(text: str) -> MarlinReply:
    """Classify one line from a Marlin board (without its line terminator)."""
    line = text.strip()
    lower = line.lower()
    if lower == "ok" or lower.startswith("ok "):
        return MarlinReply(ReplyKind.OK, line)
    if lower.startswith(("resend:", "rs ")):
        match = _RESEND_RE.match(lower)
        return MarlinReply(ReplyKind.RESEND, line, int(match.group(1)) if match else None)
    if lower.startswith(("echo:busy:", "busy:")):
        return MarlinReply(ReplyKind.BUSY, line)
    if lower.startswith("!!") or "kill() called" in lower or lower.startswith(
            "error:printer halted"):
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
        self._open(_READ_POLL_S)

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
        self._command(command)
        for name, target in targets.items():
            self._fw[name] = target
            self.logical[name] = target / self._scale[name]
        self._command("M400", work_s=duration_s)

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
        """Emergency stop: ``M112`` at once (safe from another thread during a move).

        The board is then halted until it is reset (reconnect); every later call
        raises. Best effort: a port that is already gone is logged, not raised, so
        that the error that made the caller stop is the one it sees.
        """
        if self._closed:
            return
        self._stop_requested = True
        self._halted = True
        try:
            self._write_raw(b"M112\n")
        except Exception:
            _log.warning("%s: M112 could not be sent", self.port, exc_info=True)
        if self._fault is None:
            self._fault = self._error(FirmwareHaltedError, "stopped by stop() (M112): the "
                                      "board is halted until it is reset", command="M112")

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
            report = text.split(" Count ")[0]
            values = dict(_M114_RE.findall(report))
            if all(self._axis[name] in values for name in self.joint_names):
                return {name: float(values[self._axis[name]]) / self._scale[name]
                        for name in self.joint_names}
        raise self._fail(self._error(RobotProtocolError, "M114 gave no position report"))

    # --- connection -----------------------------------------------------------------------
    def _connect(self) -> None:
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

    def _wait_for_boot(self) -> None:
        """Wait for ``start`` and the banner after it; give up on it after boot_timeout_s."""
        opened = time.monotonic()
        last_line: float | None = None
        while True:
            now = time.monotonic()
            if last_line is None and now - opened >= self.boot_timeout_s:
                _log.info("%s: no 'start' banner: a board without auto-reset?", self.port)
                return
            if last_line is not None and (now - last_line >= self.banner_quiet_s
                                          or now - opened >= 2 * self.boot_timeout_s):
                return
            for reply in self._read_some():
                if reply.kind is ReplyKind.START:
                    last_line = time.monotonic()
                    self.banner = [reply.text]
                elif last_line is not None:
                    last_line = time.monotonic()
                    self.banner.append(reply.text)

    # --- lines ----------------------------------------------------------------------------
    def _command(self, text: str, work_s: float = 0.0) -> list[str]:
        """Send one numbered line and wait for its ``ok``; returns the lines before it."""
        self._check_usable()
        number = self._next_line
        self._next_line += 1
        return self._exchange(number, text, work_s)

    def _exchange(self, number: int, text: str, work_s: float = 0.0) -> list[str]:
        self.last_command = text
        wire = numbered_line(number, text)
        allowance = self.timeout_s + 2.0 * work_s
        self._write_line(wire)
        deadline = time.monotonic() + allowance
        info: list[str] = []
        problem: MarlinReply | None = None
        resend_from: int | None = None
        resends = 0
        while True:
            reply = self._next_reply(deadline, allowance)
            kind = reply.kind
            if kind is ReplyKind.OK:
                if resend_from is None:
                    break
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
                self._write_line(wire)
                deadline = time.monotonic() + allowance
            elif kind is ReplyKind.RESEND:
                if reply.line is None:
                    raise self._fail(self._error(RobotProtocolError,
                                                 f"unreadable resend request {reply.text!r}"))
                resend_from = reply.line
            elif kind is ReplyKind.BUSY:
                self.stats.busy += 1
            elif kind is ReplyKind.LINE_ERROR:
                _log.debug("%s: %s", self.port, reply.text)
            elif kind is ReplyKind.HALTED:
                self._halted = True
                if self._stop_requested:
                    raise self._fail(self._error(RobotStoppedError, "cut short by stop() "
                                                 "(M112): the board is halted until reset"))
                raise self._fail(self._error(FirmwareHaltedError,
                                             f"the board halted: {reply.text}"))
            elif kind is ReplyKind.START:
                raise self._fail(self._error(RobotProtocolError, "the board reset (it printed "
                                             "'start'): its position is lost"))
            elif kind in (ReplyKind.LIMIT, ReplyKind.ERROR, ReplyKind.UNKNOWN_COMMAND):
                problem = problem or reply
            else:
                info.append(reply.text)
        if problem is None:
            return info
        if problem.kind is ReplyKind.LIMIT:
            raise self._error(FirmwareLimitError, f"the firmware refused the move: "
                              f"{problem.text}; nothing moved")
        raise self._fail(self._error(FirmwareError, f"the firmware answered {problem.text!r}"))

    def _next_reply(self, deadline: float, allowance: float) -> MarlinReply:
        while not self._pending:
            if time.monotonic() >= deadline:
                raise self._fail(self._error(RobotTimeoutError,
                                             f"no answer within {allowance:.1f} s"))
            self._pending.extend(self._read_some())
        return self._pending.popleft()

    def _read_some(self) -> list[MarlinReply]:
        """One read of what the port has (waits at most _READ_POLL_S); classified lines."""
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

    def _write_line(self, wire: bytes) -> None:
        self.stats.lines_sent += 1
        try:
            self._write_raw(wire)
        except RobotError as error:
            raise self._fail(error) from None

    def _write_raw(self, data: bytes) -> None:
        import serial

        try:
            with self._write_lock:
                self._serial.write(data)
                self._serial.flush()
        except (serial.SerialException, OSError) as error:
            raise self._error(RobotLinkError, f"the serial link failed: {error}") from None

    def _check_fw_limit(self, name: str, target: float, command: str) -> None:
        """The soft-limit check in Marlin's units, exactly as the firmware sums positions."""
        lo, hi = (v * self._scale[name] for v in self._joints[name].limits)
        if outside(target, lo, hi):
            unit = self._unit[name]
            raise self._error(
                RobotLimitError, f"move refused before sending: {name} would reach "
                f"{target:.2f} {unit}, outside its limits {lo:g}..{hi:g} {unit}", command=command)

    def _emergency_stop_on_fault(self) -> None:
        if not self._closed:
            self._write_raw(b"M112\n")

