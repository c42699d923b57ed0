"""What a rig is: joints, links, marker, camera, in SI units (metres, radians).

:mod:`drivers.rigs.load` reads them from the rig files, :mod:`drivers.rigs.kinematics`
computes with them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers.errors import DriverError

KINDS = ("scara", "dobot")
JOINTS = {"scara": ("shoulder", "elbow", "z"), "dobot": ("base", "rear_arm", "forearm")}
JOINT_UNITS = {"shoulder": "deg", "elbow": "deg", "z": "mm", "base": "deg", "rear_arm": "deg",
               "forearm": "deg"}
TARGET_MARKERS_MAX = 5       # ids marker.id + 1 ... + 5 are kept for markers on the table
TARGET_MARKER_SIZE = 0.05     # m, printed size of the target markers laid on the table
LINKS = {"scara": ("a1", "a2"),
         "dobot": ("base_height", "rear_arm", "forearm", "tool_reach", "tool_drop")}


class RigError(DriverError, ValueError):
    """A rig description is missing a value or holds an impossible one."""


@dataclass(frozen=True)
class JointSpec:
    """One stepper-driven joint, in SI units (rad or m).

    Attributes
    ----------
    name : str
    unit : {"rad", "m"}
    limits : tuple of float
        Soft limits (rad or m) that firmware is configured with.
    start : float
        Where firmware believes the joint is at power-up (rad or m); the true
        position differs by up to the rig's ``initial_position_spread``.
    steps_per_unit : float
        Motor (micro)steps per rad or per m.
    microsteps : int
        Microsteps per full step; a stepper slips by whole pole pairs (4 full steps).
    backlash : float
        Play between motor and joint (rad or m).
    max_speed : float
        Pull-out speed (rad/s or m/s): faster moves lose steps.
    holding : float
        Holding torque (N m) or force (N): a load above it makes the motor slip.
    """

    name: str
    unit: str
    limits: tuple[float, float]
    start: float
    steps_per_unit: float
    microsteps: int
    backlash: float
    max_speed: float
    holding: float

    @property
    def step(self) -> float:
        """Length of one motor microstep (rad or m)."""
        return 1.0 / self.steps_per_unit

    @property
    def full_step(self) -> float:
        """Length of one full motor step (rad or m)."""
        return self.microsteps / self.steps_per_unit


@dataclass(frozen=True)
class MarkerSpec:
    """The ArUco marker on the end effector, as the user gives it (nominal size, m)."""

    id: int
    dictionary: str
    size: float
    height_above_tool_tip: float


@dataclass(frozen=True)
class CameraSpec:
    """The RGB-D camera and its pan-tilt mount in the robot frame (m, rad)."""

    model: str
    width: int
    height: int
    horizontal_fov: float
    range: tuple[float, float]
    position: tuple[float, float, float]
    pan: float
    tilt: float

    @property
    def focal_px(self) -> float:
        """Nominal focal length (px), square pixels."""
        return (self.width / 2.0) / math.tan(self.horizontal_fov / 2.0)

    def T_robot_cam(self, pan: float | None = None, tilt: float | None = None) -> np.ndarray:
        """Camera pose in the robot frame, shape (4, 4), OpenCV axes (x right, y down, z ahead).

        ``pan`` turns about the robot's z (0 = looking along +x), ``tilt`` looks
        down from horizontal; both default to the rig file's values (rad).
        """
        pan = self.pan if pan is None else pan
        tilt = self.tilt if tilt is None else tilt
        z_axis = np.array([math.cos(tilt) * math.cos(pan), math.cos(tilt) * math.sin(pan),
                           -math.sin(tilt)])
        x_axis = np.array([math.sin(pan), -math.cos(pan), 0.0])
        y_axis = np.cross(z_axis, x_axis)
        T = np.eye(4)
        T[:3, :3] = np.stack([x_axis, y_axis, z_axis], axis=1)
        T[:3, 3] = self.position
        return T


@dataclass(frozen=True)
class RigSpec:
    """A whole rig, SI units. ``links`` maps link names to lengths (m)."""

    name: str
    kind: str
    links: dict[str, float]
    joints: tuple[JointSpec, ...]
    initial_spread: dict[str, float]
    tool_limits: tuple[float, float]
    gripper_max_width: float
    finger_force: float
    finger_length: float
    marker: MarkerSpec
    camera: CameraSpec
    workspace_radius: tuple[float, float]
    workspace_angle: tuple[float, float]
    column_height: float = 0.0
    tool_length: float = 0.0

    def joint(self, name: str) -> JointSpec:
        for joint in self.joints:
            if joint.name == name:
                return joint
        raise KeyError(name)

    @property
    def start(self) -> dict[str, float]:
        return {j.name: j.start for j in self.joints}
