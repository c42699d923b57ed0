"""The fake Marlin: Marlin 2.1 on a RAMPS 1.4, configured in joint space, no kinematics.

X, Y and Z are the arm's joints in order, in degrees or millimetres
(:mod:`drivers.sim.firmware.marlin_axes` has the table).

- Position: Marlin's float logical position. At power-up the board believes
  it stands at the minimum corner (each joint's lower limit: ``X_MIN_POS``
  ...; ``M114`` gives ``X:-120.00 Y:-140.00 Z:0.00 Count X:-5333 Y:-6222 Z:0``
  on VICRA) until ``G92``, wherever the arm is; the host declares the real
  pose with ``G92``. A move's steps are the rounded absolute step target minus
  the planned step position, so rounding never accumulates.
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
- Soft endstops: none in effect. Marlin applies them only to homed axes and
  this arm never homes, so every move is taken (the host's own check is the
  guard). ``G92`` shifts the logical position at once, queued moves or not (a
  workspace offset: the native position and ``Count`` stay) and prints M114's
  report.
- Host protocol (:mod:`drivers.sim.firmware.gcode`): optional
  ``N<n> ... *<checksum>`` (XOR of every byte before ``*``), ``M110 N<n>``,
  ``Error:...`` + ``Resend: <n>`` + ``ok`` for a bad checksum, a line out of
  sequence, or a numbered line without checksum; a line numbered as the last
  one taken or the one before (a resend already in transit) is ignored without
  a word; an unnumbered line's checksum is dropped. ``M999`` asks for the next
  line again (``Resend: <n>``, ``ok``, then its own ``ok``). Comments after
  ``;`` are dropped before the checksum is checked, as in Marlin. A line longer
  than ``MAX_CMD_SIZE`` (96) is cut to 95 characters (more in :mod:`.gcode`).
  Unknown commands (lower case ones too) answer ``echo:Unknown command: "<cmd>"``,
  the bytes as sent, and ``ok``.
- Keepalive: while a command waits (full buffer, ``M400``, ``G4``, ``M84``),
  ``echo:busy: processing`` is printed every ``M113`` seconds, 2 by default, in
  wall-clock time.
- Emergency parser: ``M112`` and ``M410`` act the moment their line arrives, even
  while another command waits. ``M410`` stops the steppers where they are (the
  running block is cut, the rest dropped; the position becomes what they did).
  ``M112`` prints ``echo:M112 Shutdown`` and ``Error:Printer halted. kill()
  called!``; as Marlin's ``kill()``, the steppers run on for ``KILL_OVERRUN_S``
  (0.6 s, so that the message gets out), then the arm is halted. From then on the
  board says nothing at all (a killed Marlin loops in ``kill()`` until reset).

Commands: ``G0``/``G1`` X Y Z F, ``G4`` P(ms)/S(s) (waits for the planner,
then dwells; the arm holds still while simulated time passes), ``G90``/``G91``,
``G92`` (waits for the planner, then sets the logical position and the step
counts, no motion), ``M17``, ``T<n>`` (accepted), ``M18``/``M84`` (wait for the planner
and accepted: a simulated motor keeps its holding torque, so disabling loses
no position), ``M84 S<s>`` (inactivity timeout, accepted), ``M110``, ``M112``,
``M113 S<s>``, ``M114`` (``X:.. Y:.. Z:.. Count X:.. Y:.. Z:..``: the planned
position and steps), ``M115`` (Marlin 2.1.2.1's ``Cap:`` lines), ``M203`` (set
or report), ``M999``, ``M280 P0 S<deg>`` (tool servo, 0..180 deg,
:meth:`SimArm.set_tool`), ``M280 P1 S<deg>`` (gripper servo: S0 closed, S180
fully open, width linear), ``M400``, ``M410``. Servo angles are whole degrees,
as Marlin's ``value_int`` reads them; S from 544 is a pulse width in us, a
negative S detaches the servo (it stays), and before any S a servo reads 93.
``M280`` acts at once and does not wait for queued moves (send ``M400`` first).
``G28`` is not modelled (real Marlin without endstops runs a homing).
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING

from drivers.sim.arm import SimHaltedError
from drivers.sim.firmware import gcode
from drivers.sim.firmware.marlin_axes import (
    DEFAULT_FEEDRATE,
    SERVO_MAX_DEG,
    Block,
    banner,
    block_duration,
    feedrate_report,
    firmware_info,
    marlin_axes,
    servo_angle,
)
from drivers.sim.firmware.pty_server import JOIN_S, Board, PtyFirmware

if TYPE_CHECKING:
    from drivers.sim.arm import SimArm

_log = logging.getLogger(__name__)

BLOCK_BUFFER_SIZE = 16          # Marlin's planner ring buffer (holds 15 blocks)
SERVO_POWER_UP_DEG = 93         # M280 P<n> before any S: the 1500 us default pulse, read back
KILL_OVERRUN_S = 0.6            # kill()'s minkill lets the steppers run on this long (sim s)
KILLED_MESSAGE = "Error:Printer halted. kill() called!"
MARLIN_FAULTS = ("stray_ok", "lost_ok", "dropped_move", "restart", "garbage", "silent")
_LINE_FAULTS = tuple(f for f in MARLIN_FAULTS if f != "restart")   # strike as a move runs
_BUFSIZE = 4                    # Marlin's command queue (ADVANCED_OK's B)
_GARBAGE_BYTES = 24             # length of a "garbage" fault's line of noise

_Handler = Callable[[str, gcode.Params], None]


class _MarlinBoard(Board):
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
        self._cv = threading.Condition()
        self._blocks: deque[Block] = deque()  # the running block stays until done
        self._killed = bool(self._arm.halted)
        self._cut_at: float | None = None     # wall time M410 / kill() stop the steppers
        self._lines: queue.Queue[str] = queue.Queue()
        self._reader = gcode.LineReader()      # serial thread
        # protocol and motion state (command thread; counts shared under _cv)
        self._last_line = 0
        self._keepalive_s = keepalive_s
        self._absolute = True
        self._feedrate = DEFAULT_FEEDRATE
        self._max_feedrate = [a.max_feedrate for a in self._axes]
        # Marlin powers up believing it is at the minimum corner (not a whole step);
        # G92 only shifts the logical position against the native one.
        self._position = [a.lo for a in self._axes]        # logical (what M114 reports)
        self._native = [a.lo for a in self._axes]
        self._planned_steps = [round(a.lo * a.steps_per_unit) for a in self._axes]
        self._counts = list(self._planned_steps)        # steps done by the arm
        self._running: Block | None = None             # the block the planner waits out
        self._servo_deg = [SERVO_POWER_UP_DEG] * 2      # tool, gripper: as M280 reads back
        self._handlers: dict[str | None, _Handler] = {
            "G0": self._g1_move, "G1": self._g1_move, "G4": self._g4_dwell,
            "G90": self._g90_absolute, "G91": self._g91_relative, "G92": self._g92_set_position,
            "M17": self._accept, "M18": self._m84_disable, "M84": self._m84_disable,
            "M110": self._m110_line_number, "M112": self._m112_kill, "M113": self._m113_keepalive,
            "M114": self._m114_position, "M115": self._m115_info, "M203": self._m203_feedrate,
            "M280": self._m280_servo, "M400": self._m400_finish_moves,
            "M410": self._m410_quick_stop, "M999": self._m999_resend, "T0": self._accept,
        }
        self._threads = [
            threading.Thread(target=self._run_commands, name="marlin-commands", daemon=True),
            threading.Thread(target=self._run_planner, name="marlin-planner", daemon=True),
        ]

    # --- board ----------------------------------------------------------------------------
    def start(self) -> None:
        for line in banner(self._fw.version, self._axes, self._max_feedrate):
            self._say(line)
        for thread in self._threads:
            thread.start()

    def shutdown(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        for thread in self._threads:
            if thread.is_alive():
                thread.join(JOIN_S)

    def feed(self, data: bytes) -> None:
        for line in self._reader.lines(data):
            self._fw.received.append(line)
            if gcode.is_emergency_stop(line):
                if not self._killed:
                    self._say("echo:M112 Shutdown")
                    self._kill()
                continue
            if gcode.is_move(line) and self._fw._faults.take("restart"):
                self._fw._reboot()               # this board is gone; the rest is lost
                return
            if gcode.is_quick_stop(line):
                self._quick_stop()               # at once; the line is still run for its ok
            self._lines.put(line)

    # --- output ---------------------------------------------------------------------------
    def _say(self, line: str) -> None:
        self._fw._send(line.encode("latin-1", "replace") + b"\n")

    def _ok(self, line: str | None = None) -> None:
        """``ok`` for ``line``: with ADVANCED_OK, ``ok N<n> P<planner> B<buffer>`` (N, as
        sent, only for a numbered line); the ok after a resend request is always bare."""
        if not (self._fw.advanced_ok and line is not None):
            self._say("ok")
            return
        number = gcode.line_number_as_sent(line)
        with self._cv:
            planner_free = BLOCK_BUFFER_SIZE - 1 - len(self._blocks)
        buffer_free = max(_BUFSIZE - 1 - self._lines.qsize(), 0)
        prefix = "ok" if number is None else f"ok N{number}"
        self._say(f"{prefix} P{planner_free} B{buffer_free}")

    def _line_error(self, message: str) -> None:
        """Marlin's gcode_line_error: the error, a resend request, and ``ok``."""
        self._say(f"Error:{message}{self._last_line}")
        self._request_resend()

    def _request_resend(self) -> None:
        """Marlin's flush_and_request_resend: ``Resend: <last + 1>`` and a bare ``ok``."""
        self._say(f"Resend: {self._last_line + 1}")
        self._ok()

    # --- kill -----------------------------------------------------------------------------
    def _kill(self, halt_arm: bool = True) -> None:
        """M112 or a halted arm: nothing more is read or answered. As Marlin's kill(),
        the steppers run on for ``KILL_OVERRUN_S`` (the planner cuts the motion there
        and halts the arm); with nothing moving the arm is halted at once."""
        with self._cv:
            self._killed = True
            moving = self._running is not None and halt_arm
            if moving:
                self._cut_at = time.monotonic() + KILL_OVERRUN_S * self._fw.time_scale
            else:
                self._blocks.clear()
                self._cut_at = time.monotonic() if self._running is not None else None
            self._cv.notify_all()
        if halt_arm and not moving:
            self._halt_arm()
        self._say(KILLED_MESSAGE)

    def _halt_arm(self) -> None:
        try:
            self._arm.halt()
        except Exception:
            _log.exception("arm.halt() failed")

    def _quick_stop(self) -> None:
        """M410: drop every planned block and stop the running one where it is; the
        position becomes what the steppers did (Marlin's quickstop_stepper)."""
        with self._cv:
            if self._running is not None:         # the planner cuts it and syncs
                while len(self._blocks) > 1:
                    self._blocks.pop()
                self._cut_at = time.monotonic()
            else:
                self._blocks.clear()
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

    def _queue_block(self, block: Block) -> bool:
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
        if self._killed:                          # a killed Marlin reads nothing more
            return
        try:
            command, self._last_line = gcode.strip_line_number(line, self._last_line)
        except gcode.DuplicateLine:               # a resend already in transit: dropped
            return
        except gcode.LineError as error:
            self._line_error(str(error))
            return
        code, params = gcode.parse_command(command)
        handler = self._handlers.get("T0" if code and code[0] == "T" else code)
        if handler is None:                       # echoed as it came, bytes and all
            self._say(f'echo:Unknown command: "{command}"')
            self._ok(line)
            return
        fault = self._fw._faults.take(*_LINE_FAULTS) if code in ("G0", "G1") else None
        self._strike_before_ok(fault)
        if fault != "dropped_move":               # dropped: acknowledged, never planned
            handler(command, params)
        if not (self._killed or self._stop.is_set()) and fault != "lost_ok":
            self._ok(line)

    def _strike_before_ok(self, fault: str | None) -> None:
        """What an injected fault does before the move runs (:meth:`FakeMarlin.inject`)."""
        if fault == "silent":
            self._fw._silent = True               # from here on nothing reaches the host
        elif fault == "stray_ok":                 # a reply to an earlier line, or noise
            self._say(f"ok N{self._last_line - 1} P{BLOCK_BUFFER_SIZE - 1} B{_BUFSIZE - 1}"
                      if self._fw.advanced_ok else "ok")
        elif fault == "garbage":
            noise = self._fw._faults.noise(_GARBAGE_BYTES)
            self._fw._send(bytes(b | 0x80 for b in noise) + b"\n")   # no line ends inside

    # --- G-code handlers (command thread) -------------------------------------------------
    def _accept(self, command: str, params: gcode.Params) -> None:
        """M17 (motors are always on here), T<n> (no tools to change)."""

    def _g1_move(self, command: str, params: gcode.Params) -> None:
        feedrate = params.get("F")
        if feedrate is not None and feedrate > 0:
            self._feedrate = feedrate / 60.0
        target = list(self._position)
        for i, axis in enumerate(self._axes):
            value = params.get(axis.letter)
            if value is None:
                continue
            target[i] = value if self._absolute else self._position[i] + value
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
            duration = block_duration(self._axes, steps, self._feedrate, self._max_feedrate)
            self._queue_block(Block(steps, duration))

    def _g4_dwell(self, command: str, params: gcode.Params) -> None:
        seconds = 0.0
        if params.get("P") is not None:
            seconds = params["P"] / 1000.0
        if params.get("S") is not None:
            seconds = params["S"]
        if seconds > 0 and self._queue_block(Block((0,) * len(self._axes), seconds)):
            self._wait(self._planner_empty)

    def _g90_absolute(self, command: str, params: gcode.Params) -> None:
        self._absolute = True

    def _g91_relative(self, command: str, params: gcode.Params) -> None:
        self._absolute = False

    def _g92_set_position(self, command: str, params: gcode.Params) -> None:
        with self._cv:                 # a workspace offset, at once: native and Count stay
            for i, axis in enumerate(self._axes):
                value = params.get(axis.letter)
                if value is not None:
                    self._position[i] = value
        self._m114_position(command, {})          # Marlin 2.1's G92 reports the position

    def _m84_disable(self, command: str, params: gcode.Params) -> None:
        """M18/M84: disable motors (a no-op here) once moves are done; S sets the timeout."""
        if "S" in params or any(a.letter in params for a in self._axes):
            return
        self._wait(self._planner_empty)

    def _m110_line_number(self, command: str, params: gcode.Params) -> None:
        if params.get("N") is not None:
            self._last_line = int(params["N"])

    def _m112_kill(self, command: str, params: gcode.Params) -> None:
        self._kill()

    def _m113_keepalive(self, command: str, params: gcode.Params) -> None:
        if params.get("S") is None:
            self._say(f"echo:M113 S{self._keepalive_s:g}")
        else:
            self._keepalive_s = float(min(max(int(params["S"]), 0), 60))

    def _m114_position(self, command: str, params: gcode.Params) -> None:
        # Marlin 2.1 reports the planner's step position (what is planned, in machine
        # steps): after M400 that is what the steppers did.
        with self._cv:
            counts = list(self._planned_steps)
        position = " ".join(f"{a.letter}:{p + 0.0:.2f}"
                            for a, p in zip(self._axes, self._position, strict=True))
        count = " ".join(f"{a.letter}:{c}" for a, c in zip(self._axes, counts, strict=True))
        self._say(f"{position} Count {count}")          # no E: EXTRUDERS 0

    def _m115_info(self, command: str, params: gcode.Params) -> None:
        for line in firmware_info(self._fw.version):
            self._say(line)

    def _m203_feedrate(self, command: str, params: gcode.Params) -> None:
        changed = False
        for i, axis in enumerate(self._axes):
            value = params.get(axis.letter)
            if value is not None and value > 0:
                self._max_feedrate[i] = value
                changed = True
        if not changed:
            self._say(feedrate_report(self._axes, self._max_feedrate))

    def _m280_servo(self, command: str, params: gcode.Params) -> None:
        index = params.get("P")
        if index is None:
            return
        index = int(index)
        if index not in (0, 1):
            self._say(f"Error:Servo {index} out of range")
            return
        if params.get("S") is None:
            self._say(f"echo: Servo {index}: {self._servo_deg[index]}")
            return
        angle_deg = servo_angle(int(params["S"]))
        if angle_deg is None:                     # S-1: the servo is detached, it stays
            return
        self._servo_deg[index] = int(angle_deg)
        rig = self._arm.rig
        try:
            if index == 0:
                lo, hi = rig.tool_limits
                self._arm.set_tool(min(max(math.radians(angle_deg), lo), hi))
            else:
                self._arm.set_gripper(rig.gripper_max_width * angle_deg / SERVO_MAX_DEG)
        except SimHaltedError:
            self._kill(halt_arm=False)

    def _m999_resend(self, command: str, params: gcode.Params) -> None:
        """M999: back to running (a stopped board; this one never stops) and, unless
        ``S1``, ask for the line after the last one again."""
        if not params.get("S"):
            self._request_resend()

    def _m400_finish_moves(self, command: str, params: gcode.Params) -> None:
        self._wait(self._planner_empty)

    def _m410_quick_stop(self, command: str, params: gcode.Params) -> None:
        """The emergency parser stopped the steppers; the ok waits for the position sync."""
        self._wait(self._planner_empty)

    # --- planner thread -------------------------------------------------------------------
    def _run_planner(self) -> None:
        joints = [a.joint for a in self._axes]
        clock = 0.0                                 # wall time the last block ended
        while True:
            with self._cv:
                while not (self._stop.is_set() or self._blocks):
                    self._cv.wait(0.5)
                if self._stop.is_set():
                    return
                block = self._blocks[0]
                last = len(self._blocks) == 1      # the arm comes to rest after the last block
                self._running = block
            start = max(clock, time.monotonic())
            end = start + block.duration_s * self._fw.time_scale
            cut = self._block_cut(end)
            fraction = 1.0 if cut is None else \
                min(max((cut - start) / (end - start), 0.0), 1.0) if end > start else 0.0
            done = tuple(round(s * fraction) for s in block.steps)
            clock = end if cut is None else cut
            if fraction > 0:
                self._run_block(joints, Block(done, block.duration_s * fraction),
                                last or cut is not None)
            with self._cv:
                self._running = None
                self._counts = [c + s for c, s in zip(self._counts, done, strict=True)]
                if self._blocks and self._blocks[0] is block:
                    self._blocks.popleft()
                halt = self._killed and (cut is not None or not self._blocks)
                if cut is not None or halt:        # M410 or kill(): the rest is dropped
                    self._blocks.clear()
                    self._cut_at = None
                    if not self._killed:
                        self._sync_to_steppers()
                self._cv.notify_all()
            if halt:
                self._halt_arm()

    def _block_cut(self, end: float) -> float | None:
        """Wait until the running block's wall-clock ``end``; the wall time the steppers
        were stopped at before it (M410, kill()), or None when the block ran whole."""
        with self._cv:
            while not self._stop.is_set():
                limit = end if self._cut_at is None else min(end, self._cut_at)
                remaining = limit - time.monotonic()
                if remaining <= 0:
                    return None if self._cut_at is None or self._cut_at >= end else self._cut_at
                self._cv.wait(remaining)
            return time.monotonic()

    def _run_block(self, joints: list[str], block: Block, last: bool) -> None:
        """One block (or what of it ran before a stop) on the arm."""
        try:
            self._arm.move_steps(dict(zip(joints, block.steps, strict=True)), block.duration_s,
                                 settle=last)
        except SimHaltedError:
            if not self._killed:
                self._kill(halt_arm=False)
        except Exception:
            _log.exception("arm.move_steps failed on %s", block)


class FakeMarlin(PtyFirmware):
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
    """

    version = "Marlin 2.1.2.1 (pointgrasp simulated RAMPS 1.4)"

    def __init__(self, arm: SimArm, *, time_scale: float = 1.0, boot_delay_s: float = 0.2,
                 reset_on_connect: bool = True, keepalive_s: float = 2.0,
                 advanced_ok: bool = False, seed: int = 0):
        self.axes = marlin_axes(arm)
        self.keepalive_s = float(keepalive_s)
        self.advanced_ok = bool(advanced_ok)
        self.received: list[str] = []          # every line the board got, M112/M410 too
        self._silent = False
        super().__init__(arm, time_scale=time_scale, boot_delay_s=boot_delay_s,
                         reset_on_connect=reset_on_connect, name="marlin", seed=seed)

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
        self._faults.arm(fault)

    def _send(self, data: bytes) -> None:
        if not self._silent:
            super()._send(data)

    def _reboot(self) -> None:
        """A restart while a host is connected (a brown-out, a watchdog): boot again."""
        self._boot(force=True)

    def _make_board(self) -> Board:
        return _MarlinBoard(self, self.keepalive_s)
