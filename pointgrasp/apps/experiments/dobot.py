"""Paper 001's experiments (Tables I-III) on the simulated Dobot (:func:`dobot_experiment`):
calibration, the positioning tables on a grid and servoing to target markers."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from calibration.cartesian import CartesianFit, fit_least_squares, three_point
from calibration.correction import AxisLinear, fit_axis_linear
from calibration.scara import CalibrationError
from drivers.errors import OutOfReachError
from drivers.rigs import TARGET_MARKER_SIZE
from drivers.rigs.kinematics import dobot_ik, tool_tip
from drivers.sim import SimRig, TargetMarker, load_rig
from pointgrasp.apps.experiments.common import (
    ServoRecord,
    angle_deg,
    laser_error_mm,
    random_spot,
)
from pointgrasp.control.dobot import servo_dobot, vision_tool_position
from pointgrasp.control.servo import ServoError, ServoParams
from pointgrasp.errors import ParameterError, PerceptionError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.tasks.calibrate import CartesianCapture, capture_cartesian, measure_marker
from pointgrasp.tasks.rigs import on_firmware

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
    """How a calibration's ``T_cam_robot`` (4, 4) errs against the truth: the angle of the
    rotation between them, the angle between their z axes (degrees) and the distance
    between their translations (mm)."""
    R = T[:3, :3].T @ T_true[:3, :3]
    angle = math.degrees(math.acos(float(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))
    return {"rotation_error_deg": round(angle, 3),
            "z_axis_error_deg": round(angle_deg(T[:3, 2], T_true[:3, 2]), 3),
            "translation_error_mm": round(1000 * float(np.linalg.norm(T[:3, 3] - T_true[:3, 3])),
                                          3)}


def _park(sim: SimRig, target_xy: np.ndarray) -> None:
    """Swing the Dobot to the far side of the workspace from a target it may hide
    (by IK from the firmware's joint belief)."""
    rig, robot = sim.rig, sim.robot
    side = -math.copysign(1.0, math.atan2(target_xy[1], target_xy[0]) or 1.0)
    angle = side * 0.8 * max(map(abs, rig.workspace_angle))
    radius = rig.workspace_radius[0] + 0.02
    tool = np.array([radius * math.cos(angle), radius * math.sin(angle), 0.08])
    q = dobot_ik(rig, tool, guess=robot.logical)
    robot.move_joints({name: q[name] - robot.logical[name] for name in q})


class _OnFirmware:
    """A simulated rig whose robot is the real driver on real firmware, whose outputs move
    the arm (:func:`~pointgrasp.tasks.rigs.on_firmware`); the rest is the simulator's."""

    def __init__(self, sim: SimRig, firmware: str):
        self._sim = sim
        self._opened = on_firmware(sim, firmware)
        self.robot, self.camera = self._opened.robot, self._opened.camera
        self.firmware = firmware

    def __getattr__(self, name: str):
        return getattr(self._sim, name)

    def close(self) -> None:
        self._opened.close()


def _dobot_sim(rig, seed: int, pan: float, tilt: float, target_id: int,
               firmware: str | None = None) -> SimRig:
    """The simulated Dobot (realistic profile) with one target marker, camera re-aimed;
    on ``firmware`` (``"open-dobot"``) the driver runs on it."""
    sim = SimRig(rig, seed=seed, objects=0, targets=[TargetMarker(target_id, (0.23, -0.25))])
    sim.set_camera_pose(rig.camera.pan + pan, rig.camera.tilt + tilt)
    if firmware is None:
        return sim
    try:
        return _OnFirmware(sim, firmware)
    except BaseException:
        sim.close()
        raise


def _dobot_calibrate(sim: SimRig, detector: MarkerDetector
                     ) -> tuple[CartesianFit, CartesianCapture, np.ndarray]:
    """Least-squares calibration (with a depth scale) over :func:`capture_cartesian`'s
    points; returns the fit, the capture and ``T_cam_robot`` with the scale folded in."""
    rig = sim.rig
    capture = capture_cartesian(sim.robot, sim.camera, detector, rig)
    fit = fit_least_squares(capture.markers, capture.tool_robot, capture.yaw,
                            np.array([0.0, 0.0, rig.marker.height_above_tool_tip]),
                            fit_depth_scale=True)
    return fit, capture, np.diag([fit.depth_scale] * 3 + [1.0]) @ fit.T_cam_robot


def _dobot_calibrations(sim: SimRig, detector: MarkerDetector, failures: list[dict]
                        ) -> tuple[dict, np.ndarray, np.ndarray | None] | None:
    """Step 1 (see :func:`dobot_experiment`): the least-squares calibration and the 3-point
    one on its capture's first three points. Returns their report against the truth and
    their ``T_cam_robot`` (the 3-point one None when it fails); None when the least-squares
    calibration fails (the failures recorded)."""
    rig = sim.rig
    T_true = sim.T_cam_robot
    try:
        fit, capture, T_ls = _dobot_calibrate(sim, detector)
    except (PerceptionError, CalibrationError) as exc:
        failures.append({"stage": "calibration", "reason": str(exc)})
        return None
    report = {"least_squares": {
        "points": len(capture.markers), "residual_rms_mm": round(1000 * fit.rms, 3),
        "depth_scale": round(fit.depth_scale, 5), **_rigid_error(fit.T_cam_robot, T_true)}}
    offset = np.array([0.0, 0.0, rig.marker.height_above_tool_tip])
    try:
        T_3p = three_point(capture.markers[:3], capture.tool_robot[0], offset)
        report["three_point"] = {"points": 3, **_rigid_error(T_3p, T_true)}
    except CalibrationError as exc:
        T_3p = None
        failures.append({"stage": "three_point calibration", "reason": str(exc)})
    return report, T_ls, T_3p


def _dobot_target(sim: SimRig, detector: MarkerDetector, target_id: int,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None, int]:
    """Lay the target marker at a random spot of the workspace, the arm swung aside, and
    measure it; as a person lays markers, it is moved until the camera sees it (up to
    ``TARGET_DRAWS`` spots). Returns its spot (robot frame, m), its measured centre
    (camera frame, m; None when never seen) and the spots tried in vain."""
    unseen = 0
    for attempt in range(TARGET_DRAWS):
        xy = random_spot(sim.rig, rng, 0.01, 0.01)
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
                  progress: Callable[[int], None] | None) -> tuple[dict, AxisLinear | None]:
    """Tables I and II on the grid (see :func:`dobot_experiment`); returns the report and
    eq 8's correction of the vision positions fitted on every grid point (None if none)."""
    rig, robot = sim.rig, sim.robot
    points, cells = dobot_grid(rig, grid)
    markers, given, truth, kept = [], [], [], []
    for point, cell in zip(points, cells, strict=True):
        try:
            q = dobot_ik(rig, point, guess=robot.logical)
            robot.move_joints({n: q[n] - robot.logical[n] for n in q})
            markers.append(measure_marker(sim.camera, detector, rig.marker.id)[0])
            given.append(tool_tip(rig, robot.logical))      # the position given to the robot
            truth.append(sim.tool_tip_robot())
            kept.append(cell)
        except PerceptionError:
            failures.append({"stage": "grid", "point_m": point.round(4).tolist(),
                             "reason": f"marker {rig.marker.id} not seen at this point"})
        except (ParameterError, OutOfReachError) as exc:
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


