"""The SCARA hand-eye calibration procedure: move the arm, measure, fit, store.

It drives any ``Robot`` and ``Camera`` (the simulated rig or hardware through the
drivers): the supporting plane from one frame; arcs of the marker while the
shoulder turns in equal steps at two elbow angles; a track while the vertical
joint moves. Every move of a joint goes the same way as the first, so backlash is
taken up once and never reversed during measuring. From these,
``calibration.scara`` gives the paper's two-step result and the least-squares one.

A stored calibration goes stale when the camera moves: the supporting plane it
recorded no longer matches the one in view (:func:`plane_moved`).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, replace

import numpy as np

from calibration.scara import AxisCalibration, CalibrationError, fit_axis, two_step
from calibration.sensor import DepthBend, SensorCalibrationError, fit_depth_bend
from calibration.store import CalibrationFileError, CalibrationRecord, read_calibration
from drivers.frames import Camera
from drivers.rigs.kinematics import tool_tip
from drivers.robots.base import Robot
from pointgrasp.errors import ParameterError, PerceptionError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.perception.cloud import organized_cloud
from pointgrasp.perception.plane import Plane, segment_supporting_plane
from pointgrasp.tasks.camera_correction import (
    CorrectedCamera,
    FrameCorrection,
    correction_from_record,
    depth_point,
    measure_depth_scale,
)
from pointgrasp.tasks.lens import lens_intrinsics, measure_sim_board

STALE_ANGLE_DEG = 1.0
SEARCH_STEPS, SEARCH_STEP_DEG = 4, 8.0      # shoulder sweep that looks for the marker
STALE_OFFSET_M = 0.01


@dataclass(frozen=True)
class ScaraCapture:
    """Measurements of one calibration run (camera frame, m).

    Attributes
    ----------
    plane_normal : ndarray, shape (3,)
        Supporting plane's normal toward the camera; ``plane_offset`` its offset.
    arcs : list of ndarray (K, 3)
        Marker centres while only the shoulder turned by ``rotation`` per step.
    track : ndarray, shape (N, 3)
        Marker centres while only the vertical joint moved.
    rotation : float
        Shoulder step (rad), signed.
    track_depth : ndarray, shape (N, 3), optional
        The track's depth-only centres (centre pixel's ray times depth; NaN where no
        depth), for the depth scale.
    track_commanded : ndarray, shape (N,), optional
        The vertical joint's commanded position at each (m, from the first).
    """

    plane_normal: np.ndarray
    plane_offset: float
    arcs: list[np.ndarray]
    track: np.ndarray
    rotation: float
    track_depth: np.ndarray | None = None
    track_commanded: np.ndarray | None = None

    def to_dict(self) -> dict:
        extra = {} if self.track_depth is None else {
            "track_depth": self.track_depth.tolist(),
            "track_commanded": self.track_commanded.tolist()}
        return {"plane_normal": self.plane_normal.tolist(), "plane_offset": self.plane_offset,
                "arcs": [a.tolist() for a in self.arcs], "track": self.track.tolist(),
                "rotation_deg": math.degrees(self.rotation), **extra}


def bend_corrected(camera: Camera, bend: float) -> CorrectedCamera:
    """``camera`` with its measured radial depth bend ``1 + k r^2`` taken out of the depth
    (:func:`calibration.sensor.fit_depth_bend`); everything else passes through."""
    return CorrectedCamera(camera, FrameCorrection(bend=float(bend)))


def measure_depth_bend(camera: Camera) -> DepthBend:
    """The camera's radial depth bend from the supporting plane in a fresh frame."""
    frame = camera.read()
    plane = segment_supporting_plane(organized_cloud(frame, stride=2).valid_points())
    k = frame.intrinsics
    v, u = np.mgrid[0:k.height, 0:k.width]
    z = frame.depth
    distance = np.abs(((u - k.cx) / k.fx * plane.normal[0] + (v - k.cy) / k.fy *
                       plane.normal[1] + plane.normal[2]) * z + plane.offset)
    try:
        return fit_depth_bend(z, k.fx, k.fy, k.cx, k.cy, (z > 0) & (distance < 0.01))
    except SensorCalibrationError as exc:
        raise PerceptionError(f"the depth bend cannot be measured: {exc}") from None


