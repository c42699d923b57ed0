"""Fake firmware on a pseudo-terminal: Marlin 2.x in joint space and open-dobot.

Each fake serves one pseudo-terminal from background threads and drives a
:class:`~drivers.sim.arm.SimArm`. A serial driver opens :attr:`port` exactly as it
would open a board, ``serial.Serial(fw.port, 115200, timeout=...)``; the baud rate
is accepted and ignored.

Like an Arduino with auto-reset, the fake *boots* each time a host opens the
port, as a real board does on its DTR pulse. inotify on the pty sees every
open; without it, the fake watches for the end of the master's hang-up, which a
very quick reopen can slip past. A boot waits ``boot_delay_s``, forgets the
queues, line numbers and position belief, and starts again from the joints'
``start`` positions. Bytes the host sends during the boot wait are kept and
read after it. ``reset_on_connect=False`` gives a board without auto-reset,
which boots once, at the first connection. An arm that was halted stays halted
across boots: :meth:`SimArm.halt` latches in the simulation.

``time_scale`` is the wall-clock time the board takes per simulated second:
1.0 paces motion like a real board, 0 runs it as fast as the physics allows.
Either way, each planner block or open-dobot slice is given to the arm as one
:meth:`~drivers.sim.arm.SimArm.move_steps` call, once its wall-clock time has
passed. The physics therefore runs a move at the end of its wall-clock window,
and a move that is cancelled (M112, CMD_EMERGENCY_STOP, a reboot) before then
does not happen at all.

FakeMarlin: the configuration it fakes
--------------------------------------
Marlin 2.1 on a RAMPS 1.4, configured in joint space, no kinematics:

======  =================  =====  ===========================================
axis    joint              unit   motor steps per unit
======  =================  =====  ===========================================
X       ``arm.joints[0]``  deg    ``steps_per_unit`` x pi / 180 (VICRA: shoulder)
Y       ``arm.joints[1]``  deg    ``steps_per_unit`` x pi / 180 (VICRA: elbow)
Z       ``arm.joints[2]``  mm     ``steps_per_unit`` / 1000 (VICRA: z)
======  =================  =====  ===========================================

Any joint in rad is an axis in degrees, any joint in m an axis in mm.

- Position: Marlin's float logical position, starting at each joint's
  ``start``. A move's steps are the rounded absolute step target minus the
  planned step position, so rounding never accumulates.
- Feed rate: ``F`` in units/min, modal, default 1500 (Marlin's 25 units/s). A
  block lasts the Euclidean length of the move in mixed units (deg and mm, as
  Marlin computes it) over the feed rate, stretched so no axis exceeds its
  maximum feed rate: ``M203`` (units/s), by default 3 x the joint's pull-out
  ``max_speed``. Faster than pull-out is allowed on purpose: too-fast moves lose
  steps inside the simulation, as they do on a real board. No acceleration
  planning here: the simulated stepper ramps each block itself.
- Planner: ``BLOCK_BUFFER_SIZE`` 16, a ring buffer that keeps one slot free,
  so 15 blocks, the one running included. ``G0``/``G1`` answer ``ok`` once
  queued. With the buffer full, the ``ok`` waits until a slot frees: that is
  Marlin's back-pressure.
- Soft endstops on the logical position: a move naming an axis whose target
  leaves ``joint.limits`` is refused with ``Error:Move out of range: X 130.00``
  and ``ok``. Nothing moves and the position stays. Marlin would clip; this rig
  wants refusal. ``G92`` moves the logical position, and the limits go with it.
- Host protocol: optional ``N<n> ... *<checksum>`` (XOR of every byte before
  ``*``), ``M110 N<n>``, ``Error:...`` + ``Resend: <n>`` + ``ok`` for a bad
  checksum, a line out of sequence, a numbered line without checksum, or a
  checksum without a line number. Comments after ``;`` are dropped before the
  checksum is checked, as in Marlin. A line longer than ``MAX_CMD_SIZE`` (96)
  is cut to 95 characters. Bytes are read as Latin-1, so no input can fail to
  decode. Unknown commands answer ``echo:Unknown command: "<cmd>"`` and ``ok``.
- Keepalive: while a command waits (full buffer, ``M400``, ``G4``, ``G92``,
  ``M84``), ``echo:busy: processing`` is printed every ``M113`` seconds, 2 by
  default, in wall-clock time.
- Emergency parser: ``M112`` acts the moment its line arrives, even while
  another command waits. It halts the arm and prints
  ``Error:Printer halted. kill() called!``. From then on every line is answered
  with that error and no ``ok`` (a killed Marlin never sends ``ok`` again).

Commands: ``G0``/``G1`` X Y Z F, ``G4`` P(ms)/S(s) (waits for the planner,
then dwells; the arm holds still while simulated time passes), ``G90``/``G91``,
``G92`` (waits for the planner, then sets the logical position and the step
counts, no motion), ``M17`` (accepted), ``M18``/``M84`` (wait for the planner
and accepted: a simulated motor keeps its holding torque, so disabling loses
no position), ``M84 S<s>`` (inactivity timeout, accepted), ``M110``, ``M112``,
``M113 S<s>``, ``M114`` (``X:.. Y:.. Z:.. E:0.00 Count X:.. Y:.. Z:..``; the
position is the planned one and the counts are the steps done), ``M115``,
``M203`` (set or report), ``M280 P0 S<deg>`` (tool servo, 0..180 deg,
:meth:`SimArm.set_tool`), ``M280 P1 S<deg>`` (gripper servo: S0 closed, S180
fully open, width linear), ``M400``. Servo angles are whole degrees, as
Marlin's ``value_int`` reads them. ``M280`` acts at once and does not wait for
queued moves (send ``M400`` first). ``G28`` is not configured: the rig has no
endstops.

FakeOpenDobot: the open-dobot protocol (FPGA board, firmware 1.2)
----------------------------------------------------------------
A frame is a command byte, a payload, and the CRC-16/CCITT of the command byte
and payload, high byte first (poly 0x1021, init 0xFFFF, no reflection: see
:func:`crc16_ccitt`). A reply's CRC goes on from the request's CRC, over the
reply's bytes, so one CRC covers both. A reply with no payload is just the
request's CRC echoed back.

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

- Parsing is byte by byte, as in the firmware: a first byte above 12 is dropped
  at once. Otherwise bytes are gathered until the command's length is reached.
  There is no timeout. A bad CRC drops the whole frame silently: no reply, so
  the host times out and resends. To resynchronise after line noise, a host
  sends 20 bytes of ``0xFF``: they complete any partial frame (at most 19 bytes
  short), which then fails its CRC, and every ``0xFF`` after it is dropped as an
  invalid command byte.
- ``CMD_STEPS`` queues one 20 ms slice. Each joint's 4 bytes are the open-dobot
  driver's ``stepsToCmdVal``: the FPGA period ``500000 // steps`` with its byte
  order reversed, then sent high byte first. So the wire holds the period
  little-endian, 0 (or the stop value ``0x0242f000``) means no steps, and a
  slice makes ``500000 // period`` steps, the driver's ``actualSteps``. Control
  bits 0, 1, 2 give the directions of base, rear arm and forearm. The
  firmware's counters count a set bit as +steps for base and rear arm and as
  -steps for the forearm, and the arm is turned by the same signed steps.
  Gripper (208 closed .. 480 open, width linear) and tool (0..1024 for
  0..180 deg) are 16-bit values the driver also byte-reverses, so they are
  little-endian on the wire. They are set when their slice runs, and only when
  they change.
- The queue is the firmware's ring buffer of ``CMD_QUEUE_SIZE`` 200 with one
  slot free: 199 entries. A slice leaves it when it starts to run. A full queue
  answers 0, the host resends later. Laser, pump and valve switches go through
  the same queue and take effect when they reach its head (:attr:`laser_on`
  and so on).
- ``CMD_EMERGENCY_STOP`` clears the queue. The slice already running finishes,
  the arm comes to rest, and the board keeps accepting commands (the firmware
  has no latched stop).
- ``CMD_GET_COUNTERS`` gives the steps done since power-up (or since
  ``CMD_SET_COUNTERS``), which start at each joint's ``start`` in steps.
- If the arm is halted (:meth:`SimArm.halt`, by another client), every slice
  fails: the queue empties and the counters stop. The firmware cannot tell, so
  it keeps answering as before.
- The simulated arm has no accelerometers and no limit switches. Accelerometer
  reads give six zeros. ``CMD_CALIBRATE_JOINT`` clears the queue and is
  acknowledged as the firmware does, but no homing motion follows. A joint
  field of 3 is refused silently, as in the firmware.
- The RAMPS port of open-dobot (``CMD_BOARD_VERSION`` = 1, period coefficient
  20000) is not emulated.
- Faults on request (:meth:`FakeOpenDobot.inject`): garbage before a reply, a
  babbling or silent line, a lost reply, a reply to an earlier request, a slice
  acknowledged and dropped, a reset; :attr:`FakeOpenDobot.received` records the
  frames the board took.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import enum
import logging
import math
import os
import queue
import random
import re
import select
import struct
import threading
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from drivers.sim.arm import SimHaltedError

if TYPE_CHECKING:
    from drivers.sim.arm import SimArm

__all__ = [
    "BLOCK_BUFFER_SIZE", "DOBOT_QUEUE_SIZE", "FPGA_STEP_COEFF", "FakeMarlin", "FakeOpenDobot",
    "OpenDobotCommand", "crc16_ccitt",
]

_log = logging.getLogger(__name__)

BLOCK_BUFFER_SIZE = 16          # Marlin's planner ring buffer (holds 15 blocks)
MAX_CMD_SIZE = 96               # Marlin's longest line, terminator included
DEFAULT_FEEDRATE = 25.0         # units/s: Marlin's 1500 units/min at power-up
DOBOT_QUEUE_SIZE = 200          # open-dobot CMD_QUEUE_SIZE (ring buffer, holds 199)
FPGA_STEP_COEFF = 500000        # open-dobot driver: FPGA period = coeff // steps per slice
SLICE_S = 0.020                 # one open-dobot slice: the FPGA's 50 Hz window (s)
SERVO_MAX_DEG = 180             # a hobby servo's travel (deg)
DOBOT_GRIPPER_RANGE = (208, 480)  # open-dobot servoGrab: closed .. open
DOBOT_TOOL_MAX = 1024           # open-dobot servoRot: 0 .. 1024 for 0 .. 180 deg
KILLED_MESSAGE = "Error:Printer halted. kill() called!"
_POLL_MS = 50                   # how often the serial thread looks at the port
_JOIN_S = 5.0                   # how long shutting down waits for a board's threads


# ----------------------------------------------------------------------------- common pieces

def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT as open-dobot computes it (poly 0x1021, no reflection, no final xor).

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
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


class _Pacer:
    """Paces simulated time against the wall clock: ``time_scale`` wall s per simulated s."""

    def __init__(self, time_scale: float, abort: threading.Event):
        self._scale = time_scale
        self._abort = abort
        self._deadline = 0.0

    def wait(self, sim_seconds: float) -> bool:
        """Wait out ``sim_seconds`` of simulated time; False when aborted meanwhile."""
        if self._scale > 0:
            now = time.monotonic()
            self._deadline = max(self._deadline, now) + sim_seconds * self._scale
            self._abort.wait(self._deadline - now)
        return not self._abort.is_set()


class _Board:
    """One boot of a firmware: what a reset wipes. Subclasses hold the protocol."""

    def start(self) -> None:
        """Print what the board prints at boot and start its threads."""

    def feed(self, data: bytes) -> None:
        """Bytes from the host, in order, from the serial thread."""

    def shutdown(self) -> None:
        """Stop the board's threads (a reset or close)."""


