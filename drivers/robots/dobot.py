"""Dobot Arm V1.0 with the open-dobot firmware (FPGA board, firmware 1.2).

:class:`DobotRobot` is the :class:`~drivers.robots.base.Robot` over open-dobot's binary
protocol at 115200 baud, as :class:`drivers.sim.firmware.FakeOpenDobot`
implements it (written from the firmware):

- A request is a command byte, a big-endian payload, and the CRC-16/CCITT
  (poly 0x1021, init 0xFFFF, no reflection) of both, high byte first. A reply
  is its payload and a CRC that goes on from the request's CRC over the
  reply's bytes; a reply without payload is the request's CRC echoed.
- The board drops a frame with a bad CRC silently. So *no reply at all* most
  likely means the request was not taken: the driver sends 20 bytes of
  ``0xFF`` (they finish any partial frame the board holds, which then fails
  its CRC, and are dropped after it), clears its input and sends the request
  again, up to ``retries`` times. A reply that comes but is short or fails its
  CRC is different: for a command that queues something (``CMD_STEPS``) nobody
  knows whether the board took it, so that is a fault; queries and switches,
  which can be repeated safely, are simply sent again. A reply is only taken
  when its CRC chains from its own request's, so a late reply to a different
  request is never taken for this one's.
- Deadlines: every read and every drain has a total deadline. Before a request
  the driver drops what came unasked; a board that is still sending after
  :data:`DRAIN_LIMIT_S` babbles, which is a fault. With the default
  ``timeout_s`` (:data:`DEFAULT_TIMEOUT_S`) and ``retries``, a board that
  babbles or stays silent once connected is a fault within 1 s. A host that is
  not scheduled for a while (a loaded machine) never makes a healthy board
  look silent or babbling: a read always looks once more after its deadline,
  and a drain needs bytes in two reads after its limit. Connecting is
  separate: the board resets as its port opens, and the driver asks
  ``CMD_READY`` for up to ``boot_timeout_s`` (5 s by default) before it gives
  up.
- ``move_joints`` turns a relative joint move into motor steps (rounded
  targets, so rounding never accumulates), and the steps into 20 ms slices
  (``CMD_STEPS``), each joint at most ``speed x max_speed`` per slice, spread
  evenly so the slowest joint sets the duration. A slice's steps travel as the
  FPGA's period ``500000 // steps``; every count up to 730 survives that
  round trip exactly, so slices never ask for more (faster moves get more
  slices). The board queues 199 slices; when it answers 0 (queue full) the
  slice is sent again one slice time later. The move is done when the board's
  step counters (``CMD_GET_COUNTERS``) reach the target, and never believed
  otherwise: counters that fall short by the deadline (a slice acknowledged and
  not run), that leave the way from start to target (a slice run twice, a
  reset) or that go on moving once there after a slice had to be resent (its
  reply was lost, so it may have been queued twice) are a fault, and the
  logical position stays where the last confirmed move left it.
- The counters are set (``CMD_SET_COUNTERS``) to the logical position in steps
  at connection and by :meth:`DobotRobot.set_position`, so after
  :meth:`DobotRobot.stop` (``CMD_EMERGENCY_STOP``: the queue is cleared, the
  running slice finishes) the driver reads where the firmware got to and can
  go on: the board has no latched stop. :meth:`DobotRobot.stop` writes the
  stop before it reads or drains anything and returns within
  :data:`STOP_BUDGET_S` plus a write, whatever the port does; counters after a
  stop must lie on the way of the move it cut short.
- Gripper and tool servo set-points ride in every slice (gripper 208 closed ..
  480 open, tool 0..1024 for 0..180 deg, both 16-bit little-endian on the
  wire); :meth:`DobotRobot.set_gripper` and :meth:`DobotRobot.rotate_tool` send
  a slice without steps. The driver starts with the tool at 0 deg and the
  gripper open, which the first slice sends.
- On a fault (a timeout, a lost link, a babbling line, a garbled reply to a
  queued command, counters that do not reach the target or leave its way,
  counters that are not where the driver left them, which means the board
  reset) the driver sends ``0xFF x 20`` and ``CMD_EMERGENCY_STOP`` and raises a
  typed
  :class:`~drivers.robots.serial_link.RobotError` naming the port and the last
  command; it then refuses every call until a new one connects.

Not covered: the RAMPS port of open-dobot (``CMD_BOARD_VERSION`` = 1, period
coefficient 20000) is refused at connection; ``CMD_CALIBRATE_JOINT`` (homing
on the limit switches) and ``CMD_SWITCH_TO_ACCEL_REPORT_MODE`` are not sent;
the vendor firmware (9600 baud, 42-byte float frames) is not implemented.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from drivers.errors import DriverError
from drivers.robots.serial_link import (
    FirmwareError,
    RobotError,
    RobotLinkError,
    RobotProtocolError,
    RobotStoppedError,
    RobotTimeoutError,
    SerialArm,
    send_whole,
)

if TYPE_CHECKING:
    from drivers.rigs.spec import RigSpec

__all__ = [
    "DobotCommand", "DobotReplyError", "DobotRobot", "DobotStats", "check_reply",
    "crc16_ccitt", "decode_steps_payload", "encode_frame", "encode_steps_payload",
    "gripper_value", "period_wire", "plan_slices", "read_exactly", "slice_steps_of_wire",
    "tool_value",
]

_log = logging.getLogger(__name__)

DEFAULT_BAUDRATE = 115200
DEFAULT_TIMEOUT_S = 0.2           # one reply: 4 tries x 0.2 s, a silent board faults in < 1 s
DEFAULT_RETRIES = 3               # resends of a request without a valid reply
SLICE_S = 0.020                   # one CMD_STEPS slice: the FPGA's 50 Hz window (s)
FPGA_STEP_COEFF = 500000          # FPGA period = coeff // steps per slice
MAX_EXACT_SLICE_STEPS = 730       # every count up to this survives coeff // (coeff // n)
STOP_PERIOD = 0x0242F000          # the open-dobot driver's "no steps" value (sent big-endian)
READY_MAGIC = 0x40                # CMD_READY's answer
BOARD_FPGA = 0                    # CMD_BOARD_VERSION of the FPGA board
GRIPPER_RANGE = (208, 480)        # open-dobot servoGrab: closed .. open
TOOL_MAX = 1024                   # open-dobot servoRot: 0 .. 1024 for 0 .. 180 deg
TOOL_MAX_DEG = 180.0
RESYNC = b"\xff" * 20             # finishes any partial frame; then dropped byte by byte
STOP_SETTLE_SLICES = 5           # after a stop, counters unchanged this many slices: settled
BOARD_QUEUE_SLOTS = 199           # CMD_QUEUE_SIZE 200, a ring buffer with one slot free
COUNTER_SIGNS = (1, 1, -1)        # a set direction bit means +steps for base, rear; - forearm
_READ_POLL_S = 0.01               # pyserial read timeout: how often deadlines are checked
_DRAIN_CHUNK = 4096               # a drain's read: more than a healthy board ever owes
_WRITE_TIMEOUT_S = 0.2            # a write the port does not take by then: the link failed
RESYNC_QUIET_S = 2 * _READ_POLL_S  # after a resync, this much silence: the board is done
BOOT_QUIET_S = 0.05               # after the boot, this much silence: old READYs all answered
DRAIN_LIMIT_S = 0.2               # a board still sending unasked after this babbles: a fault
STOP_BUDGET_S = 0.8               # stop(): confirming the stop and reading the counters
AMBIGUOUS_CHECK_SLICES = 3        # after a resent slice: counters must hold this many slices


class DobotCommand(enum.IntEnum):
    """Command bytes of the open-dobot firmware (``dobot.h``)."""

    READY = 0
    STEPS = 1
    EXEC_QUEUE = 2
    GET_ACCELS = 3
    SWITCH_TO_ACCEL_REPORT_MODE = 4
    CALIBRATE_JOINT = 5
    EMERGENCY_STOP = 6
    SET_COUNTERS = 7
    GET_COUNTERS = 8
    LASER_ON = 9
    PUMP_ON = 10
    VALVE_ON = 11
    BOARD_VERSION = 12


# ----------------------------------------------------------------------------- framing

def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT (poly 0x1021, no reflection, no final xor), table-driven.

    Parameters
    ----------
    data : bytes
    crc : int
        Seed: 0xFFFF for a request, the request's CRC for its reply.
    """
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ byte) & 0xFF]
    return crc


