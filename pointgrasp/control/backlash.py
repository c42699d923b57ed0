"""Backlash compensation of a joint-space move (paper 002, section 5.2)."""

from __future__ import annotations

import math

from drivers.robots.base import Robot


class BacklashCompensator:
    """Adds a joint's backlash to a move whenever its direction reverses (paper 002, 5.2).

    The first move of each joint should go the positive way (``take_up``), so that the
    direction is known from then on.
    """

    def __init__(self, backlash: dict[str, float]):
        self.backlash = dict(backlash)
        self.direction: dict[str, float] = {}

    def take_up(self, robot: Robot, amount: dict[str, float]) -> None:
        robot.move_joints(amount)
        for name, value in amount.items():
            self.direction[name] = math.copysign(1.0, value)

    def compensate(self, delta: dict[str, float]) -> dict[str, float]:
        out = {}
        for name, value in delta.items():
            sign = math.copysign(1.0, value) if value else 0.0
            extra = 0.0
            if sign and self.direction.get(name, sign) != sign:
                extra = sign * self.backlash.get(name, 0.0)
            if sign:
                self.direction[name] = sign
            out[name] = value + extra
        return out

    def move(self, robot: Robot, delta: dict[str, float], speed: float = 0.5) -> None:
        """``robot.move_joints`` of ``delta`` compensated; the directions are kept only
        once the move is made (a refused move changes nothing)."""
        saved = dict(self.direction)
        try:
            robot.move_joints(self.compensate(delta), speed)
        except BaseException:
            self.direction = saved
            raise
