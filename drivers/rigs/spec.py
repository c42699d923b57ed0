"""Rig descriptions: the YAML files in ``drivers/rigs/`` (package data) and their validation.

A rig file gives lengths in mm and angles in degrees, because that is how people
measure an arm; :func:`load_rig` converts everything to metres and radians and
checks every value, naming the field of the first one that is missing or
impossible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from drivers.documents import DocumentError, Fields, read_document, shown
from drivers.errors import DriverError

# The rig files ship inside this package (importlib.resources finds them in a wheel too).
RIGS_DIR = Path(str(resources.files("drivers.rigs")))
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

    def marker_position(self, q: dict[str, float]) -> np.ndarray:
        """Nominal marker centre in the robot frame (m), shape (3,), at joint positions ``q``."""
        tip = self.tool_tip(q)
        return tip + np.array([0.0, 0.0, self.marker.height_above_tool_tip])

    def tool_tip(self, q: dict[str, float]) -> np.ndarray:
        """Nominal tool tip in the robot frame (m), shape (3,), at joint positions ``q``."""
        L = self.links
        if self.kind == "scara":
            s, e = q["shoulder"], q["elbow"]
            return np.array([L["a1"] * math.cos(s) + L["a2"] * math.cos(s + e),
                             L["a1"] * math.sin(s) + L["a2"] * math.sin(s + e), q["z"]])
        base, rear, fore = q["base"], q["rear_arm"], q["forearm"]
        reach = L["rear_arm"] * math.sin(rear) + L["forearm"] * math.cos(fore) + L["tool_reach"]
        height = (L["base_height"] + L["rear_arm"] * math.cos(rear) - L["forearm"] * math.sin(fore)
                  - L["tool_drop"])
        return np.array([reach * math.cos(base), reach * math.sin(base), height])

    @property
    def start(self) -> dict[str, float]:
        return {j.name: j.start for j in self.joints}


def rig_path(name_or_path: str | Path) -> Path:
    """The file of a rig given by name (``vicra``, ``dobot``) or path."""
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        return path
    return RIGS_DIR / f"{name_or_path}.yaml"


def load_rig(name_or_path: str | Path) -> RigSpec:
    """Read and validate a rig description.

    Raises
    ------
    RigError
        When the file is missing or unreadable, or a value is missing or impossible;
        the message names the field.
    """
    path = rig_path(name_or_path)
    try:
        raw = read_document(path, "yaml")
    except FileNotFoundError:
        known = ", ".join(sorted(p.stem for p in RIGS_DIR.glob("*.yaml")))
        raise RigError(f"{path}: no such rig file (known rigs: {known})") from None
    except DocumentError as error:
        raise RigError(f"{path}: cannot read the rig file: {error}") from None
    return parse_rig(raw, source=path.name)


def parse_rig(raw: object, source: str = "rig") -> RigSpec:
    """Validate a rig description already parsed from YAML (see :func:`load_rig`)."""
    r = Fields(raw, RigError, source, "a rig file", "a YAML mapping")
    kind = r.choice("kind", KINDS)
    links = {name: r.positive(f"links_mm.{name}") / 1000.0 for name in LINKS[kind]}
    joints = tuple(_joint(r, name) for name in JOINTS[kind])
    spread = {"rad": math.radians(r.number("initial_position_spread.deg", low=0.0)),
              "m": r.number("initial_position_spread.mm", low=0.0) / 1000.0}
    tool_limits = tuple(math.radians(v) for v in r.interval("tool.limits_deg"))
    if tool_limits[0] < -1e-9 or tool_limits[1] > math.pi + 1e-9:
        r.fail("tool.limits_deg", "the tool servo turns within 0..180 deg")
    marker, camera = _marker(r), _camera(r)
    scara = kind == "scara"
    rig = RigSpec(
        name=r.text("name"), kind=kind, links=links, joints=joints, initial_spread=spread,
        tool_limits=tool_limits,
        gripper_max_width=r.positive("gripper.max_width_mm") / 1000.0,
        finger_force=r.positive("gripper.finger_force_n"),
        finger_length=r.positive("gripper.finger_length_mm") / 1000.0,
        marker=marker, camera=camera,
        workspace_radius=tuple(v / 1000.0 for v in r.interval("workspace.radius_mm", low=0.0)),
        workspace_angle=tuple(math.radians(v) for v in r.interval("workspace.angle_deg")),
        column_height=r.positive("column_height_mm") / 1000.0 if scara else 0.0,
        tool_length=r.positive("tool_length_mm") / 1000.0 if scara else 0.0)
    _check_workspace(rig, r)
    _check_marker_visible(rig, r)
    return rig


def _joint(r: Fields, name: str) -> JointSpec:
    key = f"joints.{name}"
    unit = r.choice(f"{key}.unit", (JOINT_UNITS[name],))
    scale = math.radians(1.0) if unit == "deg" else 1e-3
    limits = tuple(v * scale for v in r.interval(f"{key}.limits"))
    start = r.number(f"{key}.start") * scale
    if not limits[0] <= start <= limits[1]:
        r.fail(f"{key}.start", f"{start / scale:g} {unit} lies outside the joint's limits")
    holding_key = "holding_torque_nm" if unit == "deg" else "holding_force_n"
    return JointSpec(
        name=name, unit="rad" if unit == "deg" else "m", limits=limits, start=start,
        steps_per_unit=r.positive(f"{key}.steps_per_unit") / scale,
        microsteps=r.integer(f"{key}.microsteps", low=1),
        backlash=r.number(f"{key}.backlash", low=0.0) * scale,
        max_speed=r.positive(f"{key}.max_speed") * scale,
        holding=r.positive(f"{key}.{holding_key}"))


def _marker(r: Fields) -> MarkerSpec:
    dictionary = r.text("marker.dictionary")
    if not dictionary.startswith("DICT_") or not hasattr(cv2.aruco, dictionary):
        r.fail("marker.dictionary", f"unknown ArUco dictionary {shown(dictionary)}")
    marker_count = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)) \
        .bytesList.shape[0]
    marker_id = r.integer("marker.id", low=0)
    if marker_id + TARGET_MARKERS_MAX >= marker_count:
        r.fail("marker.id", f"{dictionary} has ids 0..{marker_count - 1}, and the "
                            f"{TARGET_MARKERS_MAX} after the arm's are used on the table: use "
                            f"an id below {marker_count - TARGET_MARKERS_MAX}")
    return MarkerSpec(id=marker_id, dictionary=dictionary,
                      size=r.positive("marker.size_mm") / 1000.0,
                      height_above_tool_tip=r.number("marker.height_above_tool_tip_mm") / 1000.0)


def _camera(r: Fields) -> CameraSpec:
    width, height = r.numbers("camera.resolution", 2, "[width, height] in pixels",
                              positive_integers=True)
    camera_range = tuple(v / 1000.0 for v in r.interval("camera.range_mm", low=0.0))
    position = r.numbers("camera.position_mm", 3, "[x, y, z] in mm")
    model = r.get("camera.model", "RGB-D camera")
    if not isinstance(model, str | int | float) or isinstance(model, bool):
        r.fail("camera.model", f"must be a name, got {shown(model)}")
    return CameraSpec(
        model=str(model), width=width, height=height,
        horizontal_fov=math.radians(r.number("camera.horizontal_fov_deg", low=1.0, high=179.0)),
        range=camera_range, position=tuple(v / 1000.0 for v in position),
        pan=math.radians(r.number("camera.pan_deg")),
        tilt=math.radians(r.number("camera.tilt_deg", low=-89.0, high=89.0)))


def _check_workspace(rig: RigSpec, r: Fields) -> None:
    """The workspace must lie within the arm's reach and one turn of the base."""
    L = rig.links
    reach = (L["a1"] + L["a2"] if rig.kind == "scara"
             else L["rear_arm"] + L["forearm"] + L["tool_reach"])
    if rig.workspace_radius[1] > reach:
        r.fail("workspace.radius_mm", f"{rig.workspace_radius[1] * 1000:g} mm is beyond the "
                                      f"arm's reach of {reach * 1000:g} mm")
    if rig.workspace_angle[0] < -math.pi or rig.workspace_angle[1] > math.pi:
        r.fail("workspace.angle_deg", "must lie within -180..180 deg")


def _check_marker_visible(rig: RigSpec, r: Fields) -> None:
    """The end-effector marker must lie in the camera's view and depth range at the start pose."""
    cam = rig.camera
    T_cam_robot = np.linalg.inv(cam.T_robot_cam())
    marker = T_cam_robot[:3, :3] @ rig.marker_position(rig.start) + T_cam_robot[:3, 3]
    key = "camera.position_mm/pan_deg/tilt_deg"
    if not cam.range[0] <= marker[2] <= cam.range[1]:
        r.fail(key, f"the marker at the start pose is {marker[2]:.2f} m deep, outside the "
                    f"camera range {cam.range[0]:g}-{cam.range[1]:g} m")
    f = cam.focal_px
    u = f * marker[0] / marker[2] + (cam.width - 1) / 2.0
    v = f * marker[1] / marker[2] + (cam.height - 1) / 2.0
    if not (0 <= u < cam.width and 0 <= v < cam.height):
        r.fail(key, f"the marker at the start pose is outside the image (pixel {u:.0f}, "
                    f"{v:.0f})")
