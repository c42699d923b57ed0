"""The simulated arm driven by real firmware: its steppers follow a simulated board's pins.

With ``--firmware marlin`` the VICRA rig's driver is the real
:class:`~drivers.robots.marlin.MarlinRobot` on the pseudo-terminal of the real
Marlin running on a simulated RAMPS board (:mod:`drivers.sim.boards`). The
board's harness counts the STEP pulses (signed by the DIR pin) and measures
the servo pulses at the pins, and rewrites its status file every 0.1 s of
real time. :class:`PinFollower` reads that file and turns the arm's steppers
by the steps the firmware made since the last read, through the stepper model
(lost steps, backlash) as for the simulated robot, and sets the tool and the
gripper from the servo pulse widths. Nothing of the firmware's belief is used:
only its pins.

A camera read first waits (:meth:`PinFollower.sync`) until a status written
after the read was asked for has been applied, so that a frame taken after the
driver's ``M400`` shows the arm where the pins put it.
"""

from __future__ import annotations

import math
import threading
import time

from drivers.errors import DriverError
from drivers.frames import Camera, RGBDFrame
from drivers.sim.boards import Board

# Marlin's servo library: 0 deg at MIN_PULSE_WIDTH, 180 deg at MAX_PULSE_WIDTH (us).
SERVO_MIN_US, SERVO_MAX_US = 544.0, 2400.0
POLL_S = 0.05                 # status reads; the harness writes every 0.1 s
SYNC_TIMEOUT_S = 10.0         # a status newer than the request, on a loaded machine


def servo_degrees(width_us: float) -> float:
    """The angle (deg, 0-180) a hobby servo takes for a pulse of ``width_us`` (us)."""
    return 180.0 * (width_us - SERVO_MIN_US) / (SERVO_MAX_US - SERVO_MIN_US)


class PinFollower:
    """Turns a simulated arm as the pins of a simulated Marlin board say.

    Parameters
    ----------
    arm : drivers.sim.arm.SimArm
        The simulated rig's arm (steppers by microsteps, tool, gripper).
    board : Board
        A running Marlin board; X, Y, Z are the rig's joints in order, servo 0
        (``S0``) the tool and servo 1 (``S1``) the gripper, as
        :mod:`drivers.robots.marlin_config` configures them.
    """

    def __init__(self, arm, board: Board):
        self.arm, self.board = arm, board
        self._axes = dict(zip("XYZ", arm.joints, strict=False))
        self._applied = {axis: 0 for axis in self._axes}
        self._servos = {"S0": 0.0, "S1": 0.0}
        self._applied_real = -math.inf     # the harness's clock of the last applied status
        self._moving = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="pin-follower", daemon=True)
        self._thread.start()

    def restarted(self) -> None:
        """The board was restarted (a reset): its counters start again from zero."""
        with self._lock:
            self._applied = {axis: 0 for axis in self._axes}
            self._servos = {"S0": 0.0, "S1": 0.0}
            self._applied_real = -math.inf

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
                if self.board.alive:
                    self._apply(self.board.status())
        except BaseException as exc:       # noqa: BLE001 - reported to the next sync()
            self.error = exc

    def _apply(self, status: dict) -> None:
        with self._lock:
            steps = {}
            for axis, joint in self._axes.items():
                now = int(status[axis]["steps"])
                steps[joint] = now - self._applied[axis]
                self._applied[axis] = now
            if any(steps.values()):
                # One status interval of motion, streamed: no ramp, no settling between.
                self.arm.move_steps(steps, 0.1, ramp=0.0, settle=False)
                self._moving = True
            elif self._moving:
                # The pins have stopped: let the arm come to rest, as after a whole move.
                self.arm.move_steps(dict.fromkeys(self.arm.joints, 0), 0.0, settle=True)
                self._moving = False
            self._apply_servos(status)
            self._applied_real = float(status.get("real", 0.0))

    def _apply_servos(self, status: dict) -> None:
        for key, setter in (("S0", self._set_tool), ("S1", self._set_gripper)):
            width = float(status.get(key, 0.0))
            if width > 0 and width != self._servos[key]:
                self._servos[key] = width
                setter(min(max(servo_degrees(width), 0.0), 180.0))

    def _set_tool(self, degrees: float) -> None:
        lo, hi = self.arm.rig.tool_limits
        self.arm.set_tool(min(max(math.radians(degrees), lo), hi))

    def _set_gripper(self, degrees: float) -> None:
        self.arm.set_gripper(self.arm.rig.gripper_max_width * degrees / 180.0)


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