class _OpenWatch:
    """Counts opens and closes of a path through inotify (Linux).

    A pseudo-terminal's master only sees whether some host holds the port open,
    so a close and a quick reopen can pass unnoticed between two polls. inotify
    reports every ``open()``, which is what resets an Arduino (its DTR pulse).
    """

    _IN_OPEN = 0x20
    _IN_CLOSE = 0x08 | 0x10                  # IN_CLOSE_WRITE | IN_CLOSE_NOWRITE
    _EVENT = struct.Struct("iIII")           # wd, mask, cookie, name length

    def __init__(self, fd: int):
        self._fd = fd

    @classmethod
    def create(cls, path: str) -> _OpenWatch | None:
        """A watch on ``path``, or None where inotify is unavailable."""
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
            fd = libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
        except (OSError, AttributeError):
            return None
        if fd < 0:
            return None
        if libc.inotify_add_watch(fd, os.fsencode(path), cls._IN_OPEN | cls._IN_CLOSE) < 0:
            os.close(fd)
            return None
        return cls(fd)

    def fileno(self) -> int:
        return self._fd

    def read(self) -> tuple[int, int]:
        """Opens and closes since the last call."""
        opens = closes = 0
        while True:
            try:
                data = os.read(self._fd, 4096)
            except (BlockingIOError, InterruptedError):
                return opens, closes
            offset = 0
            while offset + self._EVENT.size <= len(data):
                _wd, mask, _cookie, name_length = self._EVENT.unpack_from(data, offset)
                offset += self._EVENT.size + name_length
                opens += bool(mask & self._IN_OPEN)
                closes += bool(mask & self._IN_CLOSE)

    def close(self) -> None:
        os.close(self._fd)


