"""The simulated arm behind the ``Robot`` protocol, without a serial port in between.

It does what the firmware does: counts a logical position from the start pose,
refuses moves past the soft limits, turns relative moves into whole steps without
rounding drift. It learns nothing of the true position.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Protocol

from drivers.rigs import JointSpec, RigSpec
from drivers.robots.base import JointLimitError


class SteppedArm(Protocol):
    """What :class:`SimRobot` moves: an arm of whole microsteps and servos (a
    :class:`~drivers.sim.arm.SimArm`)."""

    rig: RigSpec
    joints: tuple[str, ...]

    def joint(self, name: str) -> JointSpec:
        """The spec of stepper joint ``name``."""

    def move_steps(self, steps: dict[str, int], duration_s: float) -> None:
        """Turn each motor by whole microsteps over ``duration_s`` (s); blocks until done."""

    def set_tool(self, angle: float) -> None:
        """Turn the tool servo to ``angle`` (rad)."""

    def set_gripper(self, width: float) -> None:
        """Open the gripper to ``width`` (m)."""

    def halt(self) -> None:
        """Emergency stop."""


class SimRobot:
    """A :class:`~drivers.robots.base.Robot` on a :class:`SteppedArm` (the rig's
    :class:`~drivers.sim.arm.SimArm`)."""

    def __init__(self, arm: SteppedArm):
        self.arm = arm
        self.joint_names = arm.joints
        self.logical = {j.name: j.start for j in arm.rig.joints}

    def move_joints(self, delta: Mapping[str, float], speed: float = 0.5) -> None:
        if not 0.0 < speed <= 2.0:
            raise ValueError(f"speed must be in (0, 2] of the configured speed, got {speed}")
        unknown = set(delta) - set(self.joint_names)
        if unknown:
            raise KeyError(f"unknown joints {sorted(unknown)} (this arm has "
                           f"{', '.join(self.joint_names)})")
        target = dict(self.logical)
        steps, duration = {}, 0.0
        for name, change in delta.items():
            joint = self.arm.joint(name)
            target[name] = self.logical[name] + change
            lo, hi = joint.limits
            if not lo - 1e-12 <= target[name] <= hi + 1e-12:
                scale, unit = (math.degrees(1), "deg") if joint.unit == "rad" else (1000, "mm")
                raise JointLimitError(
                    f"move refused: {name} would reach {target[name] * scale:.2f} {unit}, "
                    f"outside its limits {lo * scale:g}..{hi * scale:g} {unit}")
            steps[name] = (round(target[name] * joint.steps_per_unit)
                           - round(self.logical[name] * joint.steps_per_unit))
            duration = max(duration, abs(change) / (speed * joint.max_speed))
        if any(steps.values()):
            self.arm.move_steps(steps, duration)
        # Kept even when no whole step was due, so that small moves add up.
        self.logical = target

    def set_position(self, q: Mapping[str, float]) -> None:
        """Re-zero: declare that joints are at ``q`` (rad or m), as ``G92`` does; nothing
        moves. Refused (:class:`JointLimitError`) for a position outside the limits."""
        unknown = set(q) - set(self.joint_names)
        if unknown:
            raise KeyError(f"unknown joints {sorted(unknown)}")
        for name, value in q.items():
            lo, hi = self.arm.joint(name).limits
            if not (math.isfinite(value) and lo <= value <= hi):
                raise JointLimitError(f"set_position refused: {name} = {value:g} is outside "
                                      f"its limits {lo:g}..{hi:g}")
        self.logical = {**self.logical, **{k: float(v) for k, v in q.items()}}

    def rotate_tool(self, angle: float) -> None:
        self.arm.set_tool(angle)

    def set_gripper(self, width: float) -> None:
        self.arm.set_gripper(width)

    def stop(self) -> None:
        self.arm.halt()

    def close(self) -> None:
        """Nothing to release: the simulator outlives its robot handle."""
