"""Experiments on the simulated rig that reproduce and extend the papers' measurements.

``calibration_experiment``: hand-eye calibration methods side by side on the
simulated VICRA with its realistic errors, the camera re-aimed between trials.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from calibration.cartesian import three_point
from calibration.scara import CalibrationError
from drivers.errors import OutOfReachError
from drivers.rigs.kinematics import scara_ik
from drivers.sim import SimRig, TargetMarker, load_rig
from pointgrasp.errors import ParameterError, PerceptionError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.tasks.calibrate import (
    BendCorrectedCamera,
    calibrate_least_squares,
    calibrate_two_step,
    capture_scara,
    measure_depth_bend,
    measure_marker,
    rezero_height,
)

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
                camera = BendCorrectedCamera(sim.camera, measure_depth_bend(sim.camera).k)
                capture = capture_scara(sim.robot, camera, detector, rig.marker.id,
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
                T = three_point_scara(sim, detector, camera=camera)
                axes["three_point"] = (T[:3, 2], T[:3, 3])
            except (CalibrationError, OutOfReachError, ParameterError, PerceptionError):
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


def _target_position(camera, detector: MarkerDetector, target_id: int, frames: int = 4):
    """The target marker's mean centre over ``frames`` frames (camera frame, m), or None."""
    try:
        return measure_marker(camera, detector, target_id, frames)[0]
    except PerceptionError:
        return None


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
    from pointgrasp.control.backlash import BacklashCompensator
    from pointgrasp.control.scara import servo_scara
    from pointgrasp.control.servo import ServoError, ServoParams
    from pointgrasp.tasks.run import fold_away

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
                camera = BendCorrectedCamera(sim.camera, measure_depth_bend(sim.camera).k)
                calibration = calibrate_least_squares(
                    capture_scara(sim.robot, camera, detector, rig.marker.id))
                sim.robot.move_joints({"shoulder": math.radians(-13)})   # marker in mid-view
                rezero_height(sim.robot, camera, detector, rig)
            except (PerceptionError, CalibrationError) as exc:
                failures.append({"reason": f"calibration: {exc}"})
                continue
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
                seen = _target_position(camera, detector, target_id)
                if seen is None:                      # the arm hides it: fold it away, look
                    fold = fold_away(rig, sim.robot.logical)
                    compensator.move(sim.robot, fold)
                    seen = _target_position(camera, detector, target_id)
                    compensator.move(sim.robot, {k: -v for k, v in fold.items()})
                if seen is None:
                    failures.append({"reason": "target marker not seen"})
                    continue
                target = seen + MARKER_HEIGHT_ABOVE_TARGET * calibration.z_axis
                try:
                    result = servo_scara(sim.robot, camera, detector, rig, calibration,
                                         target, params=ServoParams(tolerance=tolerance),
                                         compensator=compensator,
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


def grasp_experiment(trials: int = 60, seed: int = 0, per_set: int = 5,
                     folder=None, progress: Callable[[int], None] | None = None) -> dict:
    """Paper 002's grasping experiment (section 5.3, Table 2) on the simulated VICRA.

    ``trials / per_set`` sets, each a new rig (realistic profile, the camera re-aimed by
    up to 4 degrees) with ``per_set`` random boxes and cylinders and one target marker:
    a calibration, then a grasp run that picks each object and places it on the marker.
    After each placement the object is taken away (as the experimenter would), so the
    marker is free for the next. A trial succeeds when the simulator's truth has the
    object standing upright on the table within 20 mm of the marker's centre.
    """
    from pointgrasp.tasks.rigs import OpenRig
    from pointgrasp.tasks.run import GraspRun

    rng = np.random.default_rng(seed)
    rig = load_rig("vicra")
    sets = int(math.ceil(trials / per_set))
    done, successes, failures, picks = 0, 0, [], []
    scratch = None if folder is not None else tempfile.TemporaryDirectory(prefix="grasp-")
    root = Path(folder) if folder is not None else Path(scratch.name)
    for set_index in range(sets):
        count = min(per_set, trials - done)
        sim = SimRig(rig, seed=int(rng.integers(2**31)), objects=count, targets=1)
        try:
            sim.set_camera_pose(rig.camera.pan + math.radians(rng.uniform(-4, 4)),
                                rig.camera.tilt + math.radians(rng.uniform(-4, 4)))
            start = [c.copy() for c, _ in sim.object_poses_robot()]
            target_xy = np.array(sim.targets[0].xy)
            outcome: dict[int, str] = {}

            def evaluate(pick, sim=sim, start=start, target_xy=target_xy, outcome=outcome):
                now = sim.object_poses_robot()
                moved = [-1.0 if i in outcome else float(np.linalg.norm(c[:2] - s[:2]))
                         for i, ((c, _), s) in enumerate(zip(now, start, strict=True))]
                k = int(np.argmax(moved))
                center, rotation = now[k]
                off = 1000 * float(np.linalg.norm(center[:2] - target_xy))
                upright = rotation[2, 2] > math.cos(math.radians(10))
                outcome[k] = ("ok" if off <= 20 and upright else
                              f"placed {off:.0f} mm from the target" if upright else
                              "fell over when placed")
                sim.remove_object(k)
                return True

            with GraspRun(OpenRig(rig, sim.robot, sim.camera, sim),
                          root / f"set{set_index:02d}", seed=set_index) as run:
                try:
                    run.calibrate()
                    run.run(after_place=evaluate)
                except (PerceptionError, CalibrationError) as exc:
                    run.stopped = str(exc)
            reasons = {p.object: p.reason for p in run.picks if p.reason}
            for k in range(len(sim.objects)):
                result = outcome.get(k)
                if result == "ok":
                    successes += 1
                    continue
                if result is None:
                    # Which pick (if any) tried it: the one nearest its start in the camera.
                    result = _unpicked_reason(sim, run, start[k], reasons)
                failures.append({"reason": result, "set": set_index,
                                 "object": sim.objects[k].shape,
                                 "size_mm": [round(1000 * v, 1) for v in sim.objects[k].size]})
            picks.extend(p.to_dict() for p in run.picks)
            done += len(sim.objects)
        finally:
            sim.close()
            if progress is not None:
                progress(count)
    errors = [p["final_error_mm"] for p in picks if p["final_error_mm"] is not None]
    if scratch is not None:
        scratch.cleanup()
    return {"trials": done, "successes": successes,
            "success_rate": round(successes / done, 4) if done else None,
            "failures": failures, "sets": sets, "seed": seed,
            "servo_final_error_mm_mean": round(float(np.mean(errors)), 3) if errors else None,
            "folder": str(root) if scratch is None else None,
            "paper": {"trials": 56, "successes": 53, "success_rate": 0.9464}}


def _unpicked_reason(sim: SimRig, run, start_robot: np.ndarray, reasons: dict) -> str:
    """Why an object that did not reach the target failed: its pick's reason, else that
    perception never offered it."""
    T = sim.T_cam_robot
    start_cam = T[:3, :3] @ start_robot + T[:3, 3]
    for pick in run.picks:
        if np.linalg.norm(np.array(pick.center) - start_cam) < 0.04:
            if pick.reason:
                return pick.reason
            return "not lifted" if not pick.grasped else "lost on the way"
    return run.stopped or "not detected by perception"


def plot_outcomes(report: dict, path) -> None:
    """The grasp experiment's outcomes as a bar chart PNG: successes and each failure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = {"placed on the target": report["successes"]}
    for failure in report["failures"]:
        reason = failure["reason"].split(":")[0][:40]
        counts[reason] = counts.get(reason, 0) + 1
    figure, axes = plt.subplots(figsize=(7, 0.5 + 0.45 * len(counts)))
    axes.barh(list(counts)[::-1], list(counts.values())[::-1], color="tab:blue")
    axes.set_xlabel("grasps")
    axes.set_title(f"{report['trials']} grasps: {100 * (report['success_rate'] or 0):.1f} % "
                   f"placed (paper 002: 94.64 %)")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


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


# --- Dobot: paper 001's Tables I-III --------------------------------------------------------

TOOL_HEIGHT_ABOVE_TABLE = 0.02     # m: the tool tip (the paper's laser pointer) over the table
TARGET_DRAWS = 5                   # spots tried per servo target until the camera sees it
PAPER_001 = {
    "table_I_vision": {
        "before": {"dx_max_mm": 5.94, "dy_max_mm": 14.61, "max_mm": 8.93, "sigma_x_mm": 1.80,
                   "sigma_y_mm": 4.17, "sigma_d_mm": 2.61},
        "after": {"dx_max_mm": 4.87, "dy_max_mm": 2.30, "max_mm": 4.64, "sigma_x_mm": 1.74,
                  "sigma_y_mm": 0.93, "sigma_d_mm": 1.76}},
    "table_II_robot": {
        "before": {"dx_max_mm": 7.00, "dy_max_mm": 2.00, "max_mm": 7.23, "sigma_x_mm": 1.95,
                   "sigma_y_mm": 0.61, "sigma_d_mm": 1.95},
        "after": {"dx_max_mm": 1.86, "dy_max_mm": 1.25, "max_mm": 1.75, "sigma_x_mm": 0.77,
                  "sigma_y_mm": 0.44, "sigma_d_mm": 0.78}},
    "table_III_servo": {"trials": 30, "max_error_mm": 6.0, "sigma_error_mm": 1.42,
                        "threshold_mm": 3.0},
    "grid_points": 100, "calibration": "three_point",
    "note": "Table I/II 'after' columns were fitted and evaluated on the same 100 points; "
            "the paper gives no means",
}


def dobot_grid(rig, n: int, height: float = TOOL_HEIGHT_ABOVE_TABLE
               ) -> tuple[np.ndarray, np.ndarray]:
    """An ``n`` x ``n`` square grid of tool positions in the Dobot's workspace.

    The square is centred at the workspace's middle radius on the robot's x axis and is
    the largest that fits the annulus ``workspace_radius`` (less 5 mm) and its angle.

    Returns
    -------
    points : ndarray, shape (n * n, 3)
        Tool tips (robot frame, m) at ``height`` above the table's nominal plane, in
        serpentine order (row by row, every other row reversed) to keep moves short.
    cells : ndarray, shape (n * n, 2)
        Each point's (row, column) in the grid.
    """
    if n < 2:
        raise ParameterError(f"the grid needs at least 2 x 2 points, got {n}")
    r_min, r_max = rig.workspace_radius
    c = 0.5 * (r_min + r_max)
    r_max -= 0.005
    half = (-2 * c + math.sqrt(4 * c * c - 8 * (c * c - r_max * r_max))) / 4
    half = min(half, c - r_min - 0.005, (c - half) * math.tan(max(map(abs,
                                                                   rig.workspace_angle))))
    xs, ys = np.linspace(c - half, c + half, n), np.linspace(-half, half, n)
    points, cells = [], []
    for i, x in enumerate(xs):
        for j in (range(n) if i % 2 == 0 else reversed(range(n))):
            points.append((x, ys[j], height))
            cells.append((i, j))
    return np.array(points), np.array(cells)


def _table_stats(estimate: np.ndarray, truth: np.ndarray) -> dict:
    """Paper 001's statistics of ``estimate - truth`` (N, 3, m) in mm: largest absolute
    differences in x, y (and z), the largest planar distance ``max_mm`` (the paper's
    Delta d_max), standard deviations of x, y and the distance, and their means."""
    if len(estimate) == 0:
        return {"points": 0}
    diff = 1000 * (np.asarray(estimate) - np.asarray(truth))
    d = np.linalg.norm(diff[:, :2], axis=1)

    def r(v):
        return round(float(v), 3)

    return {"points": len(diff), "mean_mm": r(d.mean()), "max_mm": r(d.max()),
            "dx_max_mm": r(np.abs(diff[:, 0]).max()), "dy_max_mm": r(np.abs(diff[:, 1]).max()),
            "dz_max_mm": r(np.abs(diff[:, 2]).max()), "sigma_x_mm": r(diff[:, 0].std()),
            "sigma_y_mm": r(diff[:, 1].std()), "sigma_d_mm": r(d.std()),
            "mean_x_mm": r(diff[:, 0].mean()), "mean_y_mm": r(diff[:, 1].mean()),
            "mean_z_mm": r(diff[:, 2].mean())}


def _corrected_tables(estimate: np.ndarray, truth: np.ndarray, fit: np.ndarray) -> dict:
    """Tables before and after eq 8's per-axis (x, y) correction: fitted on the ``fit``
    rows and scored on the others (held out), and as the paper did (fitted and scored on
    all rows)."""
    from calibration.correction import fit_axis_linear

    held = ~fit
    out = {"before": _table_stats(estimate, truth),
           "before_held_out": _table_stats(estimate[held], truth[held])}
    try:
        split = fit_axis_linear(estimate[fit, :2], truth[fit, :2])
        every = fit_axis_linear(estimate[:, :2], truth[:, :2])
    except CalibrationError as exc:
        out["correction_failed"] = str(exc)
        return out
    corrected = estimate.copy()
    corrected[:, :2] = split.apply(estimate[:, :2])
    out["after"] = _table_stats(corrected[held], truth[held])
    corrected[:, :2] = every.apply(estimate[:, :2])
    out["after_in_sample"] = _table_stats(corrected, truth)
    out["correction"] = every.to_dict()
    return out


def _rigid_error(T: np.ndarray, T_true: np.ndarray) -> dict:
    R = T[:3, :3].T @ T_true[:3, :3]
    angle = math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
    return {"rotation_error_deg": round(angle, 3),
            "z_axis_error_deg": round(_angle_deg(T[:3, 2], T_true[:3, 2]), 3),
            "translation_error_mm": round(1000 * float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])),
                                          3)}


def _park(sim: SimRig, target_xy: np.ndarray) -> None:
    """Swing the Dobot to the far side of the workspace from a target it may hide
    (by IK from the firmware's joint belief)."""
    from drivers.rigs.kinematics import dobot_ik

    rig, robot = sim.rig, sim.robot
    side = -math.copysign(1.0, math.atan2(target_xy[1], target_xy[0]) or 1.0)
    angle = side * 0.8 * max(map(abs, rig.workspace_angle))
    radius = rig.workspace_radius[0] + 0.02
    tool = np.array([radius * math.cos(angle), radius * math.sin(angle), 0.08])
    q = dobot_ik(rig, tool, guess=robot.logical)
    robot.move_joints({name: q[name] - robot.logical[name] for name in q})


def _dobot_sim(rig, seed: int, pan: float, tilt: float, target_id: int) -> SimRig:
    """The simulated Dobot (realistic profile) with one target marker, camera re-aimed."""
    sim = SimRig(rig, seed=seed, objects=0, targets=[TargetMarker(target_id, (0.23, -0.25))])
    sim.set_camera_pose(rig.camera.pan + pan, rig.camera.tilt + tilt)
    return sim


def _dobot_calibrate(sim: SimRig, detector: MarkerDetector):
    """Least-squares calibration (with a depth scale) over :func:`capture_cartesian`'s
    points; returns the fit, the capture and ``T_cam_robot`` with the scale folded in."""
    from calibration.cartesian import fit_least_squares
    from pointgrasp.tasks.calibrate import capture_cartesian

    rig = sim.rig
    capture = capture_cartesian(sim.robot, sim.camera, detector, rig)
    fit = fit_least_squares(capture.markers, capture.tool_robot, capture.yaw,
                            np.array([0.0, 0.0, rig.marker.height_above_tool_tip]),
                            fit_depth_scale=True)
    return fit, capture, np.diag([fit.depth_scale] * 3 + [1.0]) @ fit.T_cam_robot


def _dobot_target(sim: SimRig, detector: MarkerDetector, target_id: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None, int]:
    """Lay the target marker at a random spot of the workspace, the arm swung aside, and
    measure it; as a person lays markers, it is moved until the camera sees it (up to
    ``TARGET_DRAWS`` spots). Returns its spot (robot frame, m), its measured centre
    (camera frame, m; None when never seen) and the spots tried in vain."""
    rig = sim.rig
    unseen = 0
    for attempt in range(TARGET_DRAWS):
        radius = rng.uniform(rig.workspace_radius[0] + 0.01, rig.workspace_radius[1] - 0.01)
        angle = rng.uniform(*rig.workspace_angle)
        xy = np.array([radius * math.cos(angle), radius * math.sin(angle)])
        sim.place_target(target_id, tuple(xy), yaw=float(rng.uniform(0, 2 * math.pi)))
        if attempt == 0:
            _park(sim, xy)
        try:
            return xy, measure_marker(sim.camera, detector, target_id)[0], unseen
        except PerceptionError:
            unseen += 1
    return xy, None, unseen


def _dobot_tables(sim: SimRig, detector: MarkerDetector, T_ls: np.ndarray,
                  T_3p: np.ndarray | None, grid: int, failures: list[dict],
                  progress: Callable[[int], None] | None):
    """Tables I and II on the grid (see :func:`dobot_experiment`); returns the report and
    eq 8's correction of the vision positions fitted on every grid point (None if none)."""
    from calibration.correction import fit_axis_linear
    from drivers.rigs.kinematics import dobot_ik
    from pointgrasp.control.dobot import vision_tool_position

    rig, robot = sim.rig, sim.robot
    points, cells = dobot_grid(rig, grid)
    markers, given, truth, kept = [], [], [], []
    for point, cell in zip(points, cells, strict=True):
        try:
            q = dobot_ik(rig, point, guess=robot.logical)
            robot.move_joints({n: q[n] - robot.logical[n] for n in q})
            markers.append(measure_marker(sim.camera, detector, rig.marker.id)[0])
            given.append(rig.tool_tip(robot.logical))      # the position given to the robot
            truth.append(sim.tool_tip_robot())
            kept.append(cell)
        except PerceptionError:
            failures.append({"stage": "grid", "point_m": point.round(4).tolist(),
                             "reason": f"marker {rig.marker.id} not seen at this point"})
        except ParameterError as exc:
            failures.append({"stage": "grid", "point_m": point.round(4).tolist(),
                             "reason": str(exc)})
        if progress is not None:
            progress(1)
    markers, given, truth = np.array(markers), np.array(given), np.array(truth)
    fit_rows = np.array([(i + j) % 2 == 0 for i, j in kept], bool)
    report: dict = {"size": grid, "points": len(truth), "fit_points": int(fit_rows.sum()),
                    "held_out_points": int((~fit_rows).sum()),
                    "split": "checkerboard: fitted on (row + column) even, scored on odd"}
    if len(truth) < 6:
        failures.append({"stage": "grid", "reason": f"only {len(truth)} points measured: "
                                                    f"no tables"})
        return report, None
    vision = np.array([vision_tool_position(m, T_ls, rig) for m in markers])
    report.update(_corrected_tables(vision, truth, fit_rows))
    report["robot"] = _corrected_tables(given, truth, fit_rows)
    if T_3p is not None:
        vision_3p = np.array([vision_tool_position(m, T_3p, rig) for m in markers])
        report["three_point"] = _corrected_tables(vision_3p, truth, fit_rows)
    try:
        return report, fit_axis_linear(vision[:, :2], truth[:, :2])
    except CalibrationError:
        return report, None


def dobot_experiment(seed: int = 0, grid: int = 10, servo_targets: int = 30,
                     tolerance: float = 0.001, progress: Callable[[int], None] | None = None,
                     ) -> dict:
    """Paper 001's experiments (Tables I-III) on the simulated Dobot (realistic profile).

    One rig (seeded), the camera re-aimed by up to 3 degrees in pan and tilt:

    1. Calibration by least squares over :func:`capture_cartesian`'s 18 points (with a
       depth scale), and paper 001's 3-point method on the same capture's first three.
    2. Tables I and II: the tool goes by IK (from the firmware's joint belief) to a
       ``grid`` x ``grid`` square of positions 20 mm above the table. At each, the
       position vision gives (the marker through the calibration, less its offset) and
       the position given to the robot are compared with the true tool tip, in the
       paper's statistics (x, y and planar distance). Eq 8's per-axis correction is
       fitted on half the points (a checkerboard) and scored on the other half
       (``after``); ``after_in_sample`` is the paper's way (fitted and scored on all).
    3. Table III: a target marker is laid at ``servo_targets`` random spots of the
       workspace; the arm swings aside, the camera measures the target, and
       :func:`servo_dobot` (the least-squares calibration, the correction fitted on the
       whole grid) brings the marker above it, the tool tip 20 mm over the target. The
       error is the paper's: where the tool axis meets the table (the laser point)
       against the target's centre, from the simulator's truth. When a servo run stops
       the robot (the marker lost), the rig is restarted (power-cycled: the same rig,
       recalibrated) and the remaining targets go on; ``restarts`` counts these.

    ``progress(1)`` is called after each grid point and each servo target
    (``grid ** 2 + servo_targets`` calls unless the calibration fails). Returns a
    JSON-able dict: ``calibration``, ``grid`` (Table I; Table II under ``robot``; the
    3-point calibration's Table I under ``three_point``), ``servo`` (Table III),
    ``failures`` (stage, reason) and ``paper`` (paper 001's figures, same keys).
    """
    import time

    from drivers.rigs.spec import TARGET_MARKER_SIZE

    started = time.perf_counter()
    rng = np.random.default_rng(seed)
    rig = load_rig("dobot")
    target_id = rig.marker.id + 1
    failures: list[dict] = []
    sim_seed = int(rng.integers(2**31))
    pan, tilt = (math.radians(v) for v in rng.uniform(-3, 3, 2))
    report: dict = {"rig": "dobot", "seed": seed, "profile": "realistic",
                    "camera_reaimed_deg": [round(math.degrees(pan), 3),
                                           round(math.degrees(tilt), 3)],
                    "tool_height_above_table_m": TOOL_HEIGHT_ABOVE_TABLE}
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size,
                              sizes={target_id: TARGET_MARKER_SIZE})
    sim = _dobot_sim(rig, sim_seed, pan, tilt, target_id)
    try:
        T_true = sim.T_cam_robot
        try:
            fit, capture, T_ls = _dobot_calibrate(sim, detector)
        except (PerceptionError, CalibrationError) as exc:
            failures.append({"stage": "calibration", "reason": str(exc)})
            fit = None
        if fit is not None:
            report["calibration"] = {"least_squares": {
                "points": len(capture.markers), "residual_rms_mm": round(1000 * fit.rms, 3),
                "depth_scale": round(fit.depth_scale, 5),
                **_rigid_error(fit.T_cam_robot, T_true)}}
            offset = np.array([0.0, 0.0, rig.marker.height_above_tool_tip])
            try:
                T_3p = three_point(capture.markers[:3], capture.tool_robot[0], offset)
                report["calibration"]["three_point"] = {"points": 3,
                                                        **_rigid_error(T_3p, T_true)}
            except CalibrationError as exc:
                T_3p = None
                failures.append({"stage": "three_point calibration", "reason": str(exc)})
            report["grid"], correction = _dobot_tables(sim, detector, T_ls, T_3p, grid,
                                                       failures, progress)
            report["servo"], sim = _dobot_servo(sim, detector, T_ls, correction,
                                                servo_targets, tolerance, rng, failures,
                                                progress)
            report["lost_steps_last_session"] = sim.lost_steps()
    finally:
        sim.close()
    report["failures"] = failures
    report["paper"] = PAPER_001
    report["run_time_s"] = round(time.perf_counter() - started, 1)
    return report


def _dobot_servo(sim: SimRig, detector: MarkerDetector, T_ls: np.ndarray, correction,
                 targets: int, tolerance: float, rng: np.random.Generator,
                 failures: list[dict], progress: Callable[[int], None] | None):
    """Table III (see :func:`dobot_experiment`); returns the report and the rig in use
    (a new one after a restart; the caller closes it)."""
    from pointgrasp.control.dobot import servo_dobot
    from pointgrasp.control.servo import ServoError, ServoParams

    rig = sim.rig
    target_id = sim.targets[0].id
    offset = np.array([0.0, 0.0, rig.marker.height_above_tool_tip + TOOL_HEIGHT_ABOVE_TABLE])
    T_true = sim.T_cam_robot
    errors, iterations, unseen, restarts = [], [], 0, 0
    for _ in range(targets):
        xy = None
        try:
            if sim.arm.halted:                    # power-cycle: the same rig, recalibrated
                sim.close()
                sim = _dobot_sim(rig, sim.seed, sim.camera_pan - rig.camera.pan,
                                 sim.camera_tilt - rig.camera.tilt, target_id)
                restarts += 1
                T_ls = _dobot_calibrate(sim, detector)[2]
                correction = None       # it was fitted through the old calibration
            xy, seen, tried = _dobot_target(sim, detector, target_id, rng)
            unseen += tried
            if seen is None:
                failures.append({"stage": "servo", "target_xy_m": xy.round(4).tolist(),
                                 "reason": f"target marker not seen at {TARGET_DRAWS} spots"})
                continue
            # The wanted marker centre: above the target along the calibrated z.
            wanted = seen + T_ls[:3, :3] @ offset
            result = servo_dobot(sim.robot, sim.camera, detector, rig, T_ls, wanted,
                                 correction=correction,
                                 params=ServoParams(tolerance=tolerance))
            if not result.converged:
                failures.append({"stage": "servo", "target_xy_m": xy.round(4).tolist(),
                                 "reason": result.reason})
            laser = T_true[:3, :3] @ sim.tool_axis_on_table() + T_true[:3, 3]
            centre = next(m["center"] for m in sim.truth()["markers"] if m["id"] == target_id)
            errors.append(1000 * float(np.linalg.norm(laser - np.asarray(centre))))
            iterations.append(result.iterations)
        except (ServoError, PerceptionError, CalibrationError, ParameterError) as exc:
            failures.append({"stage": "servo", "target_xy_m": None if xy is None
                             else xy.round(4).tolist(), "reason": str(exc)})
        finally:
            if progress is not None:
                progress(1)
    e = np.array(errors)
    report = {
        "trials": len(errors), "tolerance_mm": 1000 * tolerance,
        "correction_used": correction is not None, "restarts": restarts,
        "target_spots_unseen": unseen,
        "mean_error_mm": round(float(e.mean()), 3) if errors else None,
        "max_error_mm": round(float(e.max()), 3) if errors else None,
        "sigma_error_mm": round(float(e.std()), 3) if errors else None,
        "fraction_under_5mm": round(float(np.mean(e < 5.0)), 4) if errors else None,
        "median_iterations": float(np.median(iterations)) if iterations else None,
        "iterations": iterations, "errors_mm": [round(v, 3) for v in errors]}
    return report, sim