class _PtyFirmware:
    """A pseudo-terminal served from background threads, with boots on connection.

    The serial thread watches the port: every ``open()`` of it (seen through
    inotify, or where that is missing, as the end of the master's hang-up) boots
    the board, as DTR resets an Arduino. The serial thread then hands every byte
    the host sends to the board. A writer thread sends the board's output, so no board thread ever
    blocks on a host that does not read.
    """

    def __init__(self, arm: SimArm, *, time_scale: float, boot_delay_s: float,
                 reset_on_connect: bool, name: str):
        if not time_scale >= 0:
            raise ValueError(f"time_scale must be >= 0, got {time_scale}")
        if not boot_delay_s >= 0:
            raise ValueError(f"boot_delay_s must be >= 0, got {boot_delay_s}")
        self.arm = arm
        self.time_scale = float(time_scale)
        self.boot_delay_s = float(boot_delay_s)
        self.reset_on_connect = reset_on_connect
        master, slave = os.openpty()
        try:
            tty.setraw(slave)   # raw stays set on the tty while the master is open
            self._port = os.ttyname(slave)
        finally:
            os.close(slave)     # so a host opening the port is seen as the hang-up ending
        os.set_blocking(master, False)
        self._fd = master
        self._watch = _OpenWatch.create(self._port)   # before any host can open the port
        self._closed = threading.Event()
        self._connected = threading.Event()
        self._output: queue.Queue[bytes] = queue.Queue()
        self._board: _Board | None = None
        self._boots = 0
        self._serial_thread = threading.Thread(target=self._serve, name=f"{name}-serial",
                                               daemon=True)
        self._writer_thread = threading.Thread(target=self._write_output, name=f"{name}-tx",
                                               daemon=True)
        self._writer_thread.start()
        self._serial_thread.start()

    @property
    def port(self) -> str:
        """Path of the pseudo-terminal to open as a serial port (e.g. ``/dev/pts/3``)."""
        return self._port

    @property
    def boots(self) -> int:
        """How many times the board has booted (once per connection with auto-reset)."""
        return self._boots

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the threads and close the pseudo-terminal; idempotent."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._serial_thread.join(_JOIN_S)
        self._writer_thread.join(_JOIN_S)
        try:
            os.close(self._fd)
        except OSError:
            pass

    # --- for boards -----------------------------------------------------------------------
    def _send(self, data: bytes) -> None:
        """Queue bytes for the host (any thread); dropped while no host is connected."""
        if data:
            self._output.put(data)

    def _make_board(self) -> _Board:
        raise NotImplementedError

    # --- threads --------------------------------------------------------------------------
    def _serve(self) -> None:
        poller = select.poll()
        poller.register(self._fd, select.POLLIN)
        watch = self._watch
        if watch is not None:
            poller.register(watch.fileno(), select.POLLIN)
        hosts = 0
        try:
            while not self._closed.is_set():
                try:
                    events = dict(poller.poll(_POLL_MS))
                except InterruptedError:
                    continue
                if watch is not None and watch.fileno() in events:
                    opens, closes = watch.read()
                    hosts = max(hosts + opens - closes, 0)
                    if hosts:
                        self._connected.set()
                    else:
                        self._connected.clear()
                    if opens:
                        self._boot()            # every open is a reset, as DTR is
                        continue
                mask = events.get(self._fd, 0)
                if mask & select.POLLNVAL:
                    return
                if mask & (select.POLLHUP | select.POLLERR):
                    if watch is None:
                        self._connected.clear()  # nobody holds the port open
                    self._closed.wait(0.02)
                    continue
                if watch is None and not self._connected.is_set():
                    self._connected.set()        # the hang-up ended: a host opened the port
                    self._boot()
                    continue
                if mask & select.POLLIN:
                    try:
                        data = os.read(self._fd, 4096)
                    except (BlockingIOError, InterruptedError):
                        continue
                    except OSError:              # EIO: the host just closed the port
                        continue
                    if data and self._board is not None:
                        try:
                            self._board.feed(data)
                        except Exception:        # a bug must not kill the serial thread
                            _log.exception("firmware failed on input %r", data[:64])
        finally:
            if watch is not None:
                watch.close()
            if self._board is not None:
                self._board.shutdown()

    def _boot(self, force: bool = False) -> None:
        if self._board is not None and not (self.reset_on_connect or force):
            return
        if self._board is not None:
            self._board.shutdown()
            self._board = None
        if self._closed.wait(self.boot_delay_s):
            return
        # Output queued before the reset (to the previous host) is lost with it.
        while True:
            try:
                self._output.get_nowait()
            except queue.Empty:
                break
        try:
            self._board = self._make_board()
            self._boots += 1
            self._board.start()
        except Exception:                        # a bug must not kill the serial thread
            _log.exception("firmware failed to boot")

    def _write_output(self) -> None:
        poller = select.poll()
        poller.register(self._fd, select.POLLOUT)
        while not self._closed.is_set():
            try:
                data = self._output.get(timeout=_POLL_MS / 1000)
            except queue.Empty:
                continue
            while data and not self._closed.is_set() and self._connected.is_set():
                try:
                    data = data[os.write(self._fd, data):]
                except (BlockingIOError, InterruptedError):
                    poller.poll(_POLL_MS)
                except OSError:
                    break


# ----------------------------------------------------------------------------- Marlin

@dataclass(frozen=True)
class _MarlinAxis:
    """One Marlin axis over one simulated joint, in Marlin's logical units (deg or mm)."""

    letter: str
    joint: str
    unit: str                    # "deg" or "mm"
    steps_per_unit: float        # motor steps per deg or per mm
    lo: float                    # soft endstops (deg or mm)
    hi: float
    start: float                 # logical position at boot (deg or mm)
    max_feedrate: float          # default M203 (units/s)


def _marlin_axes(arm: SimArm) -> tuple[_MarlinAxis, ...]:
    """X, Y, Z over ``arm.joints`` in order: radians become degrees, metres millimetres."""
    if not 1 <= len(arm.joints) <= 3:
        raise ValueError(f"FakeMarlin drives 1 to 3 joints, the arm has {len(arm.joints)}")
    axes = []
    for letter, name in zip("XYZ", arm.joints, strict=False):
        spec = arm.joint(name)
        if spec.unit == "rad":
            unit, per_unit = "deg", math.pi / 180.0   # rad per deg
        elif spec.unit == "m":
            unit, per_unit = "mm", 1e-3               # m per mm
        else:
            raise ValueError(f"joint {name}: unit {spec.unit!r} is neither 'rad' nor 'm'")
        lo, hi = spec.limits
        axes.append(_MarlinAxis(
            letter=letter, joint=name, unit=unit,
            steps_per_unit=spec.steps_per_unit * per_unit,
            lo=lo / per_unit, hi=hi / per_unit, start=spec.start / per_unit,
            max_feedrate=3.0 * spec.max_speed / per_unit))
    return tuple(axes)


@dataclass(frozen=True)
class _Block:
    """A planner block: signed motor steps per axis over a duration (simulated s)."""

    steps: tuple[int, ...]
    duration_s: float


_LINE_NUMBER_RE = re.compile(r"N\s*([-+]?\d*)", re.IGNORECASE)
_WORD_RE = re.compile(r"([A-Za-z])[ \t]*([-+]?(?:\d+(?:\.\d*)?|\.\d+))?")
_CODE_RE = re.compile(r"([GMTgmt])\s*(\d+)(?![\d.])")
_EMERGENCY_RE = re.compile(r"(?:N\s*\d*\s*)?M112(?![\d.])", re.IGNORECASE)
_QUICK_STOP_RE = re.compile(r"(?:N\s*\d*\s*)?M410(?![\d.])", re.IGNORECASE)
_MOVE_RE = re.compile(r"(?:N\s*[-+]?\d*\s*)?G0*[01](?![\d.])", re.IGNORECASE)
_BUFSIZE = 4                    # Marlin's command queue (ADVANCED_OK's B)
MARLIN_FAULTS = ("stray_ok", "lost_ok", "dropped_move", "restart", "garbage", "silent")
_LEADING_INT_RE = re.compile(r"\s*([-+]?\d+)")

_ERR_LINE_NO = "Line Number is not Last Line Number+1, Last Line: "
_ERR_CHECKSUM = "checksum mismatch, Last Line: "
_ERR_NO_CHECKSUM = "No Checksum with line number, Last Line: "
_ERR_NO_LINE_NUMBER = "No Line Number with checksum, Last Line: "


def _printable(text: str) -> str:
    """``text`` with everything but printable ASCII replaced by ``?``, for echoing back."""
    return "".join(c if " " <= c <= "~" else "?" for c in text)


def _checksum(text: str) -> int:
    """XOR of the bytes of a Latin-1 line, as Marlin checks it."""
    value = 0
    for char in text:
        value ^= ord(char)
    return value


