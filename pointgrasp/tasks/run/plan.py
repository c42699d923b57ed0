"""What a grasp run picks and how: the grasp plan, the heights, the tool angle, the reach.

The run plans in the camera frame, with heights measured above the table plane that
perception found; the calibrated shoulder axis turns table points into marker targets
for the servo (paper 002, eqs 3-8) and the grasp's closing direction into the tool
angle q4 (eq 14).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from calibration.scara import AxisCalibration
from drivers.rigs import RigSpec
from drivers.rigs.kinematics import scara_tool_angle
from pointgrasp.perception.patches import PatchParams
from pointgrasp.perception.scene import DetectedObject, PerceptionParams, Scene

# Small objects at the far edge of the table (a 32 mm cube or a 34 mm cylinder 1.2 m away)
# make side patches of 5-25 grid pixels, which the general default of 25 drops.
RUN_PERCEPTION = PerceptionParams(patches=PatchParams(min_patch_pixels=5))


@dataclass(frozen=True)
class RunParams:
    """How a grasp run moves (lengths in m, angles in rad).

    Attributes
    ----------
    tolerance : float
        Servo tolerance on the marker position.
    max_iterations : int
        Servo moves per approach.
    clearance : float
        Height of the fingertips above the tallest object while moving over the table.
    grip_depth : float
        Share of the finger length that reaches down the object's side.
    min_tip_height : float
        The fingertips never go lower than this above the table.
    opening_margin : float
        The gripper opens this much wider than the planned grasp width.
    place_gap : float
        Height of the held object's base above the table when it is released.
    park_margin : float
        For perception the arm folds behind the camera, the shoulder this short of its
        limit.
    max_object_height : float
        Taller "objects", and those not standing on the table, are parts of the arm or
        the room, not things to grasp.
    lifted_fraction : float
        The object has left the table when fewer than this share of the points it had
        remain in its former volume.
    retries : int
        Further attempts at an object that vision saw still on the table.
    reach_margin : float
        Kept from the elbow's limits when judging what is in reach: the firmware's joint
        belief is off by the unknown start.
    max_grasp_error : float
        A servo that ends further than this from the approach point (vision) is not
        grasped from.
    """

    tolerance: float = 0.001
    max_iterations: int = 10
    clearance: float = 0.03
    grip_depth: float = 0.75
    min_tip_height: float = 0.006
    opening_margin: float = 0.015
    place_gap: float = 0.004
    park_margin: float = math.radians(4.0)
    max_object_height: float = 0.25
    lifted_fraction: float = 0.3
    retries: int = 1
    reach_margin: float = math.radians(10.0)
    max_grasp_error: float = 0.004


def run_perception(base: PerceptionParams, spec: RigSpec, params: RunParams
                   ) -> PerceptionParams:
    """``base`` with the grasp planner held to the rig's gripper: its opening, less the
    run's opening margin."""
    return replace(base, grasp=replace(base.grasp, max_width=spec.gripper_max_width,
                                       clearance=params.opening_margin))


def height_above(points: np.ndarray, scene: Scene) -> np.ndarray:
    """Heights (m) of ``points`` (N, 3, camera frame) above the scene's table plane, (N,)."""
    return points @ scene.plane.normal + scene.plane.offset


def across(a: np.ndarray, b: np.ndarray, scene: Scene) -> float:
    """Distance (m) between two camera-frame points along the table."""
    offset = a - b
    return float(np.linalg.norm(offset - (offset @ scene.plane.normal) * scene.plane.normal))


def nearest(objects: list[DetectedObject], center: np.ndarray, within: float = 0.04
            ) -> DetectedObject | None:
    """The object whose box centre is nearest ``center`` (camera frame), if within
    ``within`` (m) of it."""
    best = min(objects, key=lambda o: np.linalg.norm(o.box.center - center), default=None)
    if best is None or np.linalg.norm(best.box.center - center) > within:
        return None
    return best


@dataclass
class Seen:
    """One look at the parked scene: perception, the objects that may be grasped, and the
    target markers on the table (id: position, camera frame, m)."""

    scene: Scene
    objects: list[DetectedObject]
    targets: dict[int, np.ndarray] = field(default_factory=dict)


@dataclass
class Planned:
    """A grasp in the run's terms: camera-frame points on the table and heights above it."""

    obj: DetectedObject
    table_point: np.ndarray      # the grasp point dropped onto the table, camera frame (m)
    top: float                   # object's top above the table (m)
    grasp_tip: float             # fingertip height when closing (m)
    opening: float               # gripper opening (m)


