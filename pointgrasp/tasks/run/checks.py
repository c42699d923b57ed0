"""What a grasp run does not attempt, and why.

An object wider than the gripper opens, a grasp point or a target marker outside the
arm's workspace, or no free target marker in reach: the object is skipped (the reason
goes into its pick) before the arm moves for it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pointgrasp.errors import ParameterError
from pointgrasp.tasks.run.plan import Planned, Planner


class Checks:
    """The run's refusals, each a ParameterError that says why.

    Parameters
    ----------
    planner : Planner
        Its rig, parameters and calibration (the workspace) are what is checked against.
    log : callable
        Called with a line for each target marker left out.
    """

    def __init__(self, planner: Planner, log: Callable[[str], None]):
        self.planner = planner
        self.log = log

    def grasp(self, planned: Planned) -> Planned:
        """``planned`` when it can be attempted; else a ParameterError: too wide for the
        gripper, or out of reach."""
        grasp, spec, params = planned.obj.grasp, self.planner.spec, self.planner.params
        if not grasp.feasible:
            raise ParameterError(f"the object is {grasp.width * 1000:.0f} mm across its "
                                 f"narrowest grasp: wider than the gripper opens "
                                 f"({spec.gripper_max_width * 1000:.0f} mm less a "
                                 f"{params.opening_margin * 1000:.0f} mm margin)")
        self.reach(planned.table_point, "the object")
        return planned

    def reach(self, table_point: np.ndarray, what: str) -> None:
        """A ParameterError naming ``what`` when ``table_point`` (camera frame) lies
        outside the workspace (:meth:`Planner.reach`)."""
        radius = self.planner.radius(table_point)
        near, far = self.planner.reach()
        if not near <= radius <= far:
            raise ParameterError(f"{what} is {radius * 1000:.0f} mm from the shoulder axis: "
                                 f"outside the workspace ({near * 1000:.0f}-{far * 1000:.0f} "
                                 f"mm)")

    def free_targets(self, targets: dict[int, np.ndarray], used: dict[int, np.ndarray]
                     ) -> dict[int, np.ndarray]:
        """The target markers (id: position, camera frame) in reach and not ``used``;
        each out of reach is logged."""
        free = {}
        for i, position in targets.items():
            try:
                self.reach(position, f"target marker {i}")
            except ParameterError as exc:
                self.log(str(exc))
                continue
            if i not in used:
                free[i] = position
        return free

    @staticmethod
    def target(free: dict[int, np.ndarray]) -> int:
        """The free target marker to place on (the lowest id); a ParameterError when
        there is none."""
        if not free:
            raise ParameterError("no free target marker in reach to place it on")
        return min(free)