class _MarlinBoard(_Board):
    """One boot of the fake Marlin: serial protocol, G-code, planner.

    Three threads: the serial thread calls :meth:`feed` (line assembly and the
    emergency parser), the command thread runs lines in order and may wait, the
    planner thread runs blocks on the arm.
    """

    def __init__(self, firmware: FakeMarlin, keepalive_s: float):
        self._fw = firmware
        self._arm = firmware.arm
        self._axes = firmware.axes
        self._stop = threading.Event()        # this boot is over
        self._abort = threading.Event()       # stop or kill: cut planner waits short
        self._cv = threading.Condition()
        self._blocks: deque[_Block] = deque()  # the running block stays until done
        self._killed = bool(self._arm.halted)
        if self._killed:
            self._abort.set()
        self._lines: queue.Queue[str] = queue.Queue()
        self._pacer = _Pacer(firmware.time_scale, self._abort)
        # line assembly (serial thread)
        self._rx = bytearray()
        self._in_comment = False
        # protocol and motion state (command thread; counts shared under _cv)
        self._last_line = 0
        self._keepalive_s = keepalive_s
        self._absolute = True
        self._feedrate = DEFAULT_FEEDRATE
        self._max_feedrate = [a.max_feedrate for a in self._axes]
        self._position = [a.start for a in self._axes]     # logical (what M114 reports)
        self._planned_steps = [round(a.start * a.steps_per_unit) for a in self._axes]
        # Native position: boots on the step grid, as Marlin's does (0 there); G92 only
        # shifts the logical position against it (workspace offset), as Marlin's does.
        self._native = [s / a.steps_per_unit
                        for s, a in zip(self._planned_steps, self._axes, strict=True)]
        self._counts = list(self._planned_steps)        # steps done by the arm
        self._running: _Block | None = None             # the block the planner waits out
        self._quick_stopped = False                     # M410 cut the running block
        self._servo_deg = [0, SERVO_MAX_DEG]  # tool, gripper: as last commanded
        self._handlers: dict[str, Callable[[str, dict[str, float | None]], None]] = {
            "G0": self._g1_move, "G1": self._g1_move, "G4": self._g4_dwell,
            "G90": self._g90_absolute, "G91": self._g91_relative, "G92": self._g92_set_position,
            "M17": self._accept, "M18": self._m84_disable, "M84": self._m84_disable,
            "M110": self._m110_line_number, "M112": self._m112_kill, "M113": self._m113_keepalive,
            "M114": self._m114_position, "M115": self._m115_info, "M203": self._m203_feedrate,
            "M280": self._m280_servo, "M400": self._m400_finish_moves,
            "M410": self._m410_quick_stop,
        }
        self._threads = [
            threading.Thread(target=self._run_commands, name="marlin-commands", daemon=True),
            threading.Thread(target=self._run_planner, name="marlin-planner", daemon=True),
        ]

    # --- board ----------------------------------------------------------------------------
    def start(self) -> None:
        for line in self._banner():
            self._say(line)
        for thread in self._threads:
            thread.start()

    def shutdown(self) -> None:
        self._stop.set()
        self._abort.set()
        with self._cv:
            self._cv.notify_all()
        for thread in self._threads:
            if thread.is_alive():
                thread.join(_JOIN_S)

    def feed(self, data: bytes) -> None:
        for byte in data:
            if byte in (0x0A, 0x0D):
                line = self._rx.decode("latin-1").strip()
                self._rx.clear()
                self._in_comment = False
                if not line:
                    continue
                self._fw.received.append(line)
                if _EMERGENCY_RE.match(line):
                    self._kill()
                    continue
                if _MOVE_RE.match(line) and self._fw._take_fault("restart"):
                    self._fw._reboot()           # this board is gone; the rest is lost
                    return
                if _QUICK_STOP_RE.match(line):
                    self._quick_stop()           # at once; the line is still run for its ok
                self._lines.put(line)
            elif self._in_comment:
                continue
            elif byte == 0x3B:                    # ';' starts a comment
                self._in_comment = True
            elif len(self._rx) < MAX_CMD_SIZE - 1:
                self._rx.append(byte)             # longer lines are cut, as Marlin does

    def _banner(self) -> list[str]:
        axes = self._axes
        joints = " ".join(f"{a.letter}={a.joint} ({a.unit})" for a in axes)
        return [
            "start",
            f"echo:{self._fw.version}",
            "echo: Last Updated: 2023-05-21 | Author: pointgrasp drivers.sim",
            "echo:Hardcoded Default Settings Loaded",
            f"echo:; Joint space, no kinematics: {joints}",
            "echo:; Steps per unit:",
            "echo:  M92 " + " ".join(f"{a.letter}{a.steps_per_unit:.3f}" for a in axes),
            "echo:; Maximum feedrates (units/s):",
            "echo:  M203 " + " ".join(f"{a.letter}{f:.2f}"
                                      for a, f in zip(axes, self._max_feedrate, strict=True)),
            "echo:Soft endstops: On  Min: " + " ".join(f"{a.letter}{a.lo:.2f}" for a in axes)
            + "  Max: " + " ".join(f"{a.letter}{a.hi:.2f}" for a in axes),
        ]

    # --- output ---------------------------------------------------------------------------
    def _say(self, line: str) -> None:
        self._fw._send(line.encode("latin-1", "replace") + b"\n")

    def _ok(self, line: str | None = None) -> None:
        """``ok`` for ``line``: with ADVANCED_OK, ``ok N<n> P<planner> B<buffer>``.

        ``N`` (the line's own number, as sent) only for a numbered line; P the planner
        blocks free, B the command queue slots free. The ok after a resend request is
        always a bare ``ok``, as Marlin's is.
        """
        if not (self._fw.advanced_ok and line is not None):
            self._say("ok")
            return
        number = _LINE_NUMBER_RE.match(line) if line[:1] in "Nn" else None
        with self._cv:
            planner_free = BLOCK_BUFFER_SIZE - 1 - len(self._blocks)
        buffer_free = max(_BUFSIZE - 1 - self._lines.qsize(), 0)
        prefix = f"ok N{number.group(1)}" if number else "ok"
        self._say(f"{prefix} P{planner_free} B{buffer_free}")

    def _line_error(self, message: str) -> None:
        """Marlin's gcode_line_error: the error, a resend request, and ``ok``."""
        self._say(f"Error:{message}{self._last_line}")
        self._say(f"Resend: {self._last_line + 1}")
        self._ok()

    # --- kill -----------------------------------------------------------------------------
    def _kill(self, halt_arm: bool = True) -> None:
        """M112 or a halted arm: stop everything; every line answers the kill error after."""
        with self._cv:
            self._killed = True
            self._blocks.clear()
            self._abort.set()
            self._cv.notify_all()
        if halt_arm:
            try:
                self._arm.halt()
            except Exception:
                _log.exception("arm.halt() failed")
        self._say(KILLED_MESSAGE)

    def _quick_stop(self) -> None:
        """M410: drop every planned block, the running one too; the position becomes
        what the steppers did (Marlin's quickstop_stepper)."""
        with self._cv:
            self._blocks.clear()
            if self._running is not None:         # the planner syncs once that block ends
                self._quick_stopped = True
                self._abort.set()                 # cut the running block's wait short
            else:
                self._sync_to_steppers()
            self._cv.notify_all()

    def _sync_to_steppers(self) -> None:
        """Planned steps and native position become the steps done (under ``_cv``)."""
        self._planned_steps = list(self._counts)
        for i, axis in enumerate(self._axes):
            native = self._counts[i] / axis.steps_per_unit
            self._position[i] += native - self._native[i]
            self._native[i] = native

    # --- waiting --------------------------------------------------------------------------
    def _wait(self, done: Callable[[], bool]) -> bool:
        """Wait until ``done()`` (checked under the lock), printing Marlin's keepalive.

        Returns False when the board was killed or shut down meanwhile.
        """
        interval = self._keepalive_s
        next_busy = time.monotonic() + interval if interval > 0 else math.inf
        while True:
            with self._cv:
                while not (done() or self._killed or self._stop.is_set()):
                    timeout = min(next_busy - time.monotonic(), 0.5)
                    if timeout <= 0:
                        break
                    self._cv.wait(timeout)
                if self._killed or self._stop.is_set():
                    return False
                if done():
                    return True
            self._say("echo:busy: processing")
            next_busy += interval

    def _planner_empty(self) -> bool:
        return not self._blocks and self._running is None

    def _queue_block(self, block: _Block) -> bool:
        """Add a block once the buffer has room (Marlin holds BLOCK_BUFFER_SIZE - 1)."""
        if not self._wait(lambda: len(self._blocks) < BLOCK_BUFFER_SIZE - 1):
            return False
        with self._cv:
            self._blocks.append(block)
            self._cv.notify_all()
        return True

    # --- command thread -------------------------------------------------------------------
    def _run_commands(self) -> None:
        while not self._stop.is_set():
            try:
                line = self._lines.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self._process_line(line)
            except Exception:                     # a bug must not kill the board
                _log.exception("fake Marlin failed on %r", line)
                self._ok()

    def _process_line(self, line: str) -> None:
        if self._killed:
            self._say(KILLED_MESSAGE)
            return
        command = self._strip_line_number(line)
        if command is None:
            return
        match = _CODE_RE.match(command)
        handler = None
        if match:
            code = match.group(1).upper() + str(int(match.group(2)))
            handler = self._handlers.get(code)
        if handler is None:
            self._say(f'echo:Unknown command: "{_printable(command)}"')
            self._ok(line)
            return
        params: dict[str, float | None] = {}
        for word in _WORD_RE.finditer(command, match.end()):
            letter = word.group(1).upper()
            if letter not in params:
                params[letter] = float(word.group(2)) if word.group(2) else None
        fault = (self._fw._take_fault(*(f for f in MARLIN_FAULTS if f != "restart"))
                 if code in ("G0", "G1") else None)
        if fault == "silent":
            self._fw._silent = True               # from here on nothing reaches the host
        if fault == "stray_ok":                   # a reply to an earlier line, or noise
            self._say(f"ok N{self._last_line - 1} P{BLOCK_BUFFER_SIZE - 1} B{_BUFSIZE - 1}"
                      if self._fw.advanced_ok else "ok")
        if fault == "garbage":
            noise = self._fw._random.randbytes(24)
            self._fw._send(bytes(b | 0x80 for b in noise) + b"\n")   # no line ends inside
        if fault != "dropped_move":               # dropped: acknowledged, never planned
            handler(command, params)
        if not (self._killed or self._stop.is_set()) and fault != "lost_ok":
            self._ok(line)

    def _strip_line_number(self, line: str) -> str | None:
        """The command of a line after Marlin's line-number and checksum checks.

        Returns None when the line was refused (the error and resend are sent).
        """
        star = line.rfind("*")
        if line[0] not in "Nn":
            if star >= 0:
                self._line_error(_ERR_NO_LINE_NUMBER)
                return None
            return line
        number_match = _LINE_NUMBER_RE.match(line)
        command_start = number_match.end()
        number_text = number_match.group(1)
        is_m110 = "M110" in line.upper()
        if is_m110:                                # Marlin takes M110's own N if it has one
            m110 = re.search(r"M110\s*N\s*([-+]?\d+)", line, re.IGNORECASE)
            if m110:
                number_text = m110.group(1)
        number = int(number_text) if number_text not in ("", "+", "-") else 0
        if number != self._last_line + 1 and not is_m110:
            self._line_error(_ERR_LINE_NO)
            return None
        if star < 0:
            self._line_error(_ERR_NO_CHECKSUM)
            return None
        given = _LEADING_INT_RE.match(line, star + 1)   # strtol: no digits reads as 0
        if (int(given.group(1)) if given else 0) != _checksum(line[:star]):
            self._line_error(_ERR_CHECKSUM)
            return None
        self._last_line = number
        return line[command_start:star].strip()

    # --- G-code handlers (command thread) -------------------------------------------------
    def _accept(self, command: str, params: dict[str, float | None]) -> None:
        """M17: motors on. They always are in the simulation."""

    def _g1_move(self, command: str, params: dict[str, float | None]) -> None:
        feedrate = params.get("F")
        if feedrate is not None and feedrate > 0:
            self._feedrate = feedrate / 60.0
        target = list(self._position)
        for i, axis in enumerate(self._axes):
            value = params.get(axis.letter)
            if value is None:
                continue
            target[i] = value if self._absolute else self._position[i] + value
            tolerance = 1e-9 * max(1.0, abs(axis.lo), abs(axis.hi))
            if not axis.lo - tolerance <= target[i] <= axis.hi + tolerance:
                self._say(f"Error:Move out of range: {axis.letter} {target[i]:.2f}")
                return
        # Steps are planned in native space: the logical target less the G92 shift.
        # Relative words add to it as they add to the logical position, bit for bit.
        native = list(self._native)
        for i, axis in enumerate(self._axes):
            value = params.get(axis.letter)
            if value is not None:
                native[i] += (value - self._position[i]) if self._absolute else value
        target_steps = [round(n * a.steps_per_unit)
                        for n, a in zip(native, self._axes, strict=True)]
        steps = tuple(t - p for t, p in zip(target_steps, self._planned_steps, strict=True))
        self._position = target
        self._native = native
        self._planned_steps = target_steps
        if any(steps):
            self._queue_block(_Block(steps, self._block_duration(steps)))

    def _block_duration(self, steps: tuple[int, ...]) -> float:
        """Seconds a block takes: length in mixed units over the feed rate, axis caps kept."""
        deltas = [s / a.steps_per_unit for s, a in zip(steps, self._axes, strict=True)]
        duration = math.sqrt(sum(d * d for d in deltas)) / self._feedrate
        for delta, cap in zip(deltas, self._max_feedrate, strict=True):
            duration = max(duration, abs(delta) / cap)
        return duration

    def _g4_dwell(self, command: str, params: dict[str, float | None]) -> None:
        seconds = 0.0
        if params.get("P") is not None:
            seconds = params["P"] / 1000.0
        if params.get("S") is not None:
            seconds = params["S"]
        if seconds > 0 and self._queue_block(_Block((0,) * len(self._axes), seconds)):
            self._wait(self._planner_empty)

    def _g90_absolute(self, command: str, params: dict[str, float | None]) -> None:
        self._absolute = True

    def _g91_relative(self, command: str, params: dict[str, float | None]) -> None:
        self._absolute = False

    def _g92_set_position(self, command: str, params: dict[str, float | None]) -> None:
        if not self._wait(self._planner_empty):
            return
        with self._cv:                 # a workspace offset: native position and Count stay
            for i, axis in enumerate(self._axes):
                value = params.get(axis.letter)
                if value is not None:
                    self._position[i] = value

    def _m84_disable(self, command: str, params: dict[str, float | None]) -> None:
        """M18/M84: disable motors (a no-op here) once moves are done; S sets the timeout."""
        if "S" in params or any(a.letter in params for a in self._axes):
            return
        self._wait(self._planner_empty)

    def _m110_line_number(self, command: str, params: dict[str, float | None]) -> None:
        if params.get("N") is not None:
            self._last_line = int(params["N"])

    def _m112_kill(self, command: str, params: dict[str, float | None]) -> None:
        self._kill()

    def _m113_keepalive(self, command: str, params: dict[str, float | None]) -> None:
        if params.get("S") is None:
            self._say(f"echo:M113 S{self._keepalive_s:g}")
        else:
            self._keepalive_s = float(min(max(int(params["S"]), 0), 60))

    def _m114_position(self, command: str, params: dict[str, float | None]) -> None:
        # Marlin 2.1 reports the planner's step position (what is planned, in machine
        # steps): after M400 that is what the steppers did.
        with self._cv:
            counts = list(self._planned_steps)
        position = " ".join(f"{a.letter}:{p + 0.0:.2f}"
                            for a, p in zip(self._axes, self._position, strict=True))
        count = " ".join(f"{a.letter}:{c}" for a, c in zip(self._axes, counts, strict=True))
        self._say(f"{position} E:0.00 Count {count}")

    def _m115_info(self, command: str, params: dict[str, float | None]) -> None:
        rig = self._arm.rig
        self._say(f"FIRMWARE_NAME:{self._fw.version} SOURCE_CODE_URL:github.com/MarlinFirmware/"
                  f"Marlin PROTOCOL_VERSION:1.0 MACHINE_TYPE:{rig.name} EXTRUDER_COUNT:0")
        self._say("Cap:EMERGENCY_PARSER:1")
        self._say("Cap:SOFTWARE_POWER:0")

    def _m203_feedrate(self, command: str, params: dict[str, float | None]) -> None:
        changed = False
        for i, axis in enumerate(self._axes):
            value = params.get(axis.letter)
            if value is not None and value > 0:
                self._max_feedrate[i] = value
                changed = True
        if not changed:
            self._say("echo:; Maximum feedrates (units/s):")
            self._say("echo:  M203 " + " ".join(
                f"{a.letter}{f:.2f}" for a, f in zip(self._axes, self._max_feedrate, strict=True)))

    def _m280_servo(self, command: str, params: dict[str, float | None]) -> None:
        index = params.get("P")
        if index is None:
            return
        index = int(index)
        if index not in (0, 1):
            self._say(f"echo: Servo {index} out of range")
            return
        if params.get("S") is None:
            self._say(f"echo: Servo {index}: {self._servo_deg[index]}")
            return
        angle_deg = min(max(int(params["S"]), 0), SERVO_MAX_DEG)
        self._servo_deg[index] = angle_deg
        rig = self._arm.rig
        try:
            if index == 0:
                lo, hi = rig.tool_limits
                self._arm.set_tool(min(max(math.radians(angle_deg), lo), hi))
            else:
                self._arm.set_gripper(rig.gripper_max_width * angle_deg / SERVO_MAX_DEG)
        except SimHaltedError:
            self._kill(halt_arm=False)

    def _m400_finish_moves(self, command: str, params: dict[str, float | None]) -> None:
        self._wait(self._planner_empty)

    def _m410_quick_stop(self, command: str, params: dict[str, float | None]) -> None:
        self._quick_stop()           # the emergency parser did it already; again is harmless

    # --- planner thread -------------------------------------------------------------------
    def _run_planner(self) -> None:
        joints = [a.joint for a in self._axes]
        while True:
            with self._cv:
                while not (self._stop.is_set() or (self._blocks and not self._killed)):
                    self._cv.wait(0.5)
                if self._stop.is_set():
                    return
                block = self._blocks[0]
                last = len(self._blocks) == 1      # the arm comes to rest after the last block
                self._running = block
            ran = self._pacer.wait(block.duration_s) and not self._quick_stopped
            if ran:
                self._run_block(joints, block, last)
            with self._cv:
                self._running = None
                if self._quick_stopped:            # M410: the block is gone, the board goes on
                    self._quick_stopped = False
                    self._sync_to_steppers()
                    if not (self._killed or self._stop.is_set()):
                        self._abort.clear()
                        self._pacer = _Pacer(self._fw.time_scale, self._abort)
                self._cv.notify_all()

    def _run_block(self, joints: list[str], block: _Block, last: bool) -> None:
        """One block on the arm, then the step counts."""
        try:
            self._arm.move_steps(dict(zip(joints, block.steps, strict=True)), block.duration_s,
                                 settle=last)
        except SimHaltedError:
            if not self._killed:
                self._kill(halt_arm=False)
            return
        except Exception:
            _log.exception("arm.move_steps failed on %s", block)
        with self._cv:
            self._counts = [c + s for c, s in zip(self._counts, block.steps, strict=True)]
            if self._blocks and self._blocks[0] is block:
                self._blocks.popleft()
            self._cv.notify_all()