@dataclass(frozen=True)
class Tips:
    """Fingertip heights (m) above the table for one pick."""

    approach: float              # servoing above the object: clear of every object
    carry: float                 # carrying it: its base as high as the fingertips were
    place: float                 # releasing it: its base just above the table


class Planner:
    """Plans a run's picks against the calibrated shoulder axis.

    Parameters
    ----------
    spec : RigSpec
        The SCARA rig (links, joint limits, fingers, marker).
    params : RunParams
    perception : PerceptionParams
        What the run perceives with (see :func:`run_perception`).
    calibration : AxisCalibration
        The shoulder axis in the camera frame.
    """

    def __init__(self, spec: RigSpec, params: RunParams, perception: PerceptionParams,
                 calibration: AxisCalibration):
        self.spec, self.params, self.perception = spec, params, perception
        self.calibration = calibration

    # --- what to pick --------------------------------------------------------------------
    def graspable(self, obj: DetectedObject, scene: Scene) -> bool:
        """Whether a detected object stands on the table and is not too tall to be one."""
        heights = height_above(obj.box.corners(), scene)
        return heights.min() < self.perception.grasp.base_snap and \
            heights.max() < self.params.max_object_height

    @staticmethod
    def next_object(seen: Seen, attempted: list[np.ndarray],
                    used_targets: dict[int, np.ndarray]) -> DetectedObject | None:
        """The largest object not yet attempted (box centres ``attempted``) and not
        standing on a used target."""
        for obj in seen.objects:
            if any(np.linalg.norm(obj.box.center - c) < 0.04 for c in attempted):
                continue
            if not any(across(obj.box.center, target, seen.scene) < 0.05
                       for target in used_targets.values()):
                return obj
        return None

    # --- how -----------------------------------------------------------------------------
    def plan(self, obj: DetectedObject, scene: Scene) -> Planned:
        """Where and how deep to grasp ``obj``, and how wide to open; whether it can be
        attempted is :class:`~pointgrasp.tasks.run.checks.Checks`' to say."""
        grasp, params = obj.grasp, self.params
        n = scene.plane.normal
        table_point = grasp.position - height_above(grasp.position[None], scene)[0] * n
        top = float(height_above(obj.box.corners(), scene).max())
        grasp_tip = max(params.min_tip_height, top - params.grip_depth * self.spec.finger_length)
        opening = grasp.width + params.opening_margin
        return Planned(obj, table_point, top, grasp_tip, opening)

    def tips(self, seen: Seen, planned: Planned) -> Tips:
        """The fingertip heights of a pick of ``planned`` among the objects ``seen``."""
        tallest = max([height_above(o.box.corners(), seen.scene).max() for o in seen.objects]
                      + [planned.top])
        return Tips(approach=tallest + self.params.clearance,
                    carry=tallest + self.params.clearance + planned.grasp_tip,
                    place=planned.grasp_tip + self.params.place_gap)

    def marker_target(self, table_point: np.ndarray, tip_height: float) -> np.ndarray:
        """Where the marker must be for the fingertips to be ``tip_height`` above
        ``table_point`` (camera frame, m)."""
        return table_point + (tip_height + self.spec.marker.height_above_tool_tip) * \
            self.calibration.z_axis

    def tool_angle(self, marker_target: np.ndarray, planned: Planned, elbow_sign: float
                   ) -> float:
        """q4 (rad, eq 14) that closes the fingers along the grasp's closing direction
        with the marker at ``marker_target``; OutOfReachError beyond the arm."""
        return scara_tool_angle(self.calibration.z_axis, self.calibration.point,
                                marker_target, planned.obj.grasp.closing,
                                self.spec.links["a1"], self.spec.links["a2"],
                                elbow_sign, self.spec.tool_limits)

    # --- reach ---------------------------------------------------------------------------
    def reach(self) -> tuple[float, float]:
        """Distances (m) from the shoulder axis the wrist can reach: the elbow's limits,
        less what the firmware's belief may be off by, bound the near side."""
        a1, a2 = self.spec.links["a1"], self.spec.links["a2"]
        lo, hi = self.spec.joint("elbow").limits
        elbow = min(abs(lo), abs(hi)) - self.params.reach_margin
        near = math.sqrt(a1 * a1 + a2 * a2 + 2 * a1 * a2 * math.cos(elbow))
        return near, a1 + a2 - 0.01

    def radius(self, point: np.ndarray) -> float:
        """Distance (m) of ``point`` (camera frame) from the shoulder axis."""
        return float(np.linalg.norm(self.calibration.radial(point)))
