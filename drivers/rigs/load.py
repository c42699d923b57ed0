"""Rig files: the YAML descriptions in ``drivers/rigs/`` (package data) and their validation.

A rig file gives lengths in mm and angles in degrees, because that is how people
measure an arm; :func:`load_rig` converts everything to metres and radians and
checks every value, naming the field of the first one that is missing or
impossible.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from drivers.documents import DocumentError, Fields, read_document, shown
from drivers.rigs.kinematics import marker_position
from drivers.rigs.spec import (
    JOINT_UNITS,
    JOINTS,
    KINDS,
    LINKS,
    TARGET_MARKERS_MAX,
    CameraSpec,
    JointSpec,
    MarkerSpec,
    RigError,
    RigSpec,
)

# The rig files ship inside this package (importlib.resources finds them in a wheel too).
RIGS_DIR = Path(str(resources.files("drivers.rigs")))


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
    marker = T_cam_robot[:3, :3] @ marker_position(rig, rig.start) + T_cam_robot[:3, 3]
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
