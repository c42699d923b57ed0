"""The arm of a simulated rig as firmware sees it: integer motor steps and servo angles.

:class:`SimArm` checks what firmware asks and hands the moves to the rig's
physics (:class:`~drivers.sim.rig.SimRig`, through the small :class:`ArmDrive`
protocol, so that this module needs nothing of the rig).
"""

from __future__ import annotations

import math
from contextlib import AbstractContextManager
from typing import Protocol

from drivers.errors import DriverError
from drivers.rigs import RigSpec
from drivers.sim.world import TIMESTEP_S


class SimHaltedError(DriverError):
    """The simulated arm was emergency-stopped; it does not move until rebuilt."""


class ArmDrive(Protocol):
    """What :class:`SimArm` drives: the physics of a simulated rig."""

    rig: RigSpec
    lock: AbstractContextManager
    """Held for every call; re-entrant."""

    def run_move(self, steps: dict[str, int], duration_s: float, ramp: float,
                 settle: bool) -> None:
        """Turn every stepper by ``steps`` (microsteps, all joints) over ``duration_s`` (s)."""

    def set_servo(self, name: str, value: float) -> None:
        """Drive servo ``"tool"`` to an angle (rad) or ``"gripper"`` to a width (m)."""


class SimArm:
    """The steppers and servos of a simulated rig, as firmware sees them.

    Thread-safe: every method takes the rig's lock.

    Parameters
    ----------
    sim : ArmDrive
        The physics that runs the moves (the :class:`~drivers.sim.rig.SimRig`).
    """

    def __init__(self, sim: ArmDrive):
        self._sim = sim
        self.rig = sim.rig
        self.joints = tuple(j.name for j in sim.rig.joints)
        self.halted = False

    def joint(self, name: str):
        """The :class:`~drivers.rigs.spec.JointSpec` of a stepper joint."""
        return self.rig.joint(name)

    def move_steps(self, steps: dict[str, int], duration_s: float, ramp: float = 0.2,
                   settle: bool = True) -> None:
        """Turn each motor by an integer number of microsteps over ``duration_s`` (s).

        Blocks until the physics has run the move. ``ramp`` is the share of the time
        spent accelerating (and again decelerating); firmware streaming back-to-back
        pieces of one motion (open-dobot's 20 ms slices) passes 0 and ``settle=False``
        for all but the last, so the arm does not stop between them. ``settle`` waits a
        short time for the arm to come to rest after the move.

        Raises
        ------
        SimHaltedError
            After :meth:`halt`.
        """
        with self._sim.lock:
            if self.halted:
                raise SimHaltedError("the simulated arm is halted (emergency stop)")
            unknown = set(steps) - set(self.joints)
            if unknown:
                raise KeyError(f"unknown joints {sorted(unknown)}")
            if not 0.0 <= ramp < 0.5:
                raise ValueError(f"ramp must be in [0, 0.5), got {ramp}")
            self._sim.run_move({j: int(steps.get(j, 0)) for j in self.joints},
                                max(duration_s, TIMESTEP_S), ramp, settle)

    def set_tool(self, angle: float) -> None:
        """Turn the tool servo to ``angle`` (rad, within the rig's tool limits)."""
        lo, hi = self.rig.tool_limits
        if not lo <= angle <= hi:
            raise ValueError(f"tool angle {math.degrees(angle):.1f} deg outside "
                             f"{math.degrees(lo):.0f}-{math.degrees(hi):.0f} deg")
        with self._sim.lock:
            self._check()
            self._sim.set_servo("tool", angle)

    def set_gripper(self, width: float) -> None:
        """Open the gripper to ``width`` (m, 0 = closed, squeezing what lies between)."""
        if not 0.0 <= width <= self.rig.gripper_max_width:
            raise ValueError(f"gripper width {width * 1000:.1f} mm outside 0-"
                             f"{self.rig.gripper_max_width * 1000:.0f} mm")
        with self._sim.lock:
            self._check()
            self._sim.set_servo("gripper", width)

    def halt(self) -> None:
        """Emergency stop: the arm holds where it is and refuses further moves."""
        with self._sim.lock:
            self.halted = True

    def _check(self) -> None:
        if self.halted:
            raise SimHaltedError("the simulated arm is halted (emergency stop)")
