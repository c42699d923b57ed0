"""The simulated arm driven by real firmware: its steppers follow a simulated board's pins.

With ``--firmware marlin`` the VICRA rig's driver is the real
:class:`~drivers.robots.marlin.MarlinRobot` on the pseudo-terminal of the real
Marlin running on a simulated RAMPS board (:mod:`drivers.sim.boards`); with
``--firmware open-dobot`` the Dobot's is the real
:class:`~drivers.robots.dobot.DobotRobot` on open-dobot, whose FPGA (a model in
the board's harness) makes the steps. The harness counts the steps (signed by
the direction) and the servo set-points, and rewrites its status file every
0.1 s of real time. :class:`PinFollower` reads that file and turns the arm's
steppers by the steps made since the last read, through the stepper model
(lost steps, backlash) as for the simulated robot, and sets the tool and the
gripper from the servo signals (:class:`PinMap` says which field is which).
Nothing of the firmware's belief is used: only its outputs.

A camera read first waits (:meth:`PinFollower.sync`) until a status written
after the read was asked for has been applied, so that a frame taken after the
driver's ``M400`` shows the arm where the pins put it.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from drivers.errors import DriverError
from drivers.frames import Camera, RGBDFrame
from drivers.sim.boards import Board

# Marlin's servo library: 0 deg at MIN_PULSE_WIDTH, 180 deg at MAX_PULSE_WIDTH (us).
SERVO_MIN_US, SERVO_MAX_US = 544.0, 2400.0
POLL_S = 0.05                 # status reads; the harness writes every 0.1 s
SYNC_TIMEOUT_S = 10.0         # a status newer than the request, on a loaded machine
STATUS_INTERVAL_S = 0.1       # the harness's status period, where its sim time says nothing


# open-dobot's servo set-points in the FPGA frames (drivers.robots.dobot_protocol's scale).
DOBOT_GRIPPER_CLOSED, DOBOT_GRIPPER_OPEN, DOBOT_TOOL_FULL = 208, 480, 1024


def servo_degrees(width_us: float) -> float:
    """The angle (deg, 0-180) a hobby servo takes for a pulse of ``width_us`` (us)."""
    return 180.0 * (width_us - SERVO_MIN_US) / (SERVO_MAX_US - SERVO_MIN_US)


@dataclass(frozen=True)
class PinMap:
    """Which fields of a board's status drive which joint and servo.

    Attributes
    ----------
    axes : tuple of (str, str, int)
        Status field, rig joint, and the sign from the field's steps to the joint's
        microsteps.
    tool, gripper : callable
        From the status to the tool angle (deg, 0-180) and the gripper opening (0-1 of
        the rig's width), or None while the board has sent no servo signal.
    """

    axes: tuple[tuple[str, str, int], ...]
    tool: Callable[[dict], float | None]
    gripper: Callable[[dict], float | None]


def _pulse_degrees(key: str) -> Callable[[dict], float | None]:
    def read(status: dict) -> float | None:
        width = float(status.get(key, 0.0))
        return servo_degrees(width) if width > 0 else None
    return read


def marlin_pins(joints: tuple[str, ...]) -> PinMap:
    """Marlin on RAMPS: X, Y, Z are the joints in order, the tool on servo 0 (D11) and the
    gripper on servo 1 (D6), 0-180 deg for 0-100 % open (:mod:`drivers.robots.marlin_config`)."""
    degrees = _pulse_degrees("S1")
    return PinMap(tuple((axis, joint, 1) for axis, joint in zip("XYZ", joints, strict=False)),
                  _pulse_degrees("S0"),
                  lambda status: None if degrees(status) is None else degrees(status) / 180.0)


def dobot_pins() -> PinMap:
    """open-dobot's FPGA frames: base, rear arm, forearm (whose direction bit counts against
    the joint angle), and the servo set-points of the frame last sent."""
    span = DOBOT_GRIPPER_OPEN - DOBOT_GRIPPER_CLOSED
    return PinMap((("base", "base", 1), ("rear", "rear_arm", 1), ("fore", "forearm", -1)),
                  lambda status: 180.0 * float(status["tool"]) / DOBOT_TOOL_FULL,
                  lambda status: (float(status["grip"]) - DOBOT_GRIPPER_CLOSED) / span)


class PinFollower:
    """Turns a simulated arm as the pins of a simulated board say (Marlin's, or the
    Dobot's modelled FPGA).

    Parameters
    ----------
    arm : drivers.sim.arm.SimArm
        The simulated rig's arm (steppers by microsteps, tool, gripper).
    board : Board
        A running board.
    pins : PinMap
        Which status fields are which joint and servo (:func:`marlin_pins`,
        :func:`dobot_pins`).
    """

    def __init__(self, arm, board: Board, pins: PinMap):
        self.arm, self.board, self.pins = arm, board, pins
        self._applied = {field: 0 for field, _, _ in pins.axes}
        self._servos: dict[str, float | None] = {"tool": None, "gripper": None}
        self._applied_real = -math.inf     # the harness's clock of the last applied status
        self._applied_sim = 0.0            # the board's simulated time of that status
        self._moving = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="pin-follower", daemon=True)
        self._thread.start()

    def sync(self, timeout: float = SYNC_TIMEOUT_S) -> None:
        """Wait until a status written after this call has been applied to the arm, and the
        arm has come to rest where the pins have stopped.

        Raises
        ------
        DriverError
            When the follower failed, or no newer status came within ``timeout`` (s).
        """
        asked = time.monotonic()
        start_real = self._real()
        deadline = asked + timeout
        while time.monotonic() < deadline:
            if self.error is not None:
                raise DriverError(f"the simulated arm stopped following the board: "
                                  f"{self.error}")
            with self._lock:
                # Applied a status written after the call, and at rest if the pins are.
                caught_up = self._applied_real > start_real + 0.1 and not self._moving
            if caught_up:
                return
            time.sleep(POLL_S / 2)
        raise DriverError(f"the simulated board's pins were not read within {timeout} s")

    def close(self) -> None:
        """Stop following (the board itself is closed by its owner)."""
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _real(self) -> float:
        try:
            return float(self.board.status().get("real", 0.0))
        except DriverError:
            return -math.inf

    def _run(self) -> None:
        try:
            while not self._stop.wait(POLL_S):
                if not self.board.alive:
                    continue
                try:
                    status = self.board.status()
                except DriverError:     # no status file yet: a board restarting; sync() waits
                    continue
                self._apply(status)
        except BaseException as exc:       # noqa: BLE001 - reported to the next sync()
            self.error = exc

    def _apply(self, status: dict) -> None:
        with self._lock:
            if float(status.get("real", 0.0)) < self._applied_real:
                # The harness's clock went back: a restarted board (a reset), whose
                # counters start again from zero while the arm stays where it is.
                self._applied = dict.fromkeys(self._applied, 0)
                self._servos = {"tool": None, "gripper": None}
                self._applied_sim = 0.0
            steps = {}
            for field, joint, sign in self.pins.axes:
                now = int(status[field]["steps"])
                steps[joint] = sign * (now - self._applied[field])
                self._applied[field] = now
            sim_s = float(status.get("sim", 0.0))
            # The steps took the board's own (simulated) time since the last status: the
            # stepper model sees the firmware's step rate, however late this thread read
            # the file or fast the board ran (lost steps depend on the rate).
            # A long gap (this thread starved) is used whole: the steps may have come at
            # any time within it, and a shorter guess would make them look fast.
            interval_s = sim_s - self._applied_sim
            if not interval_s > 0.0:
                interval_s = STATUS_INTERVAL_S
            self._applied_sim = sim_s
            if any(steps.values()):
                # One status interval of motion, streamed: no ramp, no settling between.
                self.arm.move_steps(steps, interval_s, ramp=0.0, settle=False)
                self._moving = True
            elif self._moving:
                # The pins have stopped: let the arm come to rest, as after a whole move.
                self.arm.move_steps(dict.fromkeys(self.arm.joints, 0), 0.0, settle=True)
                self._moving = False
            self._apply_servos(status)
            self._applied_real = float(status.get("real", 0.0))

    def _apply_servos(self, status: dict) -> None:
        tool, opening = self.pins.tool(status), self.pins.gripper(status)
        if tool is not None and tool != self._servos["tool"]:
            self._servos["tool"] = tool
            lo, hi = self.arm.rig.tool_limits
            self.arm.set_tool(min(max(math.radians(tool), lo), hi))
        if opening is not None and opening != self._servos["gripper"]:
            self._servos["gripper"] = opening
            self.arm.set_gripper(self.arm.rig.gripper_max_width * min(max(opening, 0.0), 1.0))


class FollowingCamera:
    """A simulated camera whose every read first lets the arm catch up with the board."""

    def __init__(self, camera: Camera, follower: PinFollower):
        self._camera, self._follower = camera, follower

    def read(self) -> RGBDFrame:
        self._follower.sync()
        return self._camera.read()

    def __getattr__(self, name: str):
        return getattr(self._camera, name)

    def close(self) -> None:
        self._camera.close()
