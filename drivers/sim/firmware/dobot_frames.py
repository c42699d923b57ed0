"""The open-dobot wire format (FPGA board, firmware 1.2.2): commands, frames, CRC.

A frame is a command byte, a payload, and the CRC-16/CCITT of the command byte
and payload, high byte first (poly 0x1021, init 0xFFFF, no reflection: see
:func:`crc16_ccitt`). A reply's CRC goes on from the request's CRC, over the
reply's bytes, so one CRC covers both (:func:`reply`). A reply with no payload
is just the request's CRC echoed back (:func:`ack`).

==  ===========================  ========  =================================  ==============
id  command                      request   payload                            reply payload
==  ===========================  ========  =================================  ==============
0   CMD_READY                    3 B       none                               ``0x40``
1   CMD_STEPS                    20 B      j1 j2 j3 (4 B), control (1 B),     1 = queued,
                                           gripper (2 B), tool (2 B)          0 = queue full
2   CMD_EXEC_QUEUE               3 B       none; CRC not checked              no reply
3   CMD_GET_ACCELS               3 B       none                               6 x int16, BE
4   CMD_SWITCH_TO_ACCEL_REPORT.  3 B       as CMD_GET_ACCELS                  6 x int16, BE
5   CMD_CALIBRATE_JOINT          13 B      fwd (4), back (4), pin, control    none
6   CMD_EMERGENCY_STOP           3 B       none                               none
7   CMD_SET_COUNTERS             15 B      base, rear, fore: int32 BE         none
8   CMD_GET_COUNTERS             3 B       none                               3 x int32, BE
9   CMD_LASER_ON                 4 B       on (1 B)                           1 = queued
10  CMD_PUMP_ON                  4 B       on (1 B)                           1 = queued
11  CMD_VALVE_ON                 4 B       on (1 B)                           1 = queued
12  CMD_BOARD_VERSION            3 B       none                               0 (FPGA)
==  ===========================  ========  =================================  ==============

``CMD_STEPS`` (:func:`decode_steps`): each joint's 4 bytes are the open-dobot
driver's ``stepsToCmdVal``: the FPGA period ``500000 // steps`` with its byte
order reversed, then sent high byte first. So the wire holds the period
little-endian, 0 (or the stop value ``0x0242f000``) means no steps, and a slice
makes ``500000 // period`` steps, the driver's ``actualSteps``. Control bits 0,
1, 2 give the directions of base, rear arm and forearm. The firmware's counters
count a set bit as +steps for base and rear arm and as -steps for the forearm.
Gripper and tool are 16-bit values the driver also byte-reverses, so they are
little-endian on the wire.

Below the wire format, what the fake board queues and sends its FPGA
(:class:`Slice`, :class:`Switch`, :class:`Sent`, :class:`Calibration`,
:class:`Frame`).

This is the fake's own reading of the protocol, written apart from the driver
in :mod:`drivers.robots.dobot` so that the fake does not share the driver's bugs.
"""

from __future__ import annotations

import binascii
import enum
from dataclasses import dataclass

FPGA_STEP_COEFF = 500000        # open-dobot driver: FPGA period = coeff // steps per slice
READY_MAGIC = 0x40              # CMD_READY's answer
BOARD_FPGA = 0                  # CMD_BOARD_VERSION's answer for the FPGA board
_COUNTER_SIGNS = (1, 1, -1)     # a set direction bit counts + for base, rear arm; - for forearm


class OpenDobotCommand(enum.IntEnum):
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


FRAME_LENGTH = {   # whole request, command byte and CRC included
    OpenDobotCommand.READY: 3, OpenDobotCommand.STEPS: 20, OpenDobotCommand.EXEC_QUEUE: 3,
    OpenDobotCommand.GET_ACCELS: 3, OpenDobotCommand.SWITCH_TO_ACCEL_REPORT_MODE: 3,
    OpenDobotCommand.CALIBRATE_JOINT: 13, OpenDobotCommand.EMERGENCY_STOP: 3,
    OpenDobotCommand.SET_COUNTERS: 15, OpenDobotCommand.GET_COUNTERS: 3,
    OpenDobotCommand.LASER_ON: 4, OpenDobotCommand.PUMP_ON: 4, OpenDobotCommand.VALVE_ON: 4,
    OpenDobotCommand.BOARD_VERSION: 3,
}


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT as open-dobot computes it (poly 0x1021, no reflection, no final xor).

    This is the standard library's :func:`binascii.crc_hqx`, the same CRC.

    Parameters
    ----------
    data : bytes
    crc : int
        Seed: 0xFFFF for a request, the request's CRC for the reply to it.

    Returns
    -------
    int
        The 16-bit CRC.
    """
    return binascii.crc_hqx(data, crc)


def checked_crc(frame: bytes) -> int | None:
    """The CRC of a whole request frame's command byte and payload; None when it is bad."""
    crc = crc16_ccitt(frame[:-2])
    return crc if crc == int.from_bytes(frame[-2:], "big") else None


def reply(payload: bytes, request_crc: int) -> bytes:
    """A reply: ``payload`` and the CRC continued from the request's over it."""
    return payload + crc16_ccitt(payload, request_crc).to_bytes(2, "big")


def ack(request_crc: int) -> bytes:
    """The reply without payload: the request's CRC echoed back."""
    return request_crc.to_bytes(2, "big")


def steps_of_period(wire: bytes) -> int:
    """Steps in one slice from a joint's 4 wire bytes (the FPGA period, little-endian)."""
    period = int.from_bytes(wire, "little")
    return FPGA_STEP_COEFF // period if period else 0