class FakeMarlin(_PtyFirmware):
    """A Marlin 2.x board in joint space on a pseudo-terminal, driving ``arm``.

    See the module docstring for the configuration and the commands.

    Parameters
    ----------
    arm : SimArm
        Up to three stepper joints, X, Y, Z in ``arm.joints`` order.
    time_scale : float
        Wall-clock seconds per simulated second of motion (1 = real time, 0 = as
        fast as the physics runs).
    boot_delay_s : float
        Wall-clock time from a host opening the port to the ``start`` banner.
    reset_on_connect : bool
        Reboot on every connection (auto-reset through DTR), or only on the first.
    keepalive_s : float
        Interval of ``echo:busy: processing`` while a command waits (M113), s.

    Examples
    --------
    >>> with FakeMarlin(sim.arm, time_scale=0) as fw:              # doctest: +SKIP
    ...     port = serial.Serial(fw.port, 115200, timeout=1)
    """

    version = "Marlin 2.1.2.1 (pointgrasp simulated RAMPS 1.4)"

    def __init__(self, arm: SimArm, *, time_scale: float = 1.0, boot_delay_s: float = 0.2,
                 reset_on_connect: bool = True, keepalive_s: float = 2.0,
                 advanced_ok: bool = False, seed: int = 0):
        self.axes = _marlin_axes(arm)
        self.keepalive_s = float(keepalive_s)
        self.advanced_ok = bool(advanced_ok)
        self.received: list[str] = []          # every line the board got, M112/M410 too
        self._faults: list[str] = []
        self._fault_lock = threading.Lock()
        self._silent = False
        self._random = random.Random(seed)
        super().__init__(arm, time_scale=time_scale, boot_delay_s=boot_delay_s,
                         reset_on_connect=reset_on_connect, name="marlin")

    def inject(self, fault: str) -> None:
        """Arm a one-shot fault; it strikes at the next ``G0``/``G1`` line the board gets.

        Parameters
        ----------
        fault : str
            ``"stray_ok"``: an extra ``ok`` before the move's own (a reply to the line
            before it, ``ok N<n-1> P.. B..``, with ADVANCED_OK); ``"lost_ok"``: the move
            runs but its ``ok`` never comes; ``"dropped_move"``: ``ok`` but the move is
            never planned; ``"restart"``: the board reboots (banner, lost position) instead
            of taking the line; ``"garbage"``: a line of seeded noise bytes before the
            ``ok``; ``"silent"``: the board sends nothing from then on.
        """
        if fault not in MARLIN_FAULTS:
            raise ValueError(f"unknown fault {fault!r}: one of {', '.join(MARLIN_FAULTS)}")
        with self._fault_lock:
            self._faults.append(fault)

    def _take_fault(self, *kinds: str) -> str | None:
        """The first armed fault among ``kinds``, disarmed; None when none is armed."""
        with self._fault_lock:
            for fault in self._faults:
                if fault in kinds:
                    self._faults.remove(fault)
                    return fault
        return None

    def _send(self, data: bytes) -> None:
        if not self._silent:
            super()._send(data)

    def _reboot(self) -> None:
        """A restart while a host is connected (a brown-out, a watchdog): boot again."""
        self._boot(force=True)

    def _make_board(self) -> _Board:
        return _MarlinBoard(self, self.keepalive_s)