def encode_frame(command: int, payload: bytes = b"") -> tuple[bytes, int]:
    """A request frame and its CRC: ``command``, ``payload``, CRC high byte first."""
    body = bytes([command]) + payload
    crc = crc16_ccitt(body)
    return body + crc.to_bytes(2, "big"), crc


class DobotReplyError(DriverError, ValueError):
    """A reply (or a payload) is short, long or fails its CRC."""


def check_reply(request_crc: int, raw: bytes, payload_size: int) -> bytes:
    """The payload of a reply, after checking its length and its chained CRC.

    Parameters
    ----------
    request_crc : int
        The CRC of the request it answers (the reply's CRC goes on from it).
    raw : bytes
        What came back: payload and two CRC bytes.
    payload_size : int
        Bytes of payload the command answers with.

    Raises
    ------
    DobotReplyError
        The only error any ``raw`` can raise.
    """
    if len(raw) != payload_size + 2:
        raise DobotReplyError(f"{len(raw)} bytes instead of {payload_size + 2}")
    payload = raw[:-2]
    expected = crc16_ccitt(payload, request_crc)
    got = int.from_bytes(raw[-2:], "big")
    if got != expected:
        raise DobotReplyError(f"CRC {got:04x} instead of {expected:04x}")
    return payload


def read_exactly(read: Callable[[int], bytes], size: int, deadline: float,
                 clock: Callable[[], float] = time.monotonic,
                 abort: Callable[[], bool] | None = None) -> bytes:
    """Gather ``size`` bytes from ``read`` (pyserial's, with its short timeout) by ``deadline``.

    Parameters
    ----------
    read : callable
        ``read(n)`` returns at most ``n`` bytes, possibly none (a timeout).
    size : int
        Bytes wanted; never more are asked for, so a later reply stays unread.
    deadline : float
        ``clock()`` time after which whatever came is returned (s); a read begun
        after it is the last, so at least one read is always made.
    clock : callable
        The time (s).
    abort : callable, optional
        Checked before each read: True returns whatever came at once.

    Returns
    -------
    bytes
        ``size`` bytes, or fewer when the deadline passed (or ``abort``) first.
    """
    data = bytearray()
    while len(data) < size and not (abort is not None and abort()):
        # Past the deadline, one last read: a host that was not scheduled until then
        # still takes what the board sent meanwhile instead of calling it silent.
        expired = clock() >= deadline
        data += read(size - len(data))
        if expired:
            break
    return bytes(data)


