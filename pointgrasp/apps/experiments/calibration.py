"""Hand-eye calibration methods side by side on the simulated VICRA with its realistic
errors, the camera re-aimed between trials (:func:`calibration_experiment`)."""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from calibration.cartesian import three_point
from calibration.scara import CalibrationError
from drivers.errors import OutOfReachError
from drivers.rigs.kinematics import marker_position, scara_ik
from drivers.sim import SimRig, load_rig
from pointgrasp.apps.experiments.common import (
    MARKER_HEIGHT_ABOVE_TARGET,
    angle_deg,
    bend_corrected_camera,
    reaim_camera,
)
from pointgrasp.errors import ParameterError, PerceptionError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.tasks.calibrate import (
    calibrate_least_squares,
    calibrate_two_step,
    capture_scara,
    measure_marker,
)

OPENCV_HAND_EYE = {"opencv_tsai": cv2.CALIB_HAND_EYE_TSAI, "opencv_park": cv2.CALIB_HAND_EYE_PARK,
                   "opencv_horaud": cv2.CALIB_HAND_EYE_HORAUD,
                   "opencv_andreff": cv2.CALIB_HAND_EYE_ANDREFF,
                   "opencv_daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
OPENCV_ROBOT_WORLD = {"opencv_rw_shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
                      "opencv_rw_li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}
METHODS = ("two_step", "least_squares", "three_point", *OPENCV_HAND_EYE, *OPENCV_ROBOT_WORLD)
METRICS = ("axis_error_deg", "position_error_mm", "axis_offset_mm")
FAILED = (np.full(3, np.nan), np.full(3, np.nan))     # the axis and point of a failed method


def three_point_scara(sim: SimRig, detector: MarkerDetector, step: float = 0.05,
                      camera=None) -> np.ndarray:
    """Paper 001's 3-point method on a SCARA: from a pose in the middle of the view, the
    tool moves along robot x, then y, by inverse kinematics from where the firmware
    believes the joints are (which an encoder-less arm gets wrong by its unknown start)."""
    rig, robot = sim.rig, sim.robot
    home = dict(robot.logical)
    elbow_sign = math.copysign(1.0, home["elbow"])
    tip0 = np.array([0.36, 0.0, home["z"]])
    markers = []
    for target in (tip0, tip0 + [step, 0, 0], tip0 + [step, step, 0]):
        q = scara_ik(rig, target, elbow_sign)
        robot.move_joints({name: q[name] - robot.logical[name] for name in q})
        markers.append(measure_marker(camera or sim.camera, detector, rig.marker.id)[0])
    robot.move_joints({name: home[name] - robot.logical[name] for name in home})
    # At position 0 the tool's x is not the robot's: the marker sits on the wrist axis,
    # so its offset from the tool tip is vertical and turns with nothing.
    offset_tool = np.array([0.0, 0.0, rig.marker.height_above_tool_tip])
    return three_point(np.array(markers), tip0, offset_tool)


def _transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The 4 x 4 transform of a rotation (3, 3) and a translation (3,) or (3, 1)."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t.ravel()
    return T


def opencv_baselines(sim: SimRig, poses: list, positions: list) -> dict[str, np.ndarray]:
    """``T_cam_robot`` from OpenCV's AX=XB solvers on the calibration's 4-DOF motions."""
    rig = sim.rig
    start = rig.start
    R_base2gripper, t_base2gripper, R_target2cam, t_target2cam = [], [], [], []
    for (moved, rotation), position in zip(poses, positions, strict=True):
        q = {name: start[name] + moved.get(name, 0.0) for name in start}
        yaw = q["shoulder"] + q["elbow"]
        R_gripper = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw),
                              math.cos(yaw), 0], [0, 0, 1.0]])
        t_gripper = marker_position(rig, q)
        R_base2gripper.append(R_gripper.T)
        t_base2gripper.append(-R_gripper.T @ t_gripper)
        R_target2cam.append(rotation)
        t_target2cam.append(position)
    results = {}
    for name, method in OPENCV_HAND_EYE.items():
        try:
            R, t = cv2.calibrateHandEye(R_base2gripper, t_base2gripper, R_target2cam,
                                        t_target2cam, method=method)
            results[name] = np.linalg.inv(_transform(R, t))      # it gives T_robot_cam
        except cv2.error:
            results[name] = np.full((4, 4), np.nan)
    R_cam2marker = [r.T for r in R_target2cam]
    t_cam2marker = [-r.T @ t for r, t in zip(R_target2cam, t_target2cam, strict=True)]
    for name, method in OPENCV_ROBOT_WORLD.items():
        try:
            R, t, _, _ = cv2.calibrateRobotWorldHandEye(R_cam2marker, t_cam2marker,
                                                        R_base2gripper, t_base2gripper,
                                                        method=method)
            results[name] = _transform(R, t)
        except cv2.error:
            results[name] = np.full((4, 4), np.nan)
    return results