# ----------------------------------------------------------------------------- open-dobot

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


_FRAME_LENGTH = {   # whole request, command byte and CRC included
    OpenDobotCommand.READY: 3, OpenDobotCommand.STEPS: 20, OpenDobotCommand.EXEC_QUEUE: 3,
    OpenDobotCommand.GET_ACCELS: 3, OpenDobotCommand.SWITCH_TO_ACCEL_REPORT_MODE: 3,
    OpenDobotCommand.CALIBRATE_JOINT: 13, OpenDobotCommand.EMERGENCY_STOP: 3,
    OpenDobotCommand.SET_COUNTERS: 15, OpenDobotCommand.GET_COUNTERS: 3,
    OpenDobotCommand.LASER_ON: 4, OpenDobotCommand.PUMP_ON: 4, OpenDobotCommand.VALVE_ON: 4,
    OpenDobotCommand.BOARD_VERSION: 3,
}
_READY_MAGIC = 0x40
_BOARD_FPGA = 0
_COUNTER_SIGNS = (1, 1, -1)     # a set direction bit counts + for base, rear arm; - for forearm


@dataclass(frozen=True)
class _Slice:
    """One queued 20 ms slice: signed steps per joint and the servo set-points."""

    steps: tuple[int, int, int]
    gripper: int
    tool: int


@dataclass(frozen=True)
class _Switch:
    """A queued laser, pump or valve command."""

    name: str
    on: bool


def _steps_of_period(wire: bytes) -> int:
    """Steps in one slice from a joint's 4 wire bytes (the FPGA period, little-endian)."""
    period = int.from_bytes(wire, "little")
    return FPGA_STEP_COEFF // period if period else 0