def corrected_camera(camera: Camera, record: CalibrationRecord) -> Camera:
    """``camera`` with what a calibration file holds applied: the depth bend and scale taken
    out, the measured lens on the frames (each where it holds one)."""
    correction = correction_from_record(record, camera.intrinsics)
    if correction == FrameCorrection():
        return camera
    return CorrectedCamera(camera, correction)


def supporting_plane(camera: Camera) -> Plane:
    """The supporting plane in a fresh frame (normal toward the camera)."""
    frame = camera.read()
    return segment_supporting_plane(organized_cloud(frame, stride=2).valid_points())


def measure_marker_points(camera: Camera, detector: MarkerDetector, marker_id: int,
                          frames: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean fused centre (3,), mean depth-only centre (3,, NaN without depth) and the last
    rotation (3, 3) of a marker over ``frames`` frames.

    Raises PerceptionError when the marker is not seen in any of them.
    """
    positions, depths, rotation = [], [], None
    for _ in range(frames):
        frame = camera.read()
        seen = detector.measure(frame).markers.get(marker_id)
        if seen is not None:
            positions.append(seen.position)
            rotation = seen.rotation
            point = depth_point(seen, frame.intrinsics)
            if point is not None:
                depths.append(point)
    if not positions:
        raise PerceptionError(f"marker {marker_id} not seen: keep it in the camera's view "
                              f"during calibration")
    depth = np.mean(depths, axis=0) if depths else np.full(3, np.nan)
    return np.mean(positions, axis=0), depth, rotation


def measure_marker(camera: Camera, detector: MarkerDetector, marker_id: int,
                   frames: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Mean fused centre (3,) and the last rotation (3, 3) of a marker over ``frames`` frames.

    Raises PerceptionError when the marker is not seen in any of them.
    """
    position, _, rotation = measure_marker_points(camera, detector, marker_id, frames)
    return position, rotation


def bring_into_view(robot: Robot, camera: Camera, detector: MarkerDetector, marker_id: int,
                    direction: float = -1.0, margin: float = 0.15) -> float:
    """Turn the shoulder in steps (up to 32 degrees, the way ``direction`` says) until the
    marker is seen at least ``margin`` of the image's width inside its left and right
    edges, so that small moves keep it in view; returns the rotation made (rad). The
    marker may still be out of view after the last step: whoever measures next says so.
    """
    turned = 0.0
    for _ in range(SEARCH_STEPS):
        frame = camera.read()
        seen = detector.measure(frame).markers.get(marker_id)
        if seen is not None:
            x = float(np.mean(seen.corners[:, 0])) / frame.intrinsics.width
            if margin <= x <= 1 - margin:
                break
        step = math.copysign(math.radians(SEARCH_STEP_DEG), direction)
        robot.move_joints({"shoulder": step})
        turned += step
    return turned


def capture_scara(robot: Robot, camera: Camera, detector: MarkerDetector, marker_id: int,
                  *, rotation_deg: float = -6.0, rotations: int = 4,
                  elbow_offsets_deg: tuple[float, ...] = (0.0, -25.0),
                  track_steps: int = 4, track_step: float = -0.02,
                  poses: list | None = None) -> ScaraCapture:
    """Drive a SCARA rig through the calibration moves and measure.

    Parameters
    ----------
    rotation_deg, rotations
        Shoulder step (degrees, signed: choose the way that keeps the marker in view)
        and steps per arc.
    elbow_offsets_deg
        Elbow angles, relative to the start, of the arcs (each a different radius).
    track_steps, track_step
        Moves of the vertical joint (m each) for the track.
    poses : list, optional
        When given, ``(logical joint positions, marker rotation)`` of every
        measurement are appended (for baselines that need poses).

    When the marker is not in view at the start, the shoulder first sweeps (up to
    32 degrees, the way the rotations go) to find it. The arm returns to where it
    started.
    """
    plane = supporting_plane(camera)
    step = math.radians(rotation_deg)
    sign = math.copysign(1.0, step)
    moved = {"shoulder": 0.0, "elbow": 0.0, "z": 0.0}

    def move(delta):
        robot.move_joints(delta)
        for name, value in delta.items():
            moved[name] += value

    depth_track = []

    def measure():
        position, depth, rotation = measure_marker_points(camera, detector, marker_id)
        if poses is not None:
            poses.append((dict(moved), rotation))
        depth_track.append(depth)
        return position

    # Bring the marker into view first: the arm may start at the edge of the image.
    moved["shoulder"] += bring_into_view(robot, camera, detector, marker_id, sign)
    # Take up the backlash in the direction every later move goes.
    move({"shoulder": sign * math.radians(2), "elbow": sign * math.radians(2),
          "z": math.copysign(0.005, track_step)})
    arcs = []
    previous_elbow = 0.0
    for elbow in elbow_offsets_deg:
        change = math.radians(elbow) - previous_elbow
        if change:
            if change * sign < 0:
                raise CalibrationError("elbow offsets must go the same way as the rotations")
            move({"elbow": change})
            previous_elbow = math.radians(elbow)
        arc = [measure()]
        for _ in range(rotations):
            move({"shoulder": step})
            arc.append(measure())
        arcs.append(np.array(arc))
    del depth_track[:]                 # the arcs' depth points are not used
    track = [measure()]
    for _ in range(track_steps):
        move({"z": track_step})
        track.append(measure())
    robot.move_joints({name: -value for name, value in moved.items()})
    return ScaraCapture(plane.normal, float(plane.offset), arcs, np.array(track), step,
                        np.array(depth_track), track_step * np.arange(track_steps + 1))


def calibrate_two_step(capture: ScaraCapture) -> AxisCalibration:
    """Paper 002's method on a capture: plane normal + the first shoulder step."""
    arc = capture.arcs[0]
    return two_step(capture.plane_normal, arc[0], arc[1], capture.rotation)


def calibrate_least_squares(capture: ScaraCapture, seed: int = 0) -> AxisCalibration:
    """The least-squares axis over all arcs and the track."""
    return fit_axis(capture.arcs, capture.track, capture.plane_normal, rng=seed)


def plane_moved(stored_normal: np.ndarray, stored_offset: float, plane: Plane) -> str | None:
    """Why a calibration made with the stored plane is stale now, or None if it still holds."""
    angle = math.degrees(math.acos(float(np.clip(np.dot(stored_normal, plane.normal), -1, 1))))
    shift = abs(plane.offset - stored_offset)
    if angle > STALE_ANGLE_DEG or shift > STALE_OFFSET_M:
        return (f"the supporting plane moved by {angle:.2f} deg and {shift * 1000:.0f} mm in "
                f"the camera's view since the calibration (the camera was moved)")
    return None


@dataclass(frozen=True)
class CartesianCapture:
    """Marker centres (N, 3, camera frame, m) at tool positions the arm believes it reached
    (N, 3, robot frame, m, from the firmware's logical joints) with tool yaws (N,) rad.
    The first three are paper 001's positions 0, 1 (along robot x) and 2 (then along y)."""

    markers: np.ndarray
    tool_robot: np.ndarray
    yaw: np.ndarray
    plane_normal: np.ndarray
    plane_offset: float
    markers_depth: np.ndarray | None = None
    """Depth-only centres (N, 3) for the depth scale, NaN where no depth."""

    def to_dict(self) -> dict:
        extra = ({} if self.markers_depth is None
                 else {"markers_depth": self.markers_depth.tolist()})
        return {"markers": self.markers.tolist(), "tool_robot": self.tool_robot.tolist(),
                "yaw": self.yaw.tolist(), "plane_normal": self.plane_normal.tolist(),
                "plane_offset": self.plane_offset, **extra}


def capture_cartesian(robot: Robot, camera: Camera, detector: MarkerDetector, rig,
                      step: float = 0.03, heights: tuple[float, ...] = (0.0, 0.03)
                      ) -> CartesianCapture:
    """Visit a grid of tool positions around the start by inverse kinematics and measure.

    Positions are what the firmware believes (the rig's start plus the moves sent):
    an encoder-less arm is off by its unknown start and lost steps, which a
    least-squares fit over many points averages and a 3-point fit does not.
    """
    from drivers.rigs.kinematics import dobot_ik

    plane = supporting_plane(camera)
    q = dict(rig.start)
    tip0 = tool_tip(rig, q)
    offsets = [(0, 0), (step, 0), (step, step)] + [
        (dx, dy) for dx in (-step, 0, step) for dy in (-step, 0, step)
        if (dx, dy) not in ((0, 0), (step, 0), (step, step))]
    markers, depths, tools, yaws = [], [], [], []
    for dz in heights:
        for dx, dy in offsets:
            target = dobot_ik(rig, tip0 + np.array([dx, dy, dz]), guess=q)
            robot.move_joints({name: target[name] - q[name] for name in target})
            q = target
            fused, depth, _ = measure_marker_points(camera, detector, rig.marker.id)
            markers.append(fused)
            depths.append(depth)
            tools.append(tool_tip(rig, q))
            yaws.append(q["base"])
    robot.move_joints({name: rig.start[name] - q[name] for name in q})
    return CartesianCapture(np.array(markers), np.array(tools), np.array(yaws), plane.normal,
                            float(plane.offset), np.array(depths))


# --- calibrating an open rig, and checking a stored calibration ---------------------------------
def camera_info(rig) -> dict:
    """What a calibration file records of ``rig``'s camera (model and intrinsics)."""
    k = rig.camera.intrinsics
    return {"model": rig.spec.camera.model, "width": k.width, "height": k.height,
            "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy}


def check_stored(path, rig) -> tuple[CalibrationRecord | None, str]:
    """The calibration stored at ``path`` if it still holds for ``rig``, else None and why.

    Raises
    ------
    CalibrationFileError
        The file is another rig's or camera's, of a newer format, or damaged: it is
        not to be replaced unasked.
    """
    from pathlib import Path

    if not Path(path).exists():
        return None, "no calibration yet"
    stored = read_calibration(path, rig=rig.spec.name, camera=camera_info(rig))
    try:
        normal = np.asarray(stored.measurements["plane_normal"], dtype=float)
        offset = float(stored.measurements["plane_offset"])
        if normal.shape != (3,) or not np.all(np.isfinite(normal)):
            raise ValueError(normal)
    except (KeyError, TypeError, ValueError):
        raise CalibrationFileError(f"{path}: malformed calibration file (no valid plane): "
                                   f"recalibrate into another file, or replace it "
                                   f"(calibrate --force)") from None
    stale = plane_moved(normal, offset, supporting_plane(corrected_camera(rig.camera, stored)))
    return (stored, "still valid") if stale is None else (None, stale)


def axis_from_record(record: CalibrationRecord) -> AxisCalibration:
    """The SCARA shoulder axis (camera frame) a calibration file holds."""
    try:
        z_axis = np.asarray(record.result["z_axis"], dtype=float)
        point = np.asarray(record.result["point"], dtype=float)
        if z_axis.shape != (3,) or point.shape != (3,) or not (
                np.all(np.isfinite(z_axis)) and np.all(np.isfinite(point))):
            raise ValueError(z_axis)
    except (KeyError, TypeError, ValueError):
        raise CalibrationFileError(f"the {record.method} calibration holds no valid shoulder "
                                   f"axis: recalibrate") from None
    return AxisCalibration(z_axis / np.linalg.norm(z_axis), point, record.method,
                           float(record.result.get("axis_sigma_deg", float("nan"))))


def calibrate_rig(rig, detector: MarkerDetector, method: str = "least_squares", seed: int = 0,
                  lens: dict | None = None) -> tuple[CalibrationRecord, dict]:
    """Calibrate an open rig (``pointgrasp.tasks.rigs.OpenRig``) by ``method``.

    SCARA: ``least_squares`` or ``two_step`` (paper 002); Dobot: ``least_squares`` or
    ``three_point`` (paper 001). ``lens`` (:func:`pointgrasp.tasks.lens.read_lens`) is the
    measured colour lens, used for the whole calibration and stored with it; a simulated
    rig measures its own from board views (:func:`pointgrasp.tasks.lens.measure_sim_board`),
    and its depth scale from the board's depth.
    Returns the record to store and a summary (with the error against the simulator's
    truth when the rig is simulated).
    """
    methods = ("least_squares", "two_step") if rig.spec.kind == "scara" else (
        "least_squares", "three_point")
    if method not in methods:
        raise ParameterError(f"method {method}: the {rig.spec.name} rig's methods are "
                             f"{', '.join(methods)}")
    calibrate = _calibrate_scara if rig.spec.kind == "scara" else _calibrate_cartesian
    # The fits compare positions within one capture, whose systematic errors (depth scale,
    # printed size) are common to all: weigh ArUco and depth by their noise alone.
    detector = copy.copy(detector)
    detector.noise = replace(detector.noise, depth_scale_std=0.0, size_std=0.0)
    board = None
    if lens is None and rig.sim is not None:
        board = measure_sim_board(rig.sim)
        lens = board.lens
    if lens is None:
        return calibrate(rig, detector, method, seed, None)
    nominal = camera_info(rig)
    try:
        k = lens_intrinsics(lens, nominal["width"], nominal["height"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ParameterError(f"the lens does not fit this camera: {exc}") from None
    measured = replace(rig, camera=CorrectedCamera(rig.camera, FrameCorrection(intrinsics=k)))
    record, summary = calibrate(measured, detector, method, seed, board)
    record = replace(record, camera=nominal, result={**record.result, "lens": lens})
    summary["lens"] = {key: lens[key] for key in ("fx", "fy", "cx", "cy", "distortion")}
    if rig.sim is not None:
        true = rig.sim.true_intrinsics()
        summary["simulated_focal_error"] = k.fx / true.fx - 1
        summary["simulated_principal_point_error_px"] = math.hypot(k.cx - true.cx,
                                                                   k.cy - true.cy)
    return record, summary


def _unscaled(capture: ScaraCapture, scale: float) -> ScaraCapture:
    """``capture`` in true metres: camera-frame points and the plane's offset divided by
    the measured depth scale, as the corrected camera will see them (and the stored
    plane's check of staleness compare)."""
    return replace(capture, arcs=[a / scale for a in capture.arcs], track=capture.track / scale,
                   track_depth=capture.track_depth / scale,
                   plane_offset=capture.plane_offset / scale)


def _calibrate_scara(rig, detector, method, seed, board):
    spec = rig.spec
    bend = measure_depth_bend(rig.camera)
    camera = bend_corrected(rig.camera, bend.k)
    capture = capture_scara(rig.robot, camera, detector, spec.marker.id,
                            track_steps=DEPTH_TRACK_STEPS)
    track_scale = measure_depth_scale(capture.track_depth, capture.track_commanded)
    # A board of measured size, where there are views of it, is the better measure: the
    # track's scale is kept in the quality report as a check.
    scale = track_scale if board is None else board.depth_scale(bend.k)
    capture = _unscaled(capture, scale.scale)
    axis = (calibrate_two_step(capture) if method == "two_step"
            else calibrate_least_squares(capture, seed=seed))
    quality = {"residual_rms_mm": 1000 * axis.residual_rms,
               "axis_sigma_deg": axis.axis_sigma_deg,
               "predicted_error_mm_at_200mm": 200 * math.radians(axis.axis_sigma_deg)
               if math.isfinite(axis.axis_sigma_deg) else None}
    quality["plane_rms_mm"] = {"before_bend": 1000 * bend.rms_before,
                               "after_bend": 1000 * bend.rms_after}
    quality["depth_scale"] = scale.to_dict()
    quality["depth_scale_from"] = "track" if board is None else "board"
    quality["depth_scale_track"] = track_scale.to_dict()
    depth = {"depth_scale": scale.scale, "depth_scale_std": scale.std}
    record = CalibrationRecord(spec.name, camera_info(rig), axis.method,
                               {**axis.to_dict(), "depth_bend": bend.k, **depth},
                               capture.to_dict(), quality)
    summary = {"method": axis.method, "z_axis": axis.z_axis.tolist(),
               "point": axis.point.tolist(), "axis_sigma_deg": axis.axis_sigma_deg,
               "residual_rms_mm": 1000 * axis.residual_rms, "depth_bend": bend.k, **depth}
    if rig.sim is not None:
        true_axis = rig.sim.T_cam_robot[:3, 2]
        summary["simulated_axis_error_deg"] = math.degrees(math.acos(
            min(1.0, float(axis.z_axis @ true_axis))))
        summary["simulated_depth_scale_error"] = scale.scale / rig.sim.errors.depth_scale - 1
    return record, summary


DEPTH_TRACK_STEPS = 6
"""Steps of the vertical joint (2 cm each, all downward after the backlash is taken up)
in ``calibrate``'s track: 12 cm of travel give the depth scale to about 0.3 % (the
capture's default 4 steps, 0.6 %); the simulated vicra's table is about 16 cm below."""


def _calibrate_cartesian(rig, detector, method, seed, board):
    from calibration.cartesian import fit_least_squares, three_point

    spec = rig.spec
    capture = capture_cartesian(rig.robot, rig.camera, detector, spec)
    depth = measure_depth_scale(capture.markers_depth, capture.tool_robot)
    offset = np.array([0.0, 0.0, spec.marker.height_above_tool_tip])
    if method == "three_point":
        T, scale, rms = three_point(capture.markers[:3], capture.tool_robot[0], offset), 1.0, None
    else:
        fit = fit_least_squares(capture.markers, capture.tool_robot, capture.yaw, offset,
                                fit_depth_scale=True)
        T, scale, rms = fit.T_cam_robot, fit.depth_scale, 1000 * fit.rms
    # fit_scale: the hand-eye fit's scale of the fused markers. The depth scale from the
    # commanded steps is reported, not applied: an encoder-less Dobot's believed positions
    # are off by its unknown start through the arm's non-linear kinematics, which biased
    # it by ~1.4 % (5 of its sigmas) on the simulated rig; a vertical-only track would not.
    # A board's depth is not biased so; its scale is reported too, but not yet applied: the
    # fit above is made in the uncorrected depth.
    result = {"T_cam_robot": T.tolist(), "fit_scale": scale}
    quality = {"residual_rms_mm": rms, "depth_scale_unapplied": depth.to_dict()}
    summary = {"method": method, "residual_rms_mm": rms, **result,
               "depth_scale_unapplied": depth.scale, "depth_scale_unapplied_std": depth.std}
    if board is not None:
        measured = board.depth_scale()
        quality["depth_scale_board_unapplied"] = measured.to_dict()
        summary["depth_scale_board_unapplied"] = measured.scale
    record = CalibrationRecord(spec.name, camera_info(rig), method, result,
                               capture.to_dict(), quality)
    if rig.sim is not None:
        # How far the calibration puts workspace points from where they are.
        grid = np.stack(np.meshgrid(np.linspace(*spec.workspace_radius, 4),
                                    np.linspace(-0.1, 0.1, 4), [0.0, 0.05]), -1).reshape(-1, 3)
        T_true = rig.sim.T_cam_robot
        errors = np.linalg.norm(grid @ (T[:3, :3] - T_true[:3, :3]).T + T[:3, 3]
                                - T_true[:3, 3], axis=1)
        summary["simulated_workspace_error_mm"] = float(1000 * np.median(errors))
        summary["simulated_workspace_max_error_mm"] = float(1000 * errors.max())
        summary["simulated_depth_scale_error"] = depth.scale / rig.sim.errors.depth_scale - 1
        if board is not None:
            summary["simulated_board_depth_scale_error"] = (
                summary["depth_scale_board_unapplied"] / rig.sim.errors.depth_scale - 1)
    return record, summary


# --- the vertical joint's zero from vision ------------------------------------------------------
def rezero_height(robot: Robot, camera: Camera, detector: MarkerDetector, rig,
                  frames: int = 4) -> tuple[float, float] | None:
    """Tell the firmware where the vertical joint is, as vision sees it (a homing).

    The fingertips' height above the table is the marker's distance from the supporting
    plane less its height above them; the firmware's belief is off by the unknown start,
    which would put its lower limit off the table by as much. Returns (believed, seen)
    heights (m), or None for a robot that cannot be re-zeroed (``set_position``).
    """
    set_position = getattr(robot, "set_position", None)
    logical = getattr(robot, "logical", None)
    if set_position is None or logical is None:
        return None
    plane = supporting_plane(camera)
    marker = measure_marker(camera, detector, rig.marker.id, frames)[0]
    seen = float(marker @ plane.normal + plane.offset) - rig.marker.height_above_tool_tip
    lo, hi = rig.joint("z").limits
    if not lo <= seen <= hi:
        raise PerceptionError(f"vision puts the fingertips {seen * 1000:.0f} mm above the "
                              f"table, outside the z joint's {lo * 1000:.0f}-"
                              f"{hi * 1000:.0f} mm: is the table the plane in view?")
    believed = float(logical["z"])
    set_position({"z": seen})
    return believed, seen


# --- backlash from the marker track -----------------------------------------------------------
BACKLASH_CYCLE = (1, 1, -1, -1, 1, 1, -1, -1, 1)    # moves in units of the step: 4 reversals


def estimate_backlash(robot: Robot, camera: Camera, detector: MarkerDetector, rig,
                      calibration: AxisCalibration, step: float = math.radians(3.0),
                      frames: int = 4) -> dict[str, dict]:
    """The backlash of a SCARA's shoulder and elbow as the camera sees it (rad).

    Each joint moves by ``step`` in the cycle ``BACKLASH_CYCLE``. A move that goes the
    same way as the one before turns the joint by the full step; one that reverses
    loses the play first. Both kinds are measured the same way (the marker's angle
    about the calibrated shoulder axis, or the elbow angle its distance from the axis
    implies), so the backlash is the mean difference, free of any offset in either
    measurement. The arm ends where it started, the last move of each joint positive
    (as ``BacklashCompensator.take_up`` leaves it).

    Returns
    -------
    dict
        Per joint: ``backlash`` (rad, not below 0) and ``sigma`` (its standard error).
    """
    from drivers.rigs.kinematics import elbow_from_radius

    a1, a2 = rig.links["a1"], rig.links["a2"]
    elbow_sign = math.copysign(1.0, getattr(robot, "logical", {}).get("elbow", 1.0))

    def angle(joint: str) -> float:
        position = measure_marker(camera, detector, rig.marker.id, frames)[0]
        radial = calibration.radial(position)
        if joint == "elbow":
            return elbow_from_radius(float(np.linalg.norm(radial)), a1, a2, elbow_sign)
        reference = np.cross(calibration.z_axis, [1.0, 0.0, 0.0])
        reference = np.cross(reference, calibration.z_axis)
        return math.atan2(float(np.cross(reference, radial) @ calibration.z_axis),
                          float(reference @ radial))

    result = {}
    for joint in ("shoulder", "elbow"):
        robot.move_joints({joint: step})             # take up the play the positive way
        previous, last_sign = angle(joint), 1
        full, reversed_ = [], []
        for sign in BACKLASH_CYCLE:
            robot.move_joints({joint: sign * step})
            now = angle(joint)
            turned = sign * ((now - previous + math.pi) % (2 * math.pi) - math.pi)
            (full if sign == last_sign else reversed_).append(turned)
            previous, last_sign = now, sign
        # Back to the start (2 steps up), ending with a positive move: the two reversals'
        # losses cancel, and the play is taken up the positive way as it was.
        robot.move_joints({joint: -3 * step})
        robot.move_joints({joint: step})
        difference = float(np.mean(full) - np.mean(reversed_))
        sigma = float(math.sqrt(np.var(full, ddof=1) / len(full)
                                + np.var(reversed_, ddof=1) / len(reversed_)))
        result[joint] = {"backlash": max(0.0, difference), "sigma": sigma}
    return result