def calibration_experiment(trials: int = 10, seed: int = 0, rig_name: str = "vicra",
                           progress: Callable[[int], None] | None = None) -> dict:
    """Calibration methods side by side on the simulated rig (realistic profile).

    Each trial is a new rig (seeded) with the camera re-aimed by up to 4 degrees in pan
    and tilt. For each method: the angle between its shoulder axis and the true one,
    and ``position_error_mm``, the tool positioning error that axis error causes with
    the marker 0.2 m above the target (paper 002's set-up), over the trials.
    """
    rng = np.random.default_rng(seed)
    rig = load_rig(rig_name)
    errors: dict[str, dict[str, list[float]]] = {}
    lost_captures = 0
    for _ in range(trials):
        sim = SimRig(rig, seed=int(rng.integers(2**31)), objects=0, targets=0)
        try:
            reaim_camera(sim, rng, 4.0)
            axes = _trial_axes(sim)
            if axes is None:
                lost_captures += 1            # the re-aimed camera lost the marker
                continue
            for name, (axis, point) in axes.items():
                for metric, value in _scores(sim, axis, point).items():
                    errors.setdefault(name, {}).setdefault(metric, []).append(value)
        finally:
            sim.close()
            if progress is not None:
                progress(1)
    methods = {name: _method_summary(errors.get(name, {}), lost_captures) for name in METHODS}
    return {"rig": rig_name, "trials": trials, "seed": seed, "captures_lost": lost_captures,
            "marker_height_above_target_m": MARKER_HEIGHT_ABOVE_TARGET, "methods": methods}


def _trial_axes(sim: SimRig) -> dict[str, tuple[np.ndarray, np.ndarray]] | None:
    """Each method's shoulder axis (3,) and a point (3,) on it (camera frame), NaN where
    the method failed; None when the capture lost the marker."""
    rig = sim.rig
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size)
    poses: list = []
    try:
        camera = bend_corrected_camera(sim)
        capture = capture_scara(sim.robot, camera, detector, rig.marker.id, poses=poses)
    except PerceptionError:
        return None
    positions = [p for arc in capture.arcs for p in arc] + list(capture.track)
    axes = {}
    for name, method in (("two_step", calibrate_two_step),
                         ("least_squares", calibrate_least_squares)):
        try:
            result = method(capture)
            axes[name] = (result.z_axis, result.point)
        except CalibrationError:
            axes[name] = FAILED
    try:
        T = three_point_scara(sim, detector, camera=camera)
        axes["three_point"] = (T[:3, 2], T[:3, 3])
    except (CalibrationError, OutOfReachError, ParameterError, PerceptionError):
        axes["three_point"] = FAILED
    for name, T in opencv_baselines(sim, poses, positions).items():
        axes[name] = (T[:3, 2], T[:3, 3])     # the robot origin lies on the axis
    return axes


def _method_summary(errors: dict[str, list[float]], lost_captures: int) -> dict:
    """One method's median and 95th percentile of each metric over the trials it did not
    fail, and its failures (the captures lost count for every method)."""
    scores = {metric: np.array(values) for metric, values in errors.items()}
    axis = scores.get("axis_error_deg", np.array([]))
    summary = {metric: _summary(values[np.isfinite(values)])
               for metric, values in scores.items()} or {
        metric: _summary(axis) for metric in METRICS}
    summary["failed"] = int(np.count_nonzero(~np.isfinite(axis))) + lost_captures
    return summary


def _workspace_targets(sim: SimRig) -> np.ndarray:
    """Targets (N, 3) spread over the workspace on the table, robot frame (m)."""
    rig = sim.rig
    radii = np.linspace(*rig.workspace_radius, 4)
    angles = np.linspace(*rig.workspace_angle, 5)
    r, a = np.meshgrid(radii, angles)
    return np.column_stack([(r * np.cos(a)).ravel(), (r * np.sin(a)).ravel(),
                            np.zeros(r.size)])


def _scores(sim: SimRig, axis: np.ndarray, point: np.ndarray) -> dict[str, float]:
    """How an estimated shoulder axis (camera frame) errs against the truth.

    ``axis_error_deg``: its angle to the true axis. ``position_error_mm``: the median,
    over targets spread over the workspace, of the tool's positioning error the axis
    error causes when the marker is servoed 0.2 m above each target (the tool ends along
    the true axis, the calibration assumes along its own). ``axis_offset_mm``: how far the
    estimated axis passes from the true one at the table, which costs servo iterations.
    """
    if not (np.all(np.isfinite(axis)) and np.all(np.isfinite(point))):
        return dict.fromkeys(METRICS, float("nan"))
    T = sim.T_cam_robot
    z_true, origin = T[:3, 2], T[:3, 3]
    axis = axis / np.linalg.norm(axis)
    axis = axis if axis @ z_true >= 0 else -axis
    targets = _workspace_targets(sim) @ T[:3, :3].T + T[:3, 3]
    markers = targets + MARKER_HEIGHT_ABOVE_TARGET * z_true
    # Where the calibration believes the tool ends: below the marker along its own axis.
    believed = markers - MARKER_HEIGHT_ABOVE_TARGET * axis
    # The true axis at the table meets the estimated axis's line closest at:
    offset = (origin - point) - ((origin - point) @ axis) * axis
    return {"axis_error_deg": angle_deg(axis, z_true),
            "position_error_mm": float(1000 * np.median(np.linalg.norm(believed - targets,
                                                                       axis=1))),
            "axis_offset_mm": float(1000 * np.linalg.norm(offset))}


def _summary(values: np.ndarray) -> dict:
    """Median and 95th percentile of ``values``, rounded; None each when empty."""
    if len(values) == 0:
        return {"median": None, "p95": None}
    return {"median": round(float(np.median(values)), 4),
            "p95": round(float(np.percentile(values, 95)), 4)}