class _DobotBoard(_Board):
    """One boot of the fake open-dobot firmware: frame parser, queue, slice executor."""

    def __init__(self, firmware: FakeOpenDobot):
        self._fw = firmware
        self._arm = firmware.arm
        self._joints = tuple(firmware.arm.joints)
        self._stop = threading.Event()
        self._cv = threading.Condition()
        self._queue: deque[_Slice | _Switch] = deque()
        self._pacer = _Pacer(firmware.time_scale, self._stop)
        self._rx = bytearray()
        self._start_counters = [
            round(firmware.arm.joint(j).start * firmware.arm.joint(j).steps_per_unit)
            for j in self._joints]
        self._counters = list(self._start_counters)
        self._applied_gripper: int | None = None
        self._applied_tool: int | None = None
        self.switches = {"laser": False, "pump": False, "valve": False}
        # Fault injection (FakeOpenDobot.inject): what a reset wipes, and the last answer.
        self._epoch = 0                          # resets so far: a slice of an older one is cut
        self._rx_epoch = 0
        self._deaf_until = 0.0                   # monotonic time a reset's boot ends
        self._command: int | None = None         # the command being answered (serial thread)
        self._last_answer: bytes | None = None
        self._handlers: dict[int, Callable[[bytes, int], None]] = {
            OpenDobotCommand.READY: self._ready,
            OpenDobotCommand.STEPS: self._steps,
            OpenDobotCommand.GET_ACCELS: self._get_accels,
            OpenDobotCommand.SWITCH_TO_ACCEL_REPORT_MODE: self._get_accels,
            OpenDobotCommand.CALIBRATE_JOINT: self._calibrate_joint,
            OpenDobotCommand.EMERGENCY_STOP: self._emergency_stop,
            OpenDobotCommand.SET_COUNTERS: self._set_counters,
            OpenDobotCommand.GET_COUNTERS: self._get_counters,
            OpenDobotCommand.LASER_ON: self._switch("laser"),
            OpenDobotCommand.PUMP_ON: self._switch("pump"),
            OpenDobotCommand.VALVE_ON: self._switch("valve"),
            OpenDobotCommand.BOARD_VERSION: self._board_version,
        }
        self._thread = threading.Thread(target=self._run_queue, name="dobot-queue", daemon=True)

    # --- board ----------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def shutdown(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._thread.is_alive():
            self._thread.join(_JOIN_S)

    def reset(self, boot_s: float) -> None:
        """Reset as at power-up, without the host reopening the port (a brown-out).

        The queue, the switches and the servo set-points are forgotten, the counters
        go back to the start pose, a slice waiting out its window is cut, and bytes
        that arrive in the next ``boot_s`` are lost.
        """
        with self._cv:
            self._epoch += 1
            self._queue.clear()
            self._counters = list(self._start_counters)
            self._applied_gripper = self._applied_tool = None
            self.switches = dict.fromkeys(self.switches, False)
            self._last_answer = None
            self._deaf_until = time.monotonic() + boot_s

    def feed(self, data: bytes) -> None:
        if self._rx_epoch != self._epoch:            # a reset lost the partial frame
            self._rx.clear()
            self._rx_epoch = self._epoch
        if time.monotonic() < self._deaf_until:
            return                                   # booting after a reset: bytes are lost
        for byte in data:
            self._rx.append(byte)
            command = self._rx[0]
            if command not in _FRAME_LENGTH:
                self._rx.clear()                     # not a command byte: dropped at once
                continue
            if len(self._rx) < _FRAME_LENGTH[command]:
                continue
            frame = bytes(self._rx)
            self._rx.clear()
            if command == OpenDobotCommand.EXEC_QUEUE:
                continue                             # no CRC check, no reply, nothing to do
            body = frame[:-2]
            request_crc = crc16_ccitt(body)
            if request_crc != int.from_bytes(frame[-2:], "big"):
                continue                             # bad CRC: silently dropped
            self._fw._record(OpenDobotCommand(command))
            self._command = command
            self._handlers[command](body, request_crc)

    # --- replies --------------------------------------------------------------------------
    def _reply(self, payload: bytes, request_crc: int) -> None:
        """Payload and the CRC continued from the request's over it."""
        crc = crc16_ccitt(payload, request_crc)
        self._answer(payload + crc.to_bytes(2, "big"))

    def _answer(self, data: bytes) -> None:
        """Send the answer to the current request, spoilt as the injected faults say."""
        fw = self._fw
        previous, self._last_answer = self._last_answer, data
        if fw._fault_active("silent") or fw._take_fault("lose_reply", self._command):
            return
        if fw._take_fault("stale_reply", self._command):
            if previous is None:
                return
            data = previous                          # the answer to an earlier request
        if fw._take_fault("garbage", self._command) or fw._fault_active("babble"):
            data = fw._garbage(5) + data
        fw._send(data)

    def _enqueue(self, entry: _Slice | _Switch) -> bool:
        with self._cv:
            if len(self._queue) >= DOBOT_QUEUE_SIZE - 1:
                return False
            self._queue.append(entry)
            self._cv.notify_all()
            return True

    # --- commands (serial thread) ---------------------------------------------------------
    def _ready(self, body: bytes, request_crc: int) -> None:
        self._reply(bytes([_READY_MAGIC]), request_crc)

    def _steps(self, body: bytes, request_crc: int) -> None:
        control = body[13]
        steps = tuple(
            sign * (1 if (control >> i) & 1 else -1) * _steps_of_period(body[1 + 4 * i:5 + 4 * i])
            for i, sign in enumerate(_COUNTER_SIGNS))
        gripper = int.from_bytes(body[14:16], "little")
        tool = int.from_bytes(body[16:18], "little")
        if self._fw._take_fault("drop_slice", OpenDobotCommand.STEPS):
            accepted = True                          # acknowledged, never queued
        else:
            accepted = self._enqueue(_Slice(steps, gripper, tool))
        self._reply(bytes([1 if accepted else 0]), request_crc)

    def _get_accels(self, body: bytes, request_crc: int) -> None:
        self._reply(bytes(12), request_crc)          # no accelerometers in the simulation

    def _calibrate_joint(self, body: bytes, request_crc: int) -> None:
        if body[10] & 0x03 == 3:
            return                                   # illegal joint: refused silently
        with self._cv:
            self._queue.clear()
        self._answer(request_crc.to_bytes(2, "big"))

    def _emergency_stop(self, body: bytes, request_crc: int) -> None:
        with self._cv:
            self._queue.clear()
        self._answer(request_crc.to_bytes(2, "big"))

    def _set_counters(self, body: bytes, request_crc: int) -> None:
        with self._cv:
            self._counters = [int.from_bytes(body[1 + 4 * i:5 + 4 * i], "big", signed=True)
                              for i in range(3)]
        self._answer(request_crc.to_bytes(2, "big"))

    def _get_counters(self, body: bytes, request_crc: int) -> None:
        with self._cv:
            counters = list(self._counters)
        payload = b"".join((c & 0xFFFFFFFF).to_bytes(4, "big") for c in counters)
        self._reply(payload, request_crc)

    def _switch(self, name: str) -> Callable[[bytes, int], None]:
        def queue_switch(body: bytes, request_crc: int) -> None:
            accepted = self._enqueue(_Switch(name, bool(body[1])))
            self._reply(bytes([1 if accepted else 0]), request_crc)
        return queue_switch

    def _board_version(self, body: bytes, request_crc: int) -> None:
        self._reply(bytes([_BOARD_FPGA]), request_crc)

    # --- queue thread ---------------------------------------------------------------------
    def _run_queue(self) -> None:
        while True:
            with self._cv:
                while not (self._stop.is_set() or self._queue):
                    self._cv.wait(0.5)
                if self._stop.is_set():
                    return
                # One 50 Hz window: a slice, or switches, and the switches right after it.
                epoch = self._epoch
                entry = self._queue.popleft()
                switches = [entry] if isinstance(entry, _Switch) else []
                while self._queue and isinstance(self._queue[0], _Switch):
                    switches.append(self._queue.popleft())
                for switch in switches:
                    self.switches[switch.name] = switch.on
            if not self._pacer.wait(SLICE_S):
                return
            if isinstance(entry, _Slice) and epoch == self._epoch:   # not cut by a reset
                self._run_slice(entry)

    def _run_slice(self, piece: _Slice) -> None:
        arm = self._arm
        try:
            if piece.gripper != self._applied_gripper:
                lo, hi = DOBOT_GRIPPER_RANGE
                share = (min(max(piece.gripper, lo), hi) - lo) / (hi - lo)
                arm.set_gripper(arm.rig.gripper_max_width * share)
                self._applied_gripper = piece.gripper
            if piece.tool != self._applied_tool:
                lo, hi = arm.rig.tool_limits
                angle = math.pi * min(piece.tool, DOBOT_TOOL_MAX) / DOBOT_TOOL_MAX
                arm.set_tool(min(max(angle, lo), hi))
                self._applied_tool = piece.tool
            with self._cv:
                last = not any(isinstance(e, _Slice) for e in self._queue)
            # Slices stream one motion: no ramps inside it, and a rest only at its end.
            arm.move_steps(dict(zip(self._joints, piece.steps, strict=True)), SLICE_S, ramp=0.0,
                           settle=last)
        except SimHaltedError:
            with self._cv:
                self._queue.clear()                  # the firmware cannot tell; moves are lost
            return
        except Exception:
            _log.exception("fake open-dobot failed on %s", piece)
            return
        with self._cv:
            self._counters = [c + s for c, s in zip(self._counters, piece.steps, strict=True)]
            ended = not last and not any(isinstance(e, _Slice) for e in self._queue)
        if ended:
            # The stream ended under this slice (an emergency stop cleared the queue): the
            # arm comes to rest instead of staying in mid-motion.
            try:
                arm.move_steps(dict.fromkeys(self._joints, 0), 0.0, ramp=0.0, settle=True)
            except SimHaltedError:
                pass