# ----------------------------------------------------------------------------- slices

def period_wire(steps: int) -> bytes:
    """A joint's 4 bytes in ``CMD_STEPS`` for ``steps`` (>= 0) in one slice.

    The FPGA period ``500000 // steps`` with its byte order reversed, sent high
    byte first (the open-dobot driver's ``stepsToCmdVal``): the period
    little-endian. No steps is the driver's stop value.
    """
    if steps < 0:
        raise ValueError(f"steps must be >= 0, got {steps}")
    if steps == 0:
        return STOP_PERIOD.to_bytes(4, "big")
    return (FPGA_STEP_COEFF // steps).to_bytes(4, "little")


def slice_steps_of_wire(wire: bytes) -> int:
    """Steps the board makes in a slice for a joint's 4 wire bytes (``actualSteps``)."""
    period = int.from_bytes(wire, "little")
    return FPGA_STEP_COEFF // period if period else 0


def gripper_value(width: float, max_width: float) -> int:
    """The gripper servo's set-point for ``width`` (m): 208 closed .. 480 open, linear."""
    lo, hi = GRIPPER_RANGE
    return round(lo + (hi - lo) * min(max(width / max_width, 0.0), 1.0))


def tool_value(angle: float) -> int:
    """The tool servo's set-point for ``angle`` (rad): 0..1024 for 0..180 deg."""
    return round(TOOL_MAX * min(max(math.degrees(angle) / TOOL_MAX_DEG, 0.0), 1.0))


def encode_steps_payload(steps: Sequence[int], gripper: int, tool: int) -> bytes:
    """The 17-byte payload of ``CMD_STEPS`` for one slice.

    Parameters
    ----------
    steps : sequence of 3 int
        Signed motor steps of base, rear arm and forearm in this slice, each at most
        :data:`MAX_EXACT_SLICE_STEPS` in magnitude.
    gripper, tool : int
        Servo set-points (:func:`gripper_value`, :func:`tool_value`).
    """
    control, wire = 0, b""
    for i, (count, sign) in enumerate(zip(steps, COUNTER_SIGNS, strict=True)):
        if abs(count) > MAX_EXACT_SLICE_STEPS:
            raise ValueError(f"{abs(count)} steps in one slice: at most "
                             f"{MAX_EXACT_SLICE_STEPS} are exact")
        wire += period_wire(abs(count))
        if count * sign > 0:
            control |= 1 << i
    return wire + bytes([control]) + gripper.to_bytes(2, "little") + tool.to_bytes(2, "little")


def decode_steps_payload(payload: bytes) -> tuple[tuple[int, int, int], int, int]:
    """Signed steps, gripper and tool of a ``CMD_STEPS`` payload, as the board reads them.

    Raises
    ------
    DobotReplyError
        When ``payload`` is not 17 bytes.
    """
    if len(payload) != 17:
        raise DobotReplyError(f"a CMD_STEPS payload is 17 bytes, not {len(payload)}")
    control = payload[12]
    steps = tuple(sign * (1 if (control >> i) & 1 else -1)
                  * slice_steps_of_wire(payload[4 * i:4 * i + 4])
                  for i, sign in enumerate(COUNTER_SIGNS))
    return (steps, int.from_bytes(payload[13:15], "little"),
            int.from_bytes(payload[15:17], "little"))


def plan_slices(steps: Sequence[int], max_per_slice: Sequence[int]) -> list[tuple[int, ...]]:
    """Split a move into 20 ms slices, no joint above its steps per slice.

    Parameters
    ----------
    steps : sequence of int
        Signed motor steps per joint for the whole move.
    max_per_slice : sequence of int
        The most steps each joint may make in one slice (>= 1).

    Returns
    -------
    list of tuple of int
        As few slices as the fastest-limited joint allows; each joint's steps are
        spread evenly over them (they differ by at most one between slices) and sum
        exactly to ``steps``. Empty when nothing moves.
    """
    if any(cap < 1 for cap in max_per_slice):
        raise ValueError(f"max_per_slice must be >= 1, got {list(max_per_slice)}")
    count = max((-(-abs(s) // cap) for s, cap in zip(steps, max_per_slice, strict=True)),
                default=0)
    return [tuple((s * (k + 1)) // count - (s * k) // count for s in steps)
            for k in range(count)]


@dataclass
class DobotStats:
    """Counters of the link since connection."""

    requests: int = 0             # frames written, resends included
    resends: int = 0              # requests sent again after no or a bad reply
    queue_full: int = 0           # CMD_STEPS (or switches) refused with 0: sent again later
    slices: int = 0               # CMD_STEPS slices queued
    ambiguous: int = 0            # CMD_STEPS resent after no reply: maybe queued twice


_REPLY_SIZE = {
    DobotCommand.READY: 1, DobotCommand.STEPS: 1, DobotCommand.GET_ACCELS: 12,
    DobotCommand.EMERGENCY_STOP: 0, DobotCommand.SET_COUNTERS: 0,
    DobotCommand.GET_COUNTERS: 12, DobotCommand.LASER_ON: 1, DobotCommand.PUMP_ON: 1,
    DobotCommand.VALVE_ON: 1, DobotCommand.BOARD_VERSION: 1,
}


# ----------------------------------------------------------------------------- the driver

class DobotRobot(SerialArm):
    """The Dobot Arm V1.0 on the open-dobot firmware (see the module docstring).

    Parameters
    ----------
    rig : RigSpec
        Three stepper joints: base, rear arm, forearm in ``rig.joints`` order.
    port : str
        Serial port, e.g. ``/dev/ttyACM0``.
    baudrate : int
        115200 for open-dobot.
    timeout_s : float
        How long one reply may take (s); a move may also take twice its duration. A
        request is a fault after ``retries + 1`` tries without a valid reply.
    boot_timeout_s : float
        How long the board may take to answer ``CMD_READY`` after the port opens (s).
    retries : int
        How often a request without a (valid) reply is sent again.
    servo_wait_s : float
        Time a servo takes to travel after its slice ran (s).
    position : mapping of str to float, optional
        Joint positions at connection (rad); default the rig's ``start``.

    Raises
    ------
    RobotLinkError
        When the port cannot be opened.
    RobotError
        When no open-dobot FPGA board answers.
    """

    def __init__(self, rig: RigSpec, port: str, baudrate: int = DEFAULT_BAUDRATE,
                 timeout_s: float = DEFAULT_TIMEOUT_S, *, boot_timeout_s: float = 5.0,
                 retries: int = DEFAULT_RETRIES,
                 servo_wait_s: float = 0.5, position: Mapping[str, float] | None = None):
        if len(rig.joints) != 3:
            raise ValueError(f"open-dobot drives 3 joints, rig {rig.name} has {len(rig.joints)}")
        for value, name in ((timeout_s, "timeout_s"), (boot_timeout_s, "boot_timeout_s"),
                            (servo_wait_s, "servo_wait_s")):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value}")
        super().__init__(rig, port, position)
        self.baudrate = int(baudrate)
        self.timeout_s = float(timeout_s)
        self.boot_timeout_s = float(boot_timeout_s)
        self.retries = int(retries)
        self.servo_wait_s = float(servo_wait_s)
        self.stats = DobotStats()
        self.board_version: int | None = None
        self._spu = tuple(j.steps_per_unit for j in rig.joints)
        self._gripper = GRIPPER_RANGE[1]                 # open
        self._tool = 0
        self._counters = self._steps_of(self.logical)
        self._io = threading.RLock()            # one exchange (request and reply) at a time
        self._tx = threading.RLock()            # one write at a time: frames never interleave
        self._stops = 0
        self._in_flight: tuple[tuple[int, ...], tuple[int, ...]] | None = None
        self._open(_READ_POLL_S)

    # --- the Robot protocol ---------------------------------------------------------------
    def move_joints(self, delta: Mapping[str, float], speed: float = 0.5) -> None:
        """Move joints by ``delta`` (rad, relative) and wait until the board's counters agree.

        Raises
        ------
        RobotLimitError
            When a target leaves the rig's soft limits; nothing is sent.
        RobotStoppedError
            When :meth:`stop` cut the move short (from another thread).
        RobotError
            On a fault (the arm is stopped first).
        """
        self._check_usable()
        self._check_speed(speed)
        self._check_names(delta, "move_joints")
        generation = self._stops
        target = dict(self.logical)
        for name, change in delta.items():
            target[name] = self.logical[name] + float(change)
        steps = [t - c for t, c in zip(self._steps_of(target), self._counters, strict=True)]
        summary = "CMD_STEPS " + " ".join(f"{n}={s:+d}" for n, s in
                                          zip(self.joint_names, steps, strict=True))
        for name in delta:
            self._check_limit(name, target[name], summary)
        caps = [max(1, min(MAX_EXACT_SLICE_STEPS,
                           math.floor(speed * j.max_speed * j.steps_per_unit * SLICE_S)))
                for j in self.rig.joints]
        slices = plan_slices(steps, caps)
        if not slices:
            self.logical = target                  # less than a step: remembered, not sent
            return
        # Each request takes the lock on its own, so stop() can come in between.
        self._check_counters(generation)
        start = self._counters
        expected = tuple(c + s for c, s in zip(start, steps, strict=True))
        self._in_flight = (start, expected)        # where a stop may find the counters
        ambiguous = self.stats.ambiguous
        for piece in slices:
            self._queue_slice(piece, generation)
        self.last_command = summary + f" in {len(slices)} slices"
        queued = min(len(slices), BOARD_QUEUE_SLOTS)
        self._wait_counters(start, expected,
                            time.monotonic() + self.timeout_s + 2 * queued * SLICE_S, generation)
        if self.stats.ambiguous != ambiguous:
            self._check_held(expected, generation)
        self._counters = expected
        self.logical = target
        self._in_flight = None

    def rotate_tool(self, angle: float) -> None:
        """Turn the tool servo to ``angle`` (rad, absolute): a slice without steps."""
        self._check_usable()
        value = tool_value(angle) if math.isfinite(angle) else 0
        command = f"CMD_STEPS tool={value}"
        self._check_tool(angle, command)
        self._servo_slice(self._gripper, value)

    def set_gripper(self, width: float) -> None:
        """Open the gripper to ``width`` (m; 0 closes it): a slice without steps."""
        self._check_usable()
        value = gripper_value(width, self.rig.gripper_max_width) if math.isfinite(width) else 0
        self._check_gripper(width, f"CMD_STEPS gripper={value}")
        self._servo_slice(value, self._tool)

    def stop(self) -> None:
        """Emergency stop (``CMD_EMERGENCY_STOP``), safe from another thread during a move.

        ``0xFF x 20`` and the stop are written first, before anything is read or
        drained. The queue is cleared and the running slice finishes; the driver then
        confirms the stop and reads the counters, so the logical position is where
        the firmware got to, and it stays usable. When the stop cannot be confirmed
        within :data:`STOP_BUDGET_S` (a silent, babbling or vanished port), or the
        counters are not on the way of the move it cut short, the driver is faulted.
        Best effort: problems are logged, not raised, so the error that made the
        caller stop is the one it sees; it returns within :data:`STOP_BUDGET_S` and
        a write, whatever the port does.
        """
        if self._closed:
            return
        self._stops += 1                           # a move in another thread stops asking
        try:
            self._write(RESYNC + encode_frame(DobotCommand.EMERGENCY_STOP)[0],
                        "CMD_EMERGENCY_STOP")
        except RobotError as error:
            _log.warning("%s: emergency stop not sent: %s", self.port, error)
            return
        if self._fault is not None:
            return                                 # sent; a faulted driver reads nothing more
        deadline = time.monotonic() + STOP_BUDGET_S
        if not self._io.acquire(timeout=STOP_BUDGET_S):
            error = self._fail(self._error(RobotTimeoutError, "emergency stop sent, not "
                                           "confirmed: the link stayed busy"))
            _log.warning("%s: %s", self.port, error.reason)
            return
        try:
            self._exchange(DobotCommand.EMERGENCY_STOP, b"", "CMD_EMERGENCY_STOP",
                           repeatable=True, deadline=deadline)
            self._adopt_counters(deadline)
        except RobotError as error:
            _log.warning("%s: emergency stop not confirmed: %s", self.port, error)
        finally:
            self._io.release()

    def close(self) -> None:
        """Close the port (idempotent). Moves already finished; nothing is sent."""
        if self._closed:
            return
        self._closed = True
        self._close_port()

    # --- beyond the protocol --------------------------------------------------------------
    def set_position(self, q: Mapping[str, float]) -> None:
        """Re-zero: declare that joints are at ``q`` (rad); sets the board's counters."""
        self._check_usable()
        self._check_names(q, "set_position")
        target = dict(self.logical)
        target.update({name: float(value) for name, value in q.items()})
        counters = self._steps_of(target)
        command = "CMD_SET_COUNTERS " + " ".join(map(str, counters))
        for name in q:
            self._check_limit(name, target[name], command)
        payload = b"".join(c.to_bytes(4, "big", signed=True) for c in counters)
        with self._io:
            self._request(DobotCommand.SET_COUNTERS, payload, command, repeatable=True)
            self._counters = counters
            self.logical = target

    def counters(self) -> tuple[int, int, int]:
        """The board's step counters (``CMD_GET_COUNTERS``): base, rear arm, forearm."""
        self._check_usable()
        with self._io:
            return self._get_counters()

    def accelerometers(self) -> tuple[int, ...]:
        """The six raw accelerometer readings (``CMD_GET_ACCELS``), int16."""
        self._check_usable()
        with self._io:
            payload = self._request(DobotCommand.GET_ACCELS, b"", "CMD_GET_ACCELS",
                                    repeatable=True)
        return tuple(int.from_bytes(payload[i:i + 2], "big", signed=True) for i in range(0, 12, 2))

    def set_laser(self, on: bool) -> None:
        """Switch the laser (``CMD_LASER_ON``, queued behind the slices)."""
        self._switch(DobotCommand.LASER_ON, on)

    def set_pump(self, on: bool) -> None:
        """Switch the suction pump (``CMD_PUMP_ON``, queued)."""
        self._switch(DobotCommand.PUMP_ON, on)

    def set_valve(self, on: bool) -> None:
        """Open or close the valve (``CMD_VALVE_ON``, queued)."""
        self._switch(DobotCommand.VALVE_ON, on)

    # --- connection -----------------------------------------------------------------------
    def _connect(self) -> None:
        # Writes never block (write_timeout 0): send_whole waits for the port itself.
        # pyserial's own write timeout also fires after every byte went, when the host
        # was not scheduled for that long, which would fault a healthy link. flush
        # (tcdrain) has no timeout, so it is never called.
        try:
            self._write_fd: int | None = self._serial.fileno()
            self._serial.write_timeout = 0
        except (AttributeError, OSError, ValueError):    # no fileno (not POSIX)
            self._write_fd = None
            self._serial.write_timeout = _WRITE_TIMEOUT_S
        # The board resets as the port opens: ask until it answers, within boot_timeout_s.
        deadline = time.monotonic() + self.boot_timeout_s
        frame, crc = encode_frame(DobotCommand.READY)
        while True:
            self._resync()
            self._write(frame, "CMD_READY")
            raw = self._read_exact(3, min(time.monotonic() + min(self.timeout_s, 0.25),
                                          deadline))
            try:
                if check_reply(crc, raw, 1) == bytes([READY_MAGIC]):
                    break
            except DobotReplyError:
                pass
            if time.monotonic() >= deadline:
                raise self._error(RobotTimeoutError, f"no answer to CMD_READY within "
                                  f"{self.boot_timeout_s:g} s: is it a Dobot with the "
                                  f"open-dobot firmware at {self.baudrate} baud?")
        self._drain(BOOT_QUIET_S)                  # answers to READYs sent during the boot
        ready = self._request(DobotCommand.READY, b"", "CMD_READY", repeatable=True)
        if ready != bytes([READY_MAGIC]):
            raise self._error(RobotProtocolError, f"CMD_READY answered {ready.hex()}")
        version = self._request(DobotCommand.BOARD_VERSION, b"", "CMD_BOARD_VERSION",
                                repeatable=True)[0]
        self.board_version = version
        if version != BOARD_FPGA:
            raise self._error(FirmwareError, f"board version {version}: only the FPGA board "
                              "(0) is supported, not the RAMPS port of open-dobot")
        counters = self._counters
        self._request(DobotCommand.SET_COUNTERS,
                      b"".join(c.to_bytes(4, "big", signed=True) for c in counters),
                      "CMD_SET_COUNTERS " + " ".join(map(str, counters)), repeatable=True)

    # --- requests -------------------------------------------------------------------------
    def _request(self, command: DobotCommand, payload: bytes, text: str, *,
                 repeatable: bool, generation: int | None = None,
                 deadline: float | None = None) -> bytes:
        """Send one frame, return the reply's payload; resend on silence.

        ``repeatable`` commands (queries, switches, stops) are also sent again after
        a garbled reply; for the others a garbled reply is a fault. With
        ``generation``, a :meth:`stop` since then raises before anything is sent, and
        cuts the wait for a reply short. With ``deadline`` (monotonic s), no try
        goes on past it.
        """
        with self._io:
            if generation is not None:
                self._check_stop(generation)
            return self._exchange(command, payload, text, repeatable, generation, deadline)

    def _exchange(self, command: DobotCommand, payload: bytes, text: str, repeatable: bool,
                  generation: int | None = None, deadline: float | None = None) -> bytes:
        frame, crc = encode_frame(command, payload)
        size = _REPLY_SIZE[command]
        stopped = None if generation is None else (lambda: self._stops != generation)
        tries = 0
        for attempt in range(self.retries + 1):
            if attempt:
                if generation is not None:
                    self._check_stop(generation)
                if deadline is not None and time.monotonic() >= deadline:
                    break
                self.stats.resends += 1
                if command == DobotCommand.STEPS:
                    self.stats.ambiguous += 1      # no reply: taken, or not, or twice?
                self._resync(deadline)
            self._drain(0.0)
            self._write(frame, text)
            tries += 1
            read_deadline = time.monotonic() + self.timeout_s
            if deadline is not None:
                read_deadline = min(read_deadline, deadline)
            raw = self._read_exact(size + 2, read_deadline, stopped)
            if generation is not None and len(raw) < size + 2:
                self._check_stop(generation)       # the wait was cut short by stop()
            try:
                return check_reply(crc, raw, size)
            except DobotReplyError as error:
                if raw and not repeatable:
                    raise self._fail(self._error(
                        RobotProtocolError, f"garbled reply {raw.hex()} ({error}): whether "
                        "the board took the command is unknown")) from None
                _log.debug("%s: %s: %s (try %d)", self.port, text, error, attempt + 1)
        raise self._fail(self._error(RobotTimeoutError, f"no valid reply in {tries} tries "
                                     f"of {self.timeout_s:g} s"))

    def _queue_slice(self, piece: Sequence[int], generation: int) -> None:
        """Queue one slice; while the queue is full, send it again a slice time later.

        A full queue frees a slot every 20 ms; one that stays full for ``timeout_s``
        and a few slices more means the board stopped running slices: a fault. The
        lock is taken per request, never across the waits, so :meth:`stop` gets in.
        """
        payload = encode_steps_payload(piece, self._gripper, self._tool)
        text = ("CMD_STEPS " + " ".join(f"{n}={s:+d}" for n, s in
                                        zip(self.joint_names, piece, strict=True))
                + f" gripper={self._gripper} tool={self._tool}")
        deadline = time.monotonic() + self.timeout_s + 4 * SLICE_S
        while True:
            if self._request(DobotCommand.STEPS, payload, text, repeatable=False,
                             generation=generation)[0]:
                self.stats.slices += 1
                return
            self.stats.queue_full += 1
            if time.monotonic() >= deadline:
                raise self._fail(self._error(RobotTimeoutError, "the board's queue stayed "
                                             "full: it runs no slices"))
            time.sleep(SLICE_S)

    def _servo_slice(self, gripper: int, tool: int) -> None:
        generation = self._stops
        self._gripper, self._tool = gripper, tool
        self._queue_slice((0, 0, 0), generation)
        time.sleep(2 * SLICE_S + self.servo_wait_s)

    def _switch(self, command: DobotCommand, on: bool) -> None:
        self._check_usable()
        text = f"CMD_{command.name} {int(bool(on))}"
        generation = self._stops
        deadline = time.monotonic() + self.timeout_s + 4 * SLICE_S
        while not self._request(command, bytes([int(bool(on))]), text, repeatable=True,
                                generation=generation)[0]:
            self.stats.queue_full += 1
            if time.monotonic() >= deadline:
                raise self._fail(self._error(RobotTimeoutError, "the board's queue "
                                             "stayed full"))
            time.sleep(SLICE_S)

    def _get_counters(self, generation: int | None = None,
                      deadline: float | None = None) -> tuple[int, int, int]:
        payload = self._request(DobotCommand.GET_COUNTERS, b"", "CMD_GET_COUNTERS",
                                repeatable=True, generation=generation, deadline=deadline)
        return tuple(int.from_bytes(payload[i:i + 4], "big", signed=True) for i in (0, 4, 8))

    def _check_counters(self, generation: int) -> None:
        """The board's counters must be where the driver left them, or the board reset."""
        counters = self._get_counters(generation)
        if counters != self._counters:
            raise self._fail(self._error(
                RobotProtocolError, f"the board's step counters are {counters}, not "
                f"{self._counters}: it reset or steps were queued twice; position lost"))

    def _wait_counters(self, start: tuple[int, ...], expected: tuple[int, ...],
                       deadline: float, generation: int) -> None:
        """Until the counters reach ``expected``; they may only move from ``start`` towards it.

        Every slice of a move turns each joint the same way, so counters off the way
        from ``start`` to ``expected`` mean a slice ran twice or the board reset.
        """
        while True:
            counters = self._get_counters(generation)
            if counters == expected:
                return
            if not _on_the_way(counters, start, expected):
                raise self._fail(self._error(
                    RobotProtocolError, f"the board's step counters {counters} left the way "
                    f"from {start} to {expected}: a slice ran twice or the board reset; "
                    "position lost"))
            if time.monotonic() >= deadline:
                raise self._fail(self._error(
                    RobotTimeoutError, f"the move did not finish in time: counters at "
                    f"{counters}, expected {expected} (a slice the board acknowledged and "
                    "did not run, or is the arm halted?)"))
            time.sleep(SLICE_S)

    def _check_held(self, expected: tuple[int, ...], generation: int) -> None:
        """After a resent slice: the counters must stay at ``expected`` a few slices.

        A slice whose reply was lost ran and was sent again, so it may be queued
        twice; the counters then pass ``expected`` one slice early and go on.
        """
        time.sleep(AMBIGUOUS_CHECK_SLICES * SLICE_S)
        counters = self._get_counters(generation)
        if counters != expected:
            raise self._fail(self._error(
                RobotProtocolError, f"the board's step counters went on from {expected} to "
                f"{counters}: a resent slice ran twice; position lost"))

    def _adopt_counters(self, deadline: float) -> None:
        """After a stop: wait for the counters to settle and take them as the position.

        The slice that was running finishes (within 20 ms on the board); the counters
        count as settled once they stay put for :data:`STOP_SETTLE_SLICES` slices.
        They must be where the driver left them or on the way of the move the stop
        cut short: anything else is a reset, and a fault.
        """
        now, still = self._get_counters(deadline=deadline), 0
        while still < STOP_SETTLE_SLICES:
            if time.monotonic() + SLICE_S >= deadline:
                raise self._fail(self._error(
                    RobotTimeoutError, f"the counters did not settle within "
                    f"{STOP_BUDGET_S:g} s of the stop (last {now}); position unknown"))
            time.sleep(SLICE_S)
            last, now = now, self._get_counters(deadline=deadline)
            still = still + 1 if now == last else 0
        flight, self._in_flight = self._in_flight, None
        if now == self._counters:
            return
        if flight is None or not _on_the_way(now, *flight):
            way = "" if flight is None else f" nor on the way from {flight[0]} to {flight[1]}"
            raise self._fail(self._error(
                RobotProtocolError, f"after the stop the board's step counters are {now}, "
                f"not {self._counters}{way}: it reset; position lost"))
        self._counters = now                       # something ran: adopt where it got to
        self.logical = {name: count / spu for name, count, spu
                        in zip(self.joint_names, now, self._spu, strict=True)}

    def _check_stop(self, generation: int) -> None:
        if self._stops != generation:
            raise self._error(RobotStoppedError, "the move was cut short by stop(); the "
                              "position is where the board's counters got to")

    def _steps_of(self, q: Mapping[str, float]) -> tuple[int, int, int]:
        return tuple(round(q[name] * spu) for name, spu in zip(self.joint_names, self._spu,
                                                                strict=True))

    # --- bytes ----------------------------------------------------------------------------
    def _write(self, data: bytes, text: str | None = None) -> None:
        """Write ``data`` whole (never interleaved with another thread's frame)."""
        if text is not None:
            self.last_command = text
        self.stats.requests += 1
        with self._tx:
            try:
                send_whole(self._serial, self._write_fd, data,
                           time.monotonic() + _WRITE_TIMEOUT_S)
            except _link_errors() as error:
                raise self._fail(self._error(RobotLinkError, f"the serial link failed: "
                                             f"{error}")) from None

    def _read_exact(self, size: int, deadline: float,
                    abort: Callable[[], bool] | None = None) -> bytes:
        """Up to ``size`` bytes, whatever came by ``deadline`` (or until ``abort()``)."""
        try:
            return read_exactly(self._serial.read, size, deadline, abort=abort)
        except _link_errors() as error:
            raise self._fail(self._error(RobotLinkError, f"the serial link failed: "
                                         f"{error}")) from None

    def _drain(self, quiet_s: float, deadline: float | None = None) -> None:
        """Drop what the board sent unasked, reading until ``quiet_s`` of silence.

        A board still sending after :data:`DRAIN_LIMIT_S` (or ``deadline``) babbles,
        which is a fault: bytes in two reads begun after the limit. One such read is
        not enough: a host that was not scheduled for a while reads everything that
        came meanwhile (a late reply, say) at once, past the limit, and a healthy
        board then falls silent. So the drain ends at most ``quiet_s`` and two reads
        after the limit, whatever comes.
        """
        try:
            self._serial.reset_input_buffer()
            if quiet_s <= 0:
                return
            began = now = time.monotonic()
            limit = now + DRAIN_LIMIT_S if deadline is None else min(now + DRAIN_LIMIT_S,
                                                                     deadline)
            quiet_until, dropped, late_reads = now + quiet_s, 0, 0
            while now < quiet_until:
                late = now >= limit
                chunk = self._serial.read(_DRAIN_CHUNK)
                now = time.monotonic()
                if not chunk:
                    continue
                dropped += len(chunk)
                quiet_until = now + quiet_s        # silence starts again after each byte
                late_reads += late
                if late_reads >= 2:
                    raise self._fail(self._error(
                        RobotProtocolError, f"the board keeps sending unasked ({dropped} "
                        f"bytes in {now - began:.2f} s): the line babbles"))
        except _link_errors() as error:
            raise self._fail(self._error(RobotLinkError, f"the serial link failed: {error}")
                             ) from None

    def _resync(self, deadline: float | None = None) -> None:
        """20 x 0xFF: finish whatever partial frame the board holds; drop the rest."""
        self._write(RESYNC)
        self._drain(RESYNC_QUIET_S, deadline)

    def _emergency_stop_on_fault(self) -> None:
        if self._closed:
            return
        frame, _ = encode_frame(DobotCommand.EMERGENCY_STOP)
        with self._tx:
            send_whole(self._serial, self._write_fd, RESYNC + frame,
                       time.monotonic() + _WRITE_TIMEOUT_S)


def _on_the_way(counters: Sequence[int], start: Sequence[int], end: Sequence[int]) -> bool:
    """Whether every counter lies between its ``start`` and ``end`` (both included)."""
    return all(min(s, e) <= c <= max(s, e) for c, s, e in zip(counters, start, end, strict=True))


def _link_errors() -> tuple[type[BaseException], ...]:
    """What pyserial and the tty layer raise when the port fails or vanishes."""
    import serial

    errors: tuple[type[BaseException], ...] = (serial.SerialException, OSError)
    try:
        import termios
    except ImportError:                          # not POSIX
        return errors
    return (*errors, termios.error)
