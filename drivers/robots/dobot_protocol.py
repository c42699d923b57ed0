"""The open-dobot firmware's wire protocol (FPGA board, firmware 1.2.2): frames, CRC, slices.

Pure functions and constants, no port, written from the firmware (``dobot.h``) as
:class:`drivers.sim.firmware.FakeOpenDobot` implements it:

- A request is a command byte (:class:`DobotCommand`), a big-endian payload, and
  the CRC-16/CCITT (poly 0x1021, init 0xFFFF, no reflection) of both, high byte
  first. A reply is its payload (:data:`REPLY_SIZE` bytes) and a CRC that goes on
  from the request's CRC over the reply's bytes; a reply without payload is the
  request's CRC echoed. The board drops a frame with a bad CRC silently;
  :data:`RESYNC` finishes any partial frame it holds (a frame written right
  behind it may be dropped with it: :mod:`drivers.robots.dobot_link`).
- ``CMD_STEPS`` queues one 20 ms slice (:data:`SLICE_S`): per joint the FPGA's
  period ``500000 // steps``, a direction byte, and the gripper and tool servo
  set-points (gripper 208 closed .. 480 open, tool 0..1024 for 0..180 deg, both
  16-bit little-endian). Every step count up to :data:`MAX_EXACT_SLICE_STEPS`
  survives the period's round trip exactly. The board queues
  :data:`BOARD_QUEUE_SLOTS` slices and answers 0 when its queue is full.
- Firmware 1.2.2 (the release users flash; its ``CMD_QUEUE_SIZE`` is 200, the
  newest open-dobot has 100 and a command 13) counts each slice's steps with the
  direction byte of the slice the Mega sent *before* it whenever the FPGA frame
  after it carries no slice (``writeSpiRest`` does not move its record of the
  directions on), and its idle frames carry the servo set-points of the last
  ``CMD_STEPS`` it received with their two bytes swapped. :func:`move_control`
  and :func:`idle_servo_value` are what a host needs to stay exact on it.
"""

from __future__ import annotations

import binascii
import enum
import math
from collections.abc import Sequence

from drivers.errors import DriverError

__all__ = [
    "DobotCommand", "DobotReplyError", "REPLY_SIZE", "check_reply", "crc16_ccitt",
    "decode_steps_payload", "encode_frame", "encode_steps_payload", "gripper_value",
    "idle_servo_value", "move_control", "period_wire", "plan_slices", "slice_steps_of_wire",
    "tool_value",
]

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
BOARD_QUEUE_SLOTS = 199           # CMD_QUEUE_SIZE 200, a ring buffer with one slot free
COUNTER_SIGNS = (1, 1, -1)        # a set direction bit means +steps for base, rear; - forearm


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

def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT (poly 0x1021, no reflection, no final xor) of ``data``.

    Parameters
    ----------
    data : bytes
    crc : int
        Seed (16 bits): 0xFFFF for a request, the request's CRC for its reply.
    """
    return binascii.crc_hqx(data, crc)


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


def move_control(steps: Sequence[int], previous: int | None) -> int:
    """The direction byte for every slice of a move of ``steps`` (signed, per joint).

    A moving joint's bit follows the sign of its steps (:data:`COUNTER_SIGNS`); a
    joint that does not move keeps its bit from ``previous`` (0 when unknown), so
    that one byte serves all of a move's slices, its empty ones included.
    """
    control = 0
    for i, (count, sign) in enumerate(zip(steps, COUNTER_SIGNS, strict=True)):
        bit = count * sign > 0 if count else previous is not None and (previous >> i) & 1
        control |= int(bit) << i
    return control


def idle_servo_value(value: int) -> int:
    """The set-point to send so that the board's idle frames carry ``value`` (16 bits).

    Firmware 1.2.2 keeps a received ``CMD_STEPS``'s servo values and writes them
    high byte first in its idle frames (``writeSpiRest``), while the slices' own
    frames carry them as received, low byte first: sending the value byte-swapped
    puts ``value`` in every idle frame that follows.
    """
    return ((value & 0xFF) << 8) | (value >> 8 & 0xFF)


def encode_steps_payload(steps: Sequence[int], gripper: int, tool: int,
                         control: int | None = None) -> bytes:
    """The 17-byte payload of ``CMD_STEPS`` for one slice.

    Parameters
    ----------
    steps : sequence of 3 int
        Signed motor steps of base, rear arm and forearm in this slice, each at most
        :data:`MAX_EXACT_SLICE_STEPS` in magnitude.
    gripper, tool : int
        Servo set-points (:func:`gripper_value`, :func:`tool_value`), 16 bits.
    control : int, optional
        The direction byte (:func:`move_control`); by default the steps' own signs,
        0 for a joint without steps. It must agree with every joint that steps.
    """
    own = move_control(steps, None)
    if control is None:
        control = own
    moving = sum(1 << i for i, count in enumerate(steps) if count)
    if (control ^ own) & moving or not 0 <= control <= 7:
        raise ValueError(f"direction byte {control:#x} disagrees with steps {list(steps)}")
    wire = b""
    for count in steps:
        if abs(count) > MAX_EXACT_SLICE_STEPS:
            raise ValueError(f"{abs(count)} steps in one slice: at most "
                             f"{MAX_EXACT_SLICE_STEPS} are exact")
        wire += period_wire(abs(count))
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


REPLY_SIZE = {                    # bytes of payload each command answers with
    DobotCommand.READY: 1, DobotCommand.STEPS: 1, DobotCommand.GET_ACCELS: 12,
    DobotCommand.EMERGENCY_STOP: 0, DobotCommand.SET_COUNTERS: 0,
    DobotCommand.GET_COUNTERS: 12, DobotCommand.LASER_ON: 1, DobotCommand.PUMP_ON: 1,
    DobotCommand.VALVE_ON: 1, DobotCommand.BOARD_VERSION: 1,
}