class FakeOpenDobot(_PtyFirmware):
    """The open-dobot firmware (FPGA board) on a pseudo-terminal, driving ``arm``.

    See the module docstring for the framing and the commands.

    Parameters
    ----------
    arm : SimArm
        Three joints: base, rear arm, forearm in ``arm.joints`` order.
    time_scale : float
        Wall-clock seconds per simulated second: 1 runs a slice per 20 ms as the
        board does, 0 as fast as the physics runs.
    boot_delay_s : float
        Wall-clock time from a host opening the port to the board answering.
    reset_on_connect : bool
        Reboot on every connection (the Arduino's auto-reset), or only on the first.
    seed : int
        Seed of the garbage and babble bytes.

    Notes
    -----
    Faults on request, for testing a host against a misbehaving board:
    :meth:`inject` ``(fault, count=1, command=None)``. One-shot faults spoil the
    next ``count`` answers (to ``command`` only, when given); the board runs
    every request as usual unless the fault says otherwise:

    ``"garbage"``      5 bytes of line noise come before the answer.
    ``"lose_reply"``   the answer is not sent.
    ``"stale_reply"``  the board's previous answer (to an earlier request) is sent
                       instead of this one (nothing, before its first answer).
    ``"drop_slice"``   a ``CMD_STEPS`` is acknowledged as queued (1) and dropped.

    Lasting faults, until :meth:`clear_faults`:

    ``"babble"``       bytes without end, about as fast as 115200 baud carries
                       them, and noise before every answer.
    ``"silent"``       nothing is sent (a dead transmit line); requests still run.

    And at once: ``"reset"`` resets the board as at power-up without the host
    reopening the port (:meth:`_DobotBoard.reset`: queue, switches and servos
    forgotten, counters back at the start pose, ``boot_delay_s`` deaf).

    :attr:`received` lists the commands of every frame the board took (CRC
    valid), over all boots; :attr:`emergency_stops` counts the
    ``CMD_EMERGENCY_STOP`` among them.
    """

    FAULTS = ("garbage", "lose_reply", "stale_reply", "drop_slice", "babble", "silent", "reset")
    _BABBLE_CHUNK = 64                  # bytes per burst: ...
    _BABBLE_PERIOD_S = 0.005            # ... every 5 ms, 12.8 kB/s, about 115200 baud

    def __init__(self, arm: SimArm, *, time_scale: float = 1.0, boot_delay_s: float = 0.2,
                 reset_on_connect: bool = True, seed: int = 0):
        if len(arm.joints) != 3:
            raise ValueError(f"FakeOpenDobot drives 3 joints, the arm has {len(arm.joints)}")
        self._fault_lock = threading.Lock()
        self._pending: list[list] = []                 # [fault, command or None, count left]
        self._lasting: set[str] = set()
        self._rng = random.Random(seed)
        self._received: list[OpenDobotCommand] = []
        self._babble_stop = threading.Event()
        self._babble_thread: threading.Thread | None = None
        super().__init__(arm, time_scale=time_scale, boot_delay_s=boot_delay_s,
                         reset_on_connect=reset_on_connect, name="open-dobot")

    def _make_board(self) -> _Board:
        return _DobotBoard(self)

    # --- fault injection ------------------------------------------------------------------
    def inject(self, fault: str, count: int = 1, command: int | None = None) -> None:
        """Make the board misbehave (see the class notes for the faults).

        Parameters
        ----------
        fault : str
            One of :attr:`FAULTS`.
        count : int
            How many answers a one-shot fault spoils (>= 1); ignored otherwise.
        command : int, optional
            Spoil only answers to this command (an :class:`OpenDobotCommand`).
        """
        if fault not in self.FAULTS:
            raise ValueError(f"unknown fault {fault!r}; one of {', '.join(self.FAULTS)}")
        if count < 1:
            raise ValueError(f"count must be >= 1, got {count}")
        if fault == "reset":
            board = self._board
            if isinstance(board, _DobotBoard):
                board.reset(self.boot_delay_s)
            return
        with self._fault_lock:
            if fault in ("babble", "silent"):
                self._lasting.add(fault)
            else:
                self._pending.append([fault, None if command is None else int(command), count])
        if fault == "babble" and self._babble_thread is None:
            self._babble_stop.clear()
            self._babble_thread = threading.Thread(target=self._babble, daemon=True,
                                                   name="open-dobot-babble")
            self._babble_thread.start()

    def clear_faults(self) -> None:
        """Forget every injected fault that has not happened yet; stop babbling."""
        with self._fault_lock:
            self._pending.clear()
            self._lasting.clear()
        self._babble_stop.set()
        thread, self._babble_thread = self._babble_thread, None
        if thread is not None:
            thread.join(_JOIN_S)

    @property
    def received(self) -> list[OpenDobotCommand]:
        """Commands of the frames the board took (CRC valid), in order, over all boots."""
        return list(self._received)

    @property
    def emergency_stops(self) -> int:
        """How many ``CMD_EMERGENCY_STOP`` frames the board took."""
        return self._received.count(OpenDobotCommand.EMERGENCY_STOP)

    def close(self) -> None:
        """Stop babbling, then the threads, and close the pseudo-terminal; idempotent."""
        self.clear_faults()
        super().close()

    # --- for the board --------------------------------------------------------------------
    def _record(self, command: OpenDobotCommand) -> None:
        self._received.append(command)

    def _fault_active(self, fault: str) -> bool:
        return fault in self._lasting

    def _take_fault(self, fault: str, command: int | None) -> bool:
        """Whether a pending one-shot ``fault`` applies to an answer to ``command``; uses it."""
        with self._fault_lock:
            for entry in self._pending:
                if entry[0] == fault and entry[1] in (None, command):
                    entry[2] -= 1
                    if not entry[2]:
                        self._pending.remove(entry)
                    return True
        return False

    def _garbage(self, size: int) -> bytes:
        with self._fault_lock:
            return self._rng.randbytes(size)

    def _babble(self) -> None:
        while not self._closed.is_set():
            if self._output.qsize() < 4:           # at the line's pace, not faster than read
                self._send(self._garbage(self._BABBLE_CHUNK))
            if self._babble_stop.wait(self._BABBLE_PERIOD_S):
                return

    def _switch_state(self, name: str) -> bool:
        board = self._board
        return bool(board is not None and board.switches[name])

    @property
    def laser_on(self) -> bool:
        """Whether the laser is on (a queued CMD_LASER_ON has run)."""
        return self._switch_state("laser")

    @property
    def pump_on(self) -> bool:
        """Whether the pump is on."""
        return self._switch_state("pump")

    @property
    def valve_on(self) -> bool:
        """Whether the valve is open."""
        return self._switch_state("valve")
