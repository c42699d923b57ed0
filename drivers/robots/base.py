"""The ``Robot`` protocol: what the servo loop may ask of an arm without encoders.

Moves are relative: steppers lose steps, so no absolute position is trusted. Joint
names and units come from the rig (rad for rotational joints, m for linear ones).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

from drivers.errors import DriverError


class JointLimitError(DriverError, ValueError):
    """A move was refused: it would take a joint past its configured limit."""


@runtime_checkable
class Robot(Protocol):
    """An arm driven by relative joint moves, a tool-rotation servo and a gripper."""

    joint_names: tuple[str, ...]

    def move_joints(self, delta: Mapping[str, float], speed: float = 0.5) -> None:
        """Move joints by ``delta`` (rad or m, relative) and wait until the move is done.

        ``speed`` is a fraction of each joint's configured speed; the slowest joint
        sets the move's duration. Raises :class:`JointLimitError` (and moves nothing)
        when the firmware's idea of a joint's position would leave its limits.
        """

    def rotate_tool(self, angle: float) -> None:
        """Turn the tool servo to ``angle`` (rad, absolute: it is a servo)."""

    def set_gripper(self, width: float) -> None:
        """Open the gripper to ``width`` (m); 0 closes it on whatever lies between."""

    def stop(self) -> None:
        """Stop at once (emergency stop)."""

    def close(self) -> None:
        """Release the connection."""
