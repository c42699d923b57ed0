"""The fake open-dobot firmware (FPGA board, firmware 1.2.2) on a pseudo-terminal.

The frames are in :mod:`drivers.sim.firmware.dobot_frames`; what the board does
with them:

- Parsing is byte by byte, as in the firmware: a first byte above 12 is dropped
  at once. Otherwise bytes are gathered until the command's length is reached.
  There is no timeout. A bad CRC drops the whole frame silently: no reply, so
  the host times out and resends. To resynchronise after line noise, a host
  sends 20 bytes of ``0xFF``: they complete any partial frame (at most 19 bytes
  short), which then fails its CRC, and every ``0xFF`` after it is dropped as an
  invalid command byte.
- ``CMD_STEPS`` queues one 20 ms slice; the queue runs as 1.2.2's main loop, one
  FPGA frame every 20 ms while anything is going on. Each frame takes the step
  report of the slice sent two frames before (``readSpi``) and counts it with the
  older byte of the firmware's direction record (``prevMotorDirections``), then
  sends the next slice (``writeSpi``: the record moves on) or, with the queue
  empty, an idle frame (``writeSpiRest``: the record stays). So a slice followed
  by an idle frame is counted with the direction byte of the slice before it.
  After power-up the record is 0; neither ``CMD_EMERGENCY_STOP`` nor
  ``CMD_SET_COUNTERS`` touches it. The arm is turned by each slice's steps in the
  directions of its own byte, as the FPGA turns the motors.
- Gripper (208 closed .. 480 open, width linear, clamped) and tool (0..1024 for
  0..180 deg, clamped) take each slice's set-points when it runs; the idle
  frames carry those of the last ``CMD_STEPS`` received (taken or refused) with
  their bytes swapped, as ``writeSpiRest`` sends them (at power-up 480 and 0).
- The queue is the firmware's ring buffer of ``CMD_QUEUE_SIZE`` 200 with one
  slot free: 199 entries. A slice leaves it when it is sent. A full queue
  answers 0, the host resends later. Laser, pump and valve switches go through
  the same queue: those right behind a slice run in its frame, one at the head
  runs in a frame of its own in which the Mega sends the FPGA nothing (``bad``
  in :meth:`FakeOpenDobot.fpga_status`).
- ``CMD_EMERGENCY_STOP`` clears the queue and stops a calibration. The slices
  already sent run and are reported, and the board keeps accepting commands
  (the firmware has no latched stop).
- ``CMD_GET_COUNTERS`` gives the steps counted since power-up (from 0) or since
  ``CMD_SET_COUNTERS``.
- If the arm is halted (:meth:`SimArm.halt`, by another client), every slice
  fails: the queue empties and the counters stop. The firmware cannot tell, so
  it keeps answering as before.
- The simulated arm has no accelerometers and no limit switches. Accelerometer
  reads give six zeros (1.2.2 reads only the two X channels, once at boot; the
  bundle's board gives zeros too). ``CMD_CALIBRATE_JOINT`` clears the queue,
  answers, and, for a pin below 13, starts 1.2.2's calibrator, which sends its
  slice every frame instead of the queue's until ``CMD_EMERGENCY_STOP``: the
  joint at its forward period the way control bit 2 says or, with control bit
  4 (a low pin is "hit"), backing off with direction byte 0; no switch is ever
  hit. Its slices carry the servo values as received (``0xe001`` on a fresh
  board). A joint field of 3 is refused silently.
- Not modelled (timing): 1.2.2 parses serial bytes only in part of each frame;
  bytes that come in the gap are gathered, and the first whole frame's handler
  drops what came behind it (a frame behind ``0xFF`` bytes or behind another
  frame in one burst is lost about one time in three); two 14-byte replies in
  one frame make it miss the next frame's step report. The fake parses every
  byte as it comes and answers at once.
- The RAMPS port of open-dobot (``CMD_BOARD_VERSION`` = 1, period coefficient
  20000) is not emulated.
- Faults on request (:meth:`FakeOpenDobot.inject`): garbage before a reply, a
  babbling or silent line, a lost reply, a reply to an earlier request, a slice
  acknowledged and dropped, a reset; :attr:`FakeOpenDobot.received` records the
  frames the board took.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING

from drivers.sim.arm import SimHaltedError
from drivers.sim.firmware import dobot_frames as frames
from drivers.sim.firmware.dobot_frames import OpenDobotCommand
from drivers.sim.firmware.pty_server import JOIN_S, Board, Pacer, PtyFirmware

if TYPE_CHECKING:
    from drivers.sim.arm import SimArm

_log = logging.getLogger(__name__)

DOBOT_QUEUE_SIZE = 200          # open-dobot CMD_QUEUE_SIZE (ring buffer, holds 199)
SLICE_S = 0.020                 # one open-dobot slice: the FPGA's 50 Hz window (s)
DOBOT_GRIPPER_RANGE = (208, 480)  # open-dobot servoGrab: closed .. open
DOBOT_TOOL_MAX = 1024           # open-dobot servoRot: 0 .. 1024 for 0 .. 180 deg
_GARBAGE_BYTES = 5              # line noise a "garbage" fault puts before an answer


class _DobotBoard(Board):
    """One boot of the fake open-dobot firmware: frame parser, queue, slice executor."""

    def __init__(self, firmware: FakeOpenDobot):
        self._fw = firmware
        self._arm = firmware.arm
        self._joints = tuple(firmware.arm.joints)
        self._stop = threading.Event()
        self._cv = threading.Condition()
        self._queue: deque[frames.Slice | frames.Switch] = deque()
        self._pacer = Pacer(firmware.time_scale, self._stop)
        self._rx = bytearray()
        self._counters = [0, 0, 0]               # motorPosition*: 0 at power-up
        self._applied_gripper: int | None = None
        self._applied_tool: int | None = None
        self._made = [0, 0, 0]                   # steps made, signed by the direction bits
        self._unsettled = False                  # the arm is mid-motion (no rest after it yet)
        self._idle_since: float | None = None    # monotonic time the frames stopped
        self._fpga = {"move_grip": 0, "move_tool": 0, "frames": 0, "moves": 0, "rests": 0,
                      "bad": 0}                  # as the harness's FPGA model counts them
        self._reset_firmware_state()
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

    def _reset_firmware_state(self) -> None:
        """1.2.2's power-up values: direction record 0, servos as its idle frames send them."""
        self._directions = [0, 0]                # prevMotorDirections, currMotorDirections
        self._received_servos = (frames.swap16(DOBOT_GRIPPER_RANGE[1]), 0)  # currGripper, ...
        self._sent: deque[frames.Sent | None] = deque([None, None], maxlen=2)  # frames k-2, k-1
        self._calibration: frames.Calibration | None = None
        self._fpga["grip"], self._fpga["tool"] = (frames.swap16(v) for v in self._received_servos)

    # --- board ----------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    def shutdown(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        if self._thread.is_alive():
            self._thread.join(JOIN_S)

    def reset(self, boot_s: float) -> None:
        """Reset as at power-up, without the host reopening the port (a brown-out).

        The queue, the switches and the servo set-points are forgotten, the counters
        go back to the start pose, a slice waiting out its window is cut, and bytes
        that arrive in the next ``boot_s`` are lost.
        """
        with self._cv:
            self._epoch += 1
            self._queue.clear()
            self._counters = [0, 0, 0]
            self._applied_gripper = self._applied_tool = None
            self._reset_firmware_state()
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
            if command not in frames.FRAME_LENGTH:
                self._rx.clear()                     # not a command byte: dropped at once
                continue
            if len(self._rx) < frames.FRAME_LENGTH[command]:
                continue
            frame = bytes(self._rx)
            self._rx.clear()
            if command == OpenDobotCommand.EXEC_QUEUE:
                continue                             # no CRC check, no reply, nothing to do
            request_crc = frames.checked_crc(frame)
            if request_crc is None:
                continue                             # bad CRC: silently dropped
            self._fw._record(OpenDobotCommand(command))
            self._command = command
            self._handlers[command](frame[:-2], request_crc)

    # --- replies --------------------------------------------------------------------------
    def _reply(self, payload: bytes, request_crc: int) -> None:
        """Payload and the CRC continued from the request's over it."""
        self._answer(frames.reply(payload, request_crc))

    def _answer(self, data: bytes) -> None:
        """Send the answer to the current request, spoilt as the injected faults say."""
        faults, command = self._fw._faults, self._command
        previous, self._last_answer = self._last_answer, data
        if faults.holds("silent") or faults.take("lose_reply", command=command):
            return
        if faults.take("stale_reply", command=command):
            if previous is None:
                return
            data = previous                          # the answer to an earlier request
        if faults.take("garbage", command=command) or faults.holds("babble"):
            data = faults.noise(_GARBAGE_BYTES) + data
        self._fw._send(data)

    def _enqueue(self, entry: frames.Slice | frames.Switch) -> bool:
        with self._cv:
            if len(self._queue) >= DOBOT_QUEUE_SIZE - 1:
                return False
            self._queue.append(entry)
            self._cv.notify_all()
            return True

    # --- commands (serial thread) ---------------------------------------------------------
    def _ready(self, body: bytes, request_crc: int) -> None:
        self._reply(bytes([frames.READY_MAGIC]), request_crc)

    def _steps(self, body: bytes, request_crc: int) -> None:
        counts, control, gripper, tool = frames.decode_slice(body)
        with self._cv:
            self._received_servos = (gripper, tool)  # kept even when the queue is full
        if self._fw._faults.take("drop_slice", command=OpenDobotCommand.STEPS):
            accepted = True                          # acknowledged, never queued
        else:
            accepted = self._enqueue(frames.Slice(counts, control, gripper, tool))
        self._reply(bytes([1 if accepted else 0]), request_crc)

    def _get_accels(self, body: bytes, request_crc: int) -> None:
        self._reply(bytes(12), request_crc)          # no accelerometers in the simulation

    def _calibrate_joint(self, body: bytes, request_crc: int) -> None:
        calibration = frames.decode_calibration(body, self._received_servos)
        if calibration is None:
            return                                   # illegal joint: refused silently
        with self._cv:
            self._queue.clear()
            if calibration is not frames.NO_CALIBRATION:
                self._calibration = calibration
            self._cv.notify_all()
        self._answer(frames.ack(request_crc))

    def _emergency_stop(self, body: bytes, request_crc: int) -> None:
        with self._cv:
            self._queue.clear()
            self._calibration = None
        self._answer(frames.ack(request_crc))

    def _set_counters(self, body: bytes, request_crc: int) -> None:
        with self._cv:
            self._counters = frames.decode_counters(body)
        self._answer(frames.ack(request_crc))

    def _get_counters(self, body: bytes, request_crc: int) -> None:
        with self._cv:
            counters = list(self._counters)
        self._reply(frames.encode_counters(counters), request_crc)

    def _switch(self, name: str) -> Callable[[bytes, int], None]:
        def queue_switch(body: bytes, request_crc: int) -> None:
            accepted = self._enqueue(frames.Switch(name, bool(body[1])))
            self._reply(bytes([1 if accepted else 0]), request_crc)
        return queue_switch

    def _board_version(self, body: bytes, request_crc: int) -> None:
        self._reply(bytes([frames.BOARD_FPGA]), request_crc)

    # --- queue thread: one FPGA frame every 20 ms while anything is going on ----------
    def _busy(self) -> bool:
        return bool(self._queue or self._calibration or self._unsettled
                    or any(self._sent))

    def _run_queue(self) -> None:
        while True:
            with self._cv:
                if not self._busy():
                    self._idle_since = time.monotonic()
                    while not (self._stop.is_set() or self._busy()):
                        self._cv.wait(0.5)
                    self._fpga["frames"] += self._idle_frames()
                    self._idle_since = None
                if self._stop.is_set():
                    return
                epoch = self._epoch
                frame = self._next_frame()
            if not self._pacer.wait(SLICE_S):
                return
            if epoch == self._epoch:                 # not cut by a reset
                self._drive(frame)

    def _idle_frames(self) -> int:
        """Idle frames the FPGA has clocked while the thread slept (under _cv)."""
        if self._idle_since is None:
            return 0
        if self._fw.time_scale <= 0:
            return 1000                              # time does not pass: many, at once
        return int((time.monotonic() - self._idle_since) / (SLICE_S * self._fw.time_scale))

    def _next_frame(self) -> frames.Frame:
        """One frame as ``fpga.cpp``'s ``main`` makes it (under _cv)."""
        reported = self._sent[0]                     # readSpi: the slice of two frames ago,
        if reported is not None and reported.made:   # signed by the record's older byte
            counted = frames.signed_counts(reported.counts, self._directions[0])
            self._counters = [c + s for c, s in zip(self._counters, counted, strict=True)]
        fpga = self._fpga
        fpga["frames"] += 1
        piece = None
        if self._calibration is not None:            # the calibrator, not the queue
            calibration = self._calibration          # no limit switch: the pin reads low
            piece = calibration.back if calibration.inverted else calibration.forward
        elif self._queue:
            entry = self._queue.popleft()
            if isinstance(entry, frames.Slice):
                piece = entry
            else:
                self.switches[entry.name] = entry.on
            while self._queue and isinstance(self._queue[0], frames.Switch):
                switch = self._queue.popleft()
                self.switches[switch.name] = switch.on
            if piece is None:                         # a switch ran: no frame for the FPGA
                fpga["bad"] += 1
                self._sent.append(None)
                return frames.Frame()
        if piece is None:                             # writeSpiRest: the record stays
            idle = tuple(frames.swap16(v) for v in self._received_servos)
            fpga["grip"], fpga["tool"] = idle
            fpga["rests"] += 1
            self._sent.append(None)
            return frames.Frame(idle=idle)
        self._directions = [self._directions[1], piece.control]    # writeSpi
        fpga["grip"], fpga["tool"] = piece.gripper, piece.tool
        if any(piece.counts):
            fpga["moves"] += 1
            fpga["move_grip"], fpga["move_tool"] = piece.gripper, piece.tool
        else:
            fpga["rests"] += 1
        sent = frames.Sent(piece.counts)
        self._sent.append(sent)
        return frames.Frame(piece, sent, settle=not (self._calibration or self._steps_queued()))

    def _drive(self, frame: frames.Frame) -> None:
        """The arm does what the frame told the FPGA."""
        try:
            if frame.piece is not None:
                self._run_slice(frame.piece, frame.sent, frame.settle)
                return
            if frame.idle is not None:
                self._set_servos(*frame.idle)        # the idle frames' (swapped) set-points
            if self._unsettled:                      # the stream ended (a stop cleared it):
                self._unsettled = False              # the arm comes to rest
                self._arm.move_steps(dict.fromkeys(self._joints, 0), 0.0, ramp=0.0,
                                     settle=True)
        except SimHaltedError:
            pass

    def _set_servos(self, gripper: int, tool: int) -> None:
        """Turn the servos to set-points as a frame carries them, when they change."""
        arm = self._arm
        if gripper != self._applied_gripper:
            lo, hi = DOBOT_GRIPPER_RANGE
            share = (min(max(gripper, lo), hi) - lo) / (hi - lo)
            arm.set_gripper(arm.rig.gripper_max_width * share)
            self._applied_gripper = gripper
        if tool != self._applied_tool:
            lo, hi = arm.rig.tool_limits
            angle = math.pi * min(tool, DOBOT_TOOL_MAX) / DOBOT_TOOL_MAX
            arm.set_tool(min(max(angle, lo), hi))
            self._applied_tool = tool

    def _steps_queued(self) -> bool:
        """Whether a queued slice still has steps: the arm's motion goes on (under _cv)."""
        return any(isinstance(e, frames.Slice) and any(e.counts) for e in self._queue)

    def _run_slice(self, piece: frames.Slice, sent: frames.Sent, settle: bool) -> None:
        try:
            self._set_servos(piece.gripper, piece.tool)
            # Slices stream one motion: no ramps inside it, and a rest only at its end.
            self._arm.move_steps(dict(zip(self._joints, piece.steps, strict=True)), SLICE_S,
                                 ramp=0.0, settle=settle)
        except SimHaltedError:
            with self._cv:
                self._queue.clear()                  # the firmware cannot tell; moves are lost
                self._calibration = None
            return
        except Exception:
            _log.exception("fake open-dobot failed on %s", piece)
            return
        with self._cv:
            sent.made = True
            self._unsettled = not settle
            self._made = [m + (c if (piece.control >> i) & 1 else -c)
                          for i, (m, c) in enumerate(zip(self._made, piece.counts, strict=True))]

    def fpga_status(self) -> dict[str, object]:
        """What the FPGA got, as the bundle's harness reports it (see FakeOpenDobot)."""
        with self._cv:
            frames = self._fpga["frames"] + self._idle_frames()
            return {**self._fpga, "frames": frames, **{
                axis: {"steps": made}
                for axis, made in zip(("base", "rear", "fore"), self._made, strict=True)}}