def decode_steps(body: bytes) -> tuple[tuple[int, ...], int, int]:
    """A ``CMD_STEPS`` frame without its CRC, read as the firmware reads it.

    Returns
    -------
    steps : tuple of int
        Signed steps of base, rear arm and forearm in this slice, as the counters
        count them.
    gripper : int
        The gripper servo's set-point (208 closed .. 480 open).
    tool : int
        The tool servo's set-point (0 .. 1024 for 0 .. 180 deg).
    """
    control = body[13]
    steps = tuple(
        sign * (1 if (control >> i) & 1 else -1) * steps_of_period(body[1 + 4 * i:5 + 4 * i])
        for i, sign in enumerate(_COUNTER_SIGNS))
    return steps, int.from_bytes(body[14:16], "little"), int.from_bytes(body[16:18], "little")


def decode_slice(body: bytes) -> tuple[tuple[int, ...], int, int, int]:
    """A ``CMD_STEPS`` frame without its CRC as the FPGA takes it.

    Returns
    -------
    counts : tuple of int
        Unsigned steps of base, rear arm and forearm in this slice.
    control : int
        The direction byte (bit i set: joint i runs the way a set bit means).
    gripper, tool : int
        The servo set-points as received, little-endian (16 bits each).
    """
    counts = tuple(steps_of_period(body[1 + 4 * i:5 + 4 * i]) for i in range(3))
    return (counts, body[13], int.from_bytes(body[14:16], "little"),
            int.from_bytes(body[16:18], "little"))


def signed_counts(counts: tuple[int, ...], control: int) -> tuple[int, ...]:
    """``counts`` signed as the firmware's counters count them under direction byte ``control``."""
    return tuple(sign * (1 if (control >> i) & 1 else -1) * count
                 for i, (count, sign) in enumerate(zip(counts, _COUNTER_SIGNS, strict=True)))


def swap16(value: int) -> int:
    """``value`` (16 bits) with its two bytes swapped: how 1.2.2's idle frames carry servos."""
    return ((value & 0xFF) << 8) | (value >> 8 & 0xFF)


def decode_counters(body: bytes) -> list[int]:
    """The three int32 counters of a ``CMD_SET_COUNTERS`` frame without its CRC."""
    return [int.from_bytes(body[1 + 4 * i:5 + 4 * i], "big", signed=True) for i in range(3)]


def encode_counters(counters: list[int]) -> bytes:
    """``CMD_GET_COUNTERS``'s payload: the counters as int32, big-endian."""
    return b"".join((c & 0xFFFFFFFF).to_bytes(4, "big") for c in counters)



CALIBRATION_PINS = 13           # 1.2.2 starts its calibrator for a pin below this (see below)
NO_CALIBRATION = ()             # decode_calibration: acknowledged, the calibrator not started


def decode_calibration(body: bytes, servos: tuple[int, int]) -> Calibration | tuple | None:
    """A ``CMD_CALIBRATE_JOINT`` frame without its CRC, as 1.2.2's ``Calibrator::start``.

    Parameters
    ----------
    body : bytes
        Command byte, forward period (4 B), back period (4 B), pin, control.
    servos : tuple of int
        The gripper and tool values of the last ``CMD_STEPS`` (``currGripper``...):
        the calibrator's slices carry them as they are.

    Returns
    -------
    None
        Joint 3 (control bits 0-1): refused, no reply.
    NO_CALIBRATION
        A pin of :data:`CALIBRATION_PINS` or more: the firmware checks the pin
        against ``sizeof(calibrationPins) / 3`` (40 bytes / 3), acknowledges, and
        starts nothing.
    Calibration
        Its forward and back slices, and whether a low pin counts as hit
        (control bit 4). The forward slice runs the joint the way control bit 2
        says; the back slice's direction byte is always 0, as 1.2.2 computes it
        (``(~control & 0x04) >> (5 - joint)``).
    """
    pin, control = body[9], body[10]
    joint = control & 0x03
    if joint == 3:
        return None
    if pin >= CALIBRATION_PINS:
        return NO_CALIBRATION
    forward, back = [0, 0, 0], [0, 0, 0]
    forward[joint] = steps_of_period(body[1:5])
    back[joint] = steps_of_period(body[5:9])
    return Calibration(Slice(tuple(forward), (control & 0x04) >> (2 - joint), *servos),
                       Slice(tuple(back), 0, *servos), bool(control >> 4 & 1))


# ----------------------------------------------------------------------------- the board's queue

@dataclass(frozen=True)
class Slice:
    """One queued 20 ms slice: signed steps per joint and the servo set-points."""

    counts: tuple[int, ...]       # unsigned steps per joint
    control: int                  # direction byte
    gripper: int
    tool: int

    @property
    def steps(self) -> tuple[int, ...]:
        """Signed steps, as its own direction byte turns the joints."""
        return signed_counts(self.counts, self.control)


@dataclass(frozen=True)
class Switch:
    """A queued laser, pump or valve command."""

    name: str
    on: bool


@dataclass
class Sent:
    """A slice the Mega sent the FPGA: reported two frames later, if the arm made it."""

    counts: tuple[int, ...]
    made: bool = False


@dataclass(frozen=True)
class Calibration:
    """1.2.2's calibrator (``calibrator.cpp``): the slice it sends every frame until stopped."""

    forward: Slice
    back: Slice
    inverted: bool                # pinMode: a low pin is "hit"


@dataclass(frozen=True)
class Frame:
    """What one FPGA frame carried: a slice, an idle frame, or nothing (a switch ran)."""

    piece: Slice | None = None
    sent: Sent | None = None
    settle: bool = True
    idle: tuple[int, int] | None = None     # an idle frame's servo values
