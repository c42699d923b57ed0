"""Dobot Arm V1.0 with the open-dobot firmware (FPGA board, firmware 1.2.2).

:class:`DobotRobot` is the :class:`~drivers.robots.base.Robot` over open-dobot's binary
protocol at 115200 baud, as :class:`drivers.sim.firmware.FakeOpenDobot`
implements it (written from the firmware, checked against the real firmware 1.2.2 on a
simulated board). The frames and slices are those of
:mod:`drivers.robots.dobot_protocol`; how a request is sent, resent and answered
is told in :mod:`drivers.robots.dobot_link`.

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
- The firmware assumed is open-dobot 1.2.2 as users flash it (``CMD_QUEUE_SIZE``
  200, so 199 slices; the newest open-dobot queues 100 and has a command 13, not
  used here). Its counters add each slice's steps, reported by the FPGA two
  frames after the slice, signed by the direction byte of the *previous* slice
  it sent (``prevMotorDirections``); an idle frame (``writeSpiRest``) leaves
  that record alone. So a slice followed by an idle frame is counted with the
  directions of the slice before it: on a fresh board a lone 44-step base slice
  counted -44, and a move whose second slice came one frame late, or whose slow
  joint stepped only in the last slice after an empty one, was miscounted the
  same way. The driver avoids it by never letting a direction change ride on a
  slice with steps: all the slices of a move carry one direction byte
  (:func:`~drivers.robots.dobot_protocol.move_control`: a joint that does not
  move, or has no step in a slice, keeps its bit), and when that byte differs
  from the last slice's (or is unknown: at connection, after a stop) an empty
  slice with the new byte goes first. Every slice with steps is then preceded
  by one with its directions, and it is counted right whenever the next slice
  comes, whatever the host's latency.
- The idle frames of 1.2.2 carry the servo values of the last ``CMD_STEPS`` the
  board *received* with their bytes swapped (``writeSpiRest`` writes them high
  byte first; the slices' frames low byte first): after a move the gripper
  and the tool would be sent elsewhere (tool 512 as 2, gripper 480 as 57345)
  until the next one. So every batch of slices ends with an empty slice whose
  set-points are byte-swapped
  (:func:`~drivers.robots.dobot_protocol.idle_servo_value`): its own frame
  carries them swapped, once (20 ms), and every idle frame after it the right
  values. An idle frame inside a move (the host was late with a slice) still
  carries them swapped; the firmware leaves no way around that.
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
  a slice without steps and the byte-swapped one after it. The driver starts
  with the tool at 0 deg and the gripper open, as a freshly booted 1.2.2 sends
  them in its idle frames.
- Never two ``CMD_GET_COUNTERS`` in one FPGA frame: 1.2.2 then misses the next
  frame and loses its step report (:mod:`drivers.robots.dobot_link`).
- A stop is never written behind other bytes: 1.2.2 gathers the bytes that come
  between its serial windows and drops all of them when the first is ``0xFF``,
  so a stop behind ``0xFF x 20`` in one write was lost 9 times in 25 on the
  simulated board (:mod:`drivers.robots.dobot_link`). :meth:`DobotRobot.stop`
  and the fault path write ``CMD_EMERGENCY_STOP`` first and ``0xFF x 20``
  after it, and send the stop again (to confirm it) only
  :data:`~drivers.robots.dobot_link.BURST_GAP_S` later.
- On a fault (a timeout, a lost link, a babbling line, a garbled reply to a
  queued command, counters that do not reach the target or leave its way,
  counters that are not where the driver left them, which means the board
  reset) the driver sends ``CMD_EMERGENCY_STOP`` and ``0xFF x 20``, the stop
  again, and raises a typed
  :class:`~drivers.robots.serial_link.RobotError` naming the port and the last
  command; it then refuses every call until a new one connects.

Not covered: the RAMPS port of open-dobot (``CMD_BOARD_VERSION`` = 1, period
coefficient 20000) is refused at connection; ``CMD_CALIBRATE_JOINT`` (homing
on the limit switches) and ``CMD_SWITCH_TO_ACCEL_REPORT_MODE`` are not sent;
the vendor firmware (9600 baud, 42-byte float frames) is not implemented.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

from drivers.robots.dobot_link import BURST_GAP_S, READ_POLL_S, WRITE_TIMEOUT_S, DobotLink
from drivers.robots.dobot_protocol import (
    BOARD_FPGA,
    BOARD_QUEUE_SLOTS,
    GRIPPER_RANGE,
    MAX_EXACT_SLICE_STEPS,
    READY_MAGIC,
    RESYNC,
    SLICE_S,
    DobotCommand,
    DobotReplyError,
    check_reply,
    encode_frame,
    encode_steps_payload,
    gripper_value,
    idle_servo_value,
    move_control,
    plan_slices,
    tool_value,
)
from drivers.robots.serial_link import (
    FirmwareError,
    RobotError,
    RobotProtocolError,
    RobotTimeoutError,
    check_durations,
)

if TYPE_CHECKING:
    from drivers.rigs import RigSpec

__all__ = ["DEFAULT_BAUDRATE", "DEFAULT_RETRIES", "DEFAULT_TIMEOUT_S", "DobotRobot"]

_log = logging.getLogger(__name__)

DEFAULT_BAUDRATE = 115200
DEFAULT_TIMEOUT_S = 0.2           # one reply: 4 tries x 0.2 s, a silent board faults in < 1 s
DEFAULT_RETRIES = 3               # resends of a request without a valid reply
BOOT_QUIET_S = 0.05               # after the boot, this much silence: old READYs all answered
STOP_BUDGET_S = 0.8               # stop(): confirming the stop and reading the counters
STOP_SETTLE_SLICES = 5            # after a stop, counters unchanged this many slices: settled
AMBIGUOUS_CHECK_SLICES = 3        # after a resent slice: counters must hold this many slices


class DobotRobot(DobotLink):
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
        check_durations(timeout_s=timeout_s, boot_timeout_s=boot_timeout_s,
                        servo_wait_s=servo_wait_s)
        super().__init__(rig, port, position, timeout_s=timeout_s, retries=retries)
        self.baudrate = int(baudrate)
        self.boot_timeout_s = float(boot_timeout_s)
        self.servo_wait_s = float(servo_wait_s)
        self.board_version: int | None = None
        self._spu = tuple(j.steps_per_unit for j in rig.joints)
        self._gripper = GRIPPER_RANGE[1]                 # open
        self._tool = 0
        self._counters = self._steps_of(self.logical)
        self._control: int | None = None          # direction byte of the last slice queued
        self._control_lock = threading.Lock()     # a stop clears it between check and set
        self._in_flight: tuple[tuple[int, ...], tuple[int, ...]] | None = None
        self._open(READ_POLL_S)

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
        self._check_move(delta, speed)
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
        control = move_control(steps, self._control)
        # Each request takes the lock on its own, so stop() can come in between.
        self._check_counters(generation)
        start = self._counters
        expected = tuple(c + s for c, s in zip(start, steps, strict=True))
        self._in_flight = (start, expected)        # where a stop may find the counters
        ambiguous = self.stats.ambiguous
        if control != self._control:               # the direction change rides on no steps
            self._queue_slice((0, 0, 0), generation, control)
        for piece in slices:
            self._queue_slice(piece, generation, control)
        self._queue_idle_servos(generation)
        self.last_command = summary + f" in {len(slices)} slices"
        queued = min(len(slices) + 2, BOARD_QUEUE_SLOTS)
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

        The stop and ``0xFF x 20`` after it are written first, before anything is
        read or drained. The queue is cleared and the running slice finishes; the
        driver then confirms the stop (:data:`~drivers.robots.dobot_link.BURST_GAP_S`
        after the first: never among the ``0xFF`` bytes, which would drop it) and
        reads the counters, so the logical position is where the firmware got to,
        and it stays usable. When the stop cannot be confirmed
        within :data:`STOP_BUDGET_S` (a silent, babbling or vanished port), or the
        counters are not on the way of the move it cut short, the driver is faulted.
        Best effort: problems are logged, not raised, so the error that made the
        caller stop is the one it sees; it returns within :data:`STOP_BUDGET_S` and
        a write, whatever the port does.
        """
        if self._closed:
            return
        with self._control_lock:
            self._stops += 1                       # a move in another thread stops asking
            self._control = None                   # which slices ran is unknown
        try:                                       # behind 0xFF it may be dropped with them
            self._write(encode_frame(DobotCommand.EMERGENCY_STOP)[0] + RESYNC,
                        "CMD_EMERGENCY_STOP")
        except RobotError as error:
            _log.warning("%s: emergency stop not sent: %s", self.port, error)
            return
        if self._fault is not None:
            return                                 # sent; a faulted driver reads nothing more
        sent = time.monotonic()
        deadline = sent + STOP_BUDGET_S
        if not self._io.acquire(timeout=STOP_BUDGET_S):
            error = self._fail(self._error(RobotTimeoutError, "emergency stop sent, not "
                                           "confirmed: the link stayed busy"))
            _log.warning("%s: %s", self.port, error.reason)
            return
        try:
            time.sleep(max(0.0, sent + BURST_GAP_S - time.monotonic()))
            self._exchange(DobotCommand.EMERGENCY_STOP, b"", "CMD_EMERGENCY_STOP",
                           repeatable=True, deadline=deadline)
            self._adopt_counters(deadline)
        except RobotError as error:
            _log.warning("%s: emergency stop not confirmed: %s", self.port, error)
        finally:
            self._io.release()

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
        self._use_nonblocking_writes(WRITE_TIMEOUT_S)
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
    def _queue_slice(self, piece: Sequence[int], generation: int, control: int,
                     servos: tuple[int, int] | None = None) -> None:
        """Queue one slice; while the queue is full, send it again a slice time later.

        ``control`` is its direction byte, ``servos`` the set-points it carries
        (default the driver's). A full queue frees a slot every 20 ms; one that
        stays full for ``timeout_s`` and a few slices more means the board stopped
        running slices: a fault. The lock is taken per request, never across the
        waits, so :meth:`stop` gets in.
        """
        gripper, tool = (self._gripper, self._tool) if servos is None else servos
        payload = encode_steps_payload(piece, gripper, tool, control)
        text = ("CMD_STEPS " + " ".join(f"{n}={s:+d}" for n, s in
                                        zip(self.joint_names, piece, strict=True))
                + f" dir={control:03b} gripper={gripper} tool={tool}")
        deadline = time.monotonic() + self.timeout_s + 4 * SLICE_S
        while True:
            if self._request(DobotCommand.STEPS, payload, text, repeatable=False,
                             generation=generation)[0]:
                self.stats.slices += 1
                with self._control_lock:           # a stop since may have cleared it
                    if self._stops == generation:
                        self._control = control
                return
            self.stats.queue_full += 1
            if time.monotonic() >= deadline:
                raise self._fail(self._error(RobotTimeoutError, "the board's queue stayed "
                                             "full: it runs no slices"))
            time.sleep(SLICE_S)

    def _queue_idle_servos(self, generation: int) -> None:
        """The empty slice that ends a batch: the idle frames after it carry the servos."""
        self._queue_slice((0, 0, 0), generation, 0 if self._control is None else self._control,
                          (idle_servo_value(self._gripper), idle_servo_value(self._tool)))

    def _servo_slice(self, gripper: int, tool: int) -> None:
        generation = self._stops
        self._gripper, self._tool = gripper, tool
        self._queue_slice((0, 0, 0), generation, 0 if self._control is None else self._control)
        self._queue_idle_servos(generation)
        time.sleep(3 * SLICE_S + self.servo_wait_s)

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
        count as settled once two readings :data:`STOP_SETTLE_SLICES` slices apart
        or more agree.
        They must be where the driver left them or on the way of the move the stop
        cut short: anything else is a reset, and a fault.
        """
        now, since = self._get_counters(deadline=deadline), time.monotonic()
        while True:
            if time.monotonic() + SLICE_S >= deadline:
                raise self._fail(self._error(
                    RobotTimeoutError, f"the counters did not settle within "
                    f"{STOP_BUDGET_S:g} s of the stop (last {now}); position unknown"))
            time.sleep(SLICE_S)
            last, now = now, self._get_counters(deadline=deadline)
            if now != last:
                since = time.monotonic()
            elif time.monotonic() - since >= STOP_SETTLE_SLICES * SLICE_S:
                break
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

    def _steps_of(self, q: Mapping[str, float]) -> tuple[int, int, int]:
        return tuple(round(q[name] * spu) for name, spu in zip(self.joint_names, self._spu,
                                                                strict=True))


def _on_the_way(counters: Sequence[int], start: Sequence[int], end: Sequence[int]) -> bool:
    """Whether every counter lies between its ``start`` and ``end`` (both included)."""
    return all(min(s, e) <= c <= max(s, e) for c, s, e in zip(counters, start, end, strict=True))