class FakeOpenDobot(PtyFirmware):
    """The open-dobot firmware (FPGA board) on a pseudo-terminal, driving ``arm``.

    See the module docstring for what it does, :mod:`~drivers.sim.firmware.dobot_frames`
    for the frames.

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
        self._received: list[OpenDobotCommand] = []
        self._babble_stop = threading.Event()
        self._babble_thread: threading.Thread | None = None
        super().__init__(arm, time_scale=time_scale, boot_delay_s=boot_delay_s,
                         reset_on_connect=reset_on_connect, name="open-dobot", seed=seed)

    def _make_board(self) -> Board:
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
        if fault in ("babble", "silent"):
            self._faults.hold(fault)
        else:
            self._faults.arm(fault, count, None if command is None else int(command))
        if fault == "babble" and self._babble_thread is None:
            self._babble_stop.clear()
            self._babble_thread = threading.Thread(target=self._babble, daemon=True,
                                                   name="open-dobot-babble")
            self._babble_thread.start()

    def clear_faults(self) -> None:
        """Forget every injected fault that has not happened yet; stop babbling."""
        self._faults.clear()
        self._babble_stop.set()
        thread, self._babble_thread = self._babble_thread, None
        if thread is not None:
            thread.join(JOIN_S)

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

    def _babble(self) -> None:
        while not self._closed.is_set():
            if self._output.qsize() < 4:           # at the line's pace, not faster than read
                self._send(self._faults.noise(self._BABBLE_CHUNK))
            if self._babble_stop.wait(self._BABBLE_PERIOD_S):
                return

    def fpga_status(self) -> dict[str, object]:
        """The FPGA's side, keyed as the bundle's harness reports it (``dobot_sim``'s status).

        ``base``, ``rear``, ``fore``: ``{"steps": N}``, the steps the arm made,
        signed by the direction bits (+ for a set bit); ``grip``, ``tool``: the servo
        values of the last frame, ``move_grip``, ``move_tool``: of the last frame
        with steps; ``frames``, ``moves``, ``rests``, and ``bad``: frames in which the
        Mega sent nothing (a switch ran). Empty before the first boot.
        """
        board = self._board
        return board.fpga_status() if isinstance(board, _DobotBoard) else {}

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