@dataclass
class _Session:
    """The simulated Dobot in use and what was fitted on it, replaced together when a
    servo run stops the robot."""

    sim: SimRig
    T_cam_robot: np.ndarray | None = None    # least squares, the depth scale folded in
    correction: AxisLinear | None = None     # eq 8's, fitted through that calibration
    restarts: int = 0

    def restart(self, detector: MarkerDetector) -> None:
        """Power-cycle: the same rig (seed, camera pose), recalibrated. The correction,
        fitted through the old calibration, is dropped; if the recalibration fails, the
        old calibration and correction stay."""
        old, rig = self.sim, self.sim.rig
        old.close()
        self.sim = _dobot_sim(rig, old.seed, old.camera_pan - rig.camera.pan,
                              old.camera_tilt - rig.camera.tilt, old.targets[0].id,
                              getattr(old, "firmware", None))
        self.restarts += 1
        self.T_cam_robot = _dobot_calibrate(self.sim, detector)[2]
        self.correction = None


def dobot_experiment(seed: int = 0, grid: int = 10, servo_targets: int = 30,
                     tolerance: float = 0.001, progress: Callable[[int], None] | None = None,
                     firmware: str | None = None) -> dict:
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
    ``firmware="open-dobot"`` runs the real driver on the real firmware of a simulated
    board, whose outputs move the simulated arm (``report["firmware"]``).
    """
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
                    "tool_height_above_table_m": TOOL_HEIGHT_ABOVE_TABLE,
                    "firmware": firmware or "simulated robot"}
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size,
                              sizes={target_id: TARGET_MARKER_SIZE})
    session = _Session(_dobot_sim(rig, sim_seed, pan, tilt, target_id, firmware))
    try:
        calibrations = _dobot_calibrations(session.sim, detector, failures)
        if calibrations is not None:
            report["calibration"], session.T_cam_robot, T_3p = calibrations
            report["grid"], session.correction = _dobot_tables(
                session.sim, detector, session.T_cam_robot, T_3p, grid, failures, progress)
            report["servo"] = _dobot_servo(session, detector, servo_targets, tolerance, rng,
                                           failures, progress)
            report["lost_steps_last_session"] = session.sim.lost_steps()
    finally:
        session.sim.close()
    report["failures"] = failures
    report["paper"] = PAPER_001
    report["run_time_s"] = round(time.perf_counter() - started, 1)
    return report


def _spot(xy: np.ndarray | None) -> list[float] | None:
    """A target spot (2,) for the report (m, rounded)."""
    return None if xy is None else xy.round(4).tolist()


def _dobot_servo(session: _Session, detector: MarkerDetector, targets: int, tolerance: float,
                 rng: np.random.Generator, failures: list[dict],
                 progress: Callable[[int], None] | None) -> dict:
    """Table III (see :func:`dobot_experiment`) on the session's rig, which it restarts
    (``session.sim`` then a new rig) when a servo run has stopped the robot."""
    rig = session.sim.rig
    target_id = session.sim.targets[0].id
    offset = np.array([0.0, 0.0, rig.marker.height_above_tool_tip + TOOL_HEIGHT_ABOVE_TABLE])
    T_true = session.sim.T_cam_robot
    record = ServoRecord(failures=failures)
    unseen = 0
    for _ in range(targets):
        xy = None
        try:
            # A halted arm, or on real firmware a faulted driver (it refuses every call
            # until it reconnects): power-cycle, as a user would.
            if session.sim.arm.halted or getattr(session.sim.robot, "faulted", None):
                session.restart(detector)
            xy, seen, tried = _dobot_target(session.sim, detector, target_id, rng)
            unseen += tried
            if seen is None:
                failures.append({"stage": "servo", "target_xy_m": _spot(xy),
                                 "reason": f"target marker not seen at {TARGET_DRAWS} spots"})
                continue
            # The wanted marker centre: above the target along the calibrated z.
            wanted = seen + session.T_cam_robot[:3, :3] @ offset
            result = servo_dobot(session.sim.robot, session.sim.camera, detector, rig,
                                 session.T_cam_robot, wanted, correction=session.correction,
                                 params=ServoParams(tolerance=tolerance))
            if not result.converged:
                failures.append({"stage": "servo", "target_xy_m": _spot(xy),
                                 "reason": result.reason})
            record.add(laser_error_mm(session.sim, T_true, target_id), result.iterations)
        except (ServoError, PerceptionError, CalibrationError, ParameterError) as exc:
            failures.append({"stage": "servo", "target_xy_m": _spot(xy), "reason": str(exc)})
        finally:
            if progress is not None:
                progress(1)
    return {"trials": len(record.errors), "tolerance_mm": 1000 * tolerance,
            "correction_used": session.correction is not None, "restarts": session.restarts,
            "target_spots_unseen": unseen, **record.stats(sigma=True),
            "iterations": record.iterations, "errors_mm": record.rounded_errors()}
