"""Experiments on the simulated rig that reproduce and extend the papers' measurements.

``calibration_experiment``: hand-eye calibration methods side by side on the
simulated VICRA with its realistic errors, the camera re-aimed between trials.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from calibration.cartesian import three_point
from calibration.scara import CalibrationError
from drivers.sim import SimRig, TargetMarker, load_rig
from pointgrasp.calibrate import (
    calibrate_least_squares,
    calibrate_two_step,
    capture_scara,
    measure_marker,
)
from pointgrasp.errors import ParameterError, PerceptionError
from pointgrasp.kinematics import scara_ik
from pointgrasp.marker import MarkerDetector

MARKER_HEIGHT_ABOVE_TARGET = 0.2     # m, as in paper 002's servoing experiments
OPENCV_HAND_EYE = {"opencv_tsai": cv2.CALIB_HAND_EYE_TSAI, "opencv_park": cv2.CALIB_HAND_EYE_PARK,
                   "opencv_horaud": cv2.CALIB_HAND_EYE_HORAUD,
                   "opencv_andreff": cv2.CALIB_HAND_EYE_ANDREFF,
                   "opencv_daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
OPENCV_ROBOT_WORLD = {"opencv_rw_shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
                      "opencv_rw_li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return math.degrees(math.acos(float(np.clip(a @ b, -1.0, 1.0))))


def three_point_scara(sim: SimRig, detector: MarkerDetector, step: float = 0.05) -> np.ndarray:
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
        markers.append(measure_marker(sim.camera, detector, rig.marker.id)[0])
    robot.move_joints({name: home[name] - robot.logical[name] for name in home})
    # At position 0 the tool's x is not the robot's: the marker sits on the wrist axis,
    # so its offset from the tool tip is vertical and turns with nothing.
    offset_tool = np.array([0.0, 0.0, rig.marker.height_above_tool_tip])
    return three_point(np.array(markers), tip0, offset_tool)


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
        t_gripper = rig.marker_position(q)
        R_base2gripper.append(R_gripper.T)
        t_base2gripper.append(-R_gripper.T @ t_gripper)
        R_target2cam.append(rotation)
        t_target2cam.append(position)
    results = {}
    for name, method in OPENCV_HAND_EYE.items():
        try:
            R, t = cv2.calibrateHandEye(R_base2gripper, t_base2gripper, R_target2cam,
                                        t_target2cam, method=method)
            T_robot_cam = np.eye(4)
            T_robot_cam[:3, :3], T_robot_cam[:3, 3] = R, t.ravel()
            results[name] = np.linalg.inv(T_robot_cam)
        except cv2.error:
            results[name] = np.full((4, 4), np.nan)
    R_cam2marker = [r.T for r in R_target2cam]
    t_cam2marker = [-r.T @ t for r, t in zip(R_target2cam, t_target2cam, strict=True)]
    for name, method in OPENCV_ROBOT_WORLD.items():
        try:
            R, t, _, _ = cv2.calibrateRobotWorldHandEye(R_cam2marker, t_cam2marker,
                                                        R_base2gripper, t_base2gripper,
                                                        method=method)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t.ravel()
            results[name] = T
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
    errors: dict[str, list[float]] = {}
    lost_captures = 0
    for _ in range(trials):
        sim = SimRig(rig, seed=int(rng.integers(2**31)), objects=0, targets=0)
        try:
            sim.set_camera_pose(rig.camera.pan + math.radians(rng.uniform(-4, 4)),
                                rig.camera.tilt + math.radians(rng.uniform(-4, 4)))
            detector = MarkerDetector(rig.marker.dictionary, rig.marker.size)
            poses: list = []
            try:
                capture = capture_scara(sim.robot, sim.camera, detector, rig.marker.id,
                                        poses=poses)
            except PerceptionError:
                lost_captures += 1            # the re-aimed camera lost the marker
                continue
            positions = [p for arc in capture.arcs for p in arc] + list(capture.track)
            failed = (np.full(3, np.nan), np.full(3, np.nan))
            axes = {}
            for name, method in (("two_step", calibrate_two_step),
                                 ("least_squares", calibrate_least_squares)):
                try:
                    result = method(capture)
                    axes[name] = (result.z_axis, result.point)
                except CalibrationError:
                    axes[name] = failed
            try:
                T = three_point_scara(sim, detector)
                axes["three_point"] = (T[:3, 2], T[:3, 3])
            except (CalibrationError, ParameterError, PerceptionError):
                axes["three_point"] = failed
            for name, T in opencv_baselines(sim, poses, positions).items():
                axes[name] = (T[:3, 2], T[:3, 3])     # the robot origin lies on the axis
            for name, (axis, point) in axes.items():
                for metric, value in _scores(sim, axis, point).items():
                    errors.setdefault(name, {}).setdefault(metric, []).append(value)
        finally:
            sim.close()
            if progress is not None:
                progress(1)
    methods = {}
    for name in ("two_step", "least_squares", "three_point", *OPENCV_HAND_EYE,
                 *OPENCV_ROBOT_WORLD):
        scores = {metric: np.array(values) for metric, values in errors.get(name, {}).items()}
        axis = scores.get("axis_error_deg", np.array([]))
        methods[name] = {metric: _summary(values[np.isfinite(values)])
                         for metric, values in scores.items()} or {
            "axis_error_deg": _summary(axis), "position_error_mm": _summary(axis),
            "axis_offset_mm": _summary(axis)}
        methods[name]["failed"] = int(np.count_nonzero(~np.isfinite(axis))) + lost_captures
    return {"rig": rig_name, "trials": trials, "seed": seed, "captures_lost": lost_captures,
            "marker_height_above_target_m": MARKER_HEIGHT_ABOVE_TARGET, "methods": methods}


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
    nan = {"axis_error_deg": float("nan"), "position_error_mm": float("nan"),
           "axis_offset_mm": float("nan")}
    if not (np.all(np.isfinite(axis)) and np.all(np.isfinite(point))):
        return nan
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
    return {"axis_error_deg": _angle_deg(axis, z_true),
            "position_error_mm": float(1000 * np.median(np.linalg.norm(believed - targets,
                                                                       axis=1))),
            "axis_offset_mm": float(1000 * np.linalg.norm(offset))}


def _summary(values: np.ndarray) -> dict:
    if len(values) == 0:
        return {"median": None, "p95": None}
    return {"median": round(float(np.median(values)), 4),
            "p95": round(float(np.percentile(values, 95)), 4)}


def _aside(sim: SimRig, target_xy: np.ndarray) -> dict[str, float]:
    """A shoulder move (rad) that swings the arm to the other side of the workspace from a
    target it may hide, keeping its marker in view (from the firmware's joint belief)."""
    q = sim.robot.logical
    target_azimuth = math.atan2(target_xy[1], target_xy[0])
    wanted = -math.copysign(math.radians(30), target_azimuth)
    wrist_azimuth = q["shoulder"] + 0.5 * q["elbow"]
    lo, hi = sim.rig.joint("shoulder").limits
    goal = float(np.clip(q["shoulder"] + wanted - wrist_azimuth, lo + 0.05, hi - 0.05))
    return {"shoulder": goal - q["shoulder"]}


def servo_experiment(trials: int = 75, seed: int = 0, calibrations: int = 5,
                     tolerance: float = 0.001, progress: Callable[[int], None] | None = None,
                     ) -> dict:
    """Paper 002's Table 1 on the simulated VICRA: calibrations x target markers.

    Each calibration is a new rig (realistic profile) with the camera re-aimed by up to
    4 degrees; after it, one target marker is laid at random spots of the workspace and
    the end-effector marker is servoed 0.2 m above it (as in the paper, the tool tip is
    not brought down). The error is the paper's: where the tool axis meets the table
    (the laser point), against the target's centre, from the simulator's truth.
    """
    from pointgrasp.servo import BacklashCompensator, ServoError, servo_scara

    rng = np.random.default_rng(seed)
    rig = load_rig("vicra")
    per_calibration = int(math.ceil(trials / calibrations))
    errors, iterations, failures = [], [], []
    done = 0
    for _ in range(calibrations):
        if done >= trials:
            break
        sim = SimRig(rig, seed=int(rng.integers(2**31)), objects=0,
                     targets=[TargetMarker(rig.marker.id + 1, (0.45, -0.2))])
        target_id = rig.marker.id + 1
        try:
            sim.set_camera_pose(rig.camera.pan + math.radians(rng.uniform(-4, 4)),
                                rig.camera.tilt + math.radians(rng.uniform(-4, 4)))
            detector = MarkerDetector(rig.marker.dictionary, rig.marker.size,
                                      sizes={target_id: sim.targets[0].size})
            sim.robot.move_joints({"shoulder": math.radians(-12)})   # the marker into view
            try:
                calibration = calibrate_least_squares(
                    capture_scara(sim.robot, sim.camera, detector, rig.marker.id))
            except (PerceptionError, CalibrationError) as exc:
                failures.append({"reason": f"calibration: {exc}"})
                continue
            sim.robot.move_joints({"shoulder": math.radians(-13)})   # the marker in mid-view
            compensator = BacklashCompensator({j.name: j.backlash for j in rig.joints})
            compensator.take_up(sim.robot, {"shoulder": math.radians(2),
                                            "elbow": math.radians(2), "z": 0.005})
            for _ in range(per_calibration):
                if done >= trials:
                    break
                done += 1
                radius = rng.uniform(rig.workspace_radius[0] + 0.03, rig.workspace_radius[1])
                angle = rng.uniform(*rig.workspace_angle)
                xy = np.array([radius * math.cos(angle), radius * math.sin(angle)])
                sim.place_target(target_id, tuple(xy))
                seen = detector.measure(sim.camera.read()).markers.get(target_id)
                if seen is None:                      # the arm hides it: swing aside, look
                    sim.robot.move_joints(compensator.compensate(_aside(sim, xy)))
                    seen = detector.measure(sim.camera.read()).markers.get(target_id)
                if seen is None:
                    failures.append({"reason": "target marker not seen"})
                    continue
                target = seen.position + MARKER_HEIGHT_ABOVE_TARGET * calibration.z_axis
                try:
                    result = servo_scara(sim.robot, sim.camera, detector, rig, calibration,
                                         target, tolerance=tolerance, compensator=compensator,
                                         elbow_sign=math.copysign(1.0,
                                                                  sim.robot.logical["elbow"]))
                except (ServoError, PerceptionError) as exc:
                    failures.append({"reason": str(exc)})
                    if sim.arm.halted:
                        break                          # the robot was stopped
                    continue
                T = sim.T_cam_robot
                laser = T[:3, :3] @ sim.tool_axis_on_table() + T[:3, 3]
                truth = next(m["center"] for m in sim.truth()["markers"]
                             if m["id"] == target_id)
                errors.append(1000 * float(np.linalg.norm(laser - np.asarray(truth))))
                iterations.append(result.iterations)
                if progress is not None:
                    progress(1)
        finally:
            sim.close()
    errors_array = np.array(errors)
    return {"trials": len(errors), "calibrations": calibrations, "seed": seed,
            "tolerance_mm": 1000 * tolerance,
            "marker_height_above_target_m": MARKER_HEIGHT_ABOVE_TARGET,
            "mean_error_mm": round(float(errors_array.mean()), 3) if errors else None,
            "max_error_mm": round(float(errors_array.max()), 3) if errors else None,
            "fraction_under_5mm": round(float(np.mean(errors_array < 5.0)), 4) if errors
            else None,
            "median_iterations": float(np.median(iterations)) if iterations else None,
            "errors_mm": [round(e, 3) for e in errors], "failures": failures,
            "paper": {"mean_error_mm": 3.65, "fraction_under_5mm": 0.8767}}


def plot_cumulative(errors_mm: list[float], path, title: str) -> None:
    """Normalised cumulative histogram of errors (paper 002, Figure 9) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = np.sort(np.asarray(errors_mm))
    figure, axes = plt.subplots(figsize=(6, 4))
    axes.step(values, 100 * np.arange(1, len(values) + 1) / len(values), where="post")
    axes.axvline(5.0, color="grey", linestyle="--", linewidth=1)
    axes.set_xlabel("distance error (mm)")
    axes.set_ylabel("experiments with a smaller error (%)")
    axes.set_title(title)
    axes.set_ylim(0, 101)
    axes.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
