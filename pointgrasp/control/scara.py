"""Relative joint-space visual servoing of a SCARA arm (paper 002, section 3.2, eqs 3-8).

The loop measures the end-effector marker, computes the joint changes that carry it
to the target around the calibrated shoulder axis, moves, and repeats until the
marker is within the tolerance. Nothing absolute about the joints is trusted: the
elbow angle comes from the marker's distance to the axis, and lost steps are
corrected by the next iteration. Backlash is compensated on each change of a
joint's direction; a loop that diverges (the error grows, or the marker is lost)
stops the robot and says why.
"""


from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calibration.scara import AxisCalibration
from drivers.errors import OutOfReachError
from drivers.frames import Camera
from drivers.rigs import RigSpec
from drivers.rigs.kinematics import elbow_from_radius
from drivers.robots.base import JointLimitError, Robot
from pointgrasp.control.backlash import BacklashCompensator
from pointgrasp.control.servo import ServoError, ServoParams, ServoResult, measure_tracked
from pointgrasp.errors import ParameterError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.markers.tracker import MarkerTracker


@dataclass(frozen=True)
class ScaraStep:
    """Joint changes of one servo iteration (rad, rad, m) and the geometry behind them."""

    delta_shoulder: float
    delta_elbow: float
    delta_z: float
    elbow: float
    elbow_target: float


def _signed_angle(a: np.ndarray, b: np.ndarray, axis: np.ndarray) -> float:
    """Angle (rad) from ``a`` to ``b`` about ``axis`` (right-handed)."""
    return math.atan2(float(np.cross(a, b) @ axis), float(a @ b))


def scara_step(calibration: AxisCalibration, marker: np.ndarray, target: np.ndarray,
               a1: float, a2: float, elbow_sign: float) -> ScaraStep:
    """Eqs 3-8: joint changes that move the marker from ``marker`` to ``target``.

    Parameters
    ----------
    calibration : AxisCalibration
        Shoulder axis ``z_R`` and a point ``t_R`` on it (camera frame).
    marker, target : ndarray, shape (3,)
        Current and target marker centres (camera frame, m).
    a1, a2 : float
        Link lengths (m); the marker sits on the joint-4 axis at the end of ``a2``.
    elbow_sign : float
        Which side the elbow bends to (+1 or -1): vision cannot tell the mirror pose.

    Raises
    ------
    ParameterError
        When the marker or the target is out of the arm's reach.
    """
    z_axis, t = calibration.z_axis, calibration.point
    z = float(z_axis @ (marker - t))                                # eq 4
    z_target = float(z_axis @ (target - t))
    r = marker - t - z * z_axis                                     # eq 8
    r_target = target - t - z_target * z_axis
    radius, radius_target = float(np.linalg.norm(r)), float(np.linalg.norm(r_target))
    elbow = elbow_from_radius(radius, a1, a2, elbow_sign)           # as for a planar arm
    elbow_target = elbow_from_radius(radius_target, a1, a2, elbow_sign)
    alpha = math.asin(max(-1.0, min(1.0, a2 * math.sin(elbow) / radius)))              # eq 7
    alpha_target = math.asin(max(-1.0, min(1.0, a2 * math.sin(elbow_target) / radius_target)))
    phi = _signed_angle(r, r_target, z_axis)
    return ScaraStep(delta_shoulder=alpha - alpha_target + phi,    # eq 6
                     delta_elbow=elbow_target - elbow,              # eq 5
                     delta_z=z_target - z,                          # eq 3
                     elbow=elbow, elbow_target=elbow_target)


def servo_scara(robot: Robot, camera: Camera, detector: MarkerDetector, rig: RigSpec,
                calibration: AxisCalibration, target: np.ndarray, *, elbow_sign: float = 1.0,
                compensator: BacklashCompensator | None = None,
                params: ServoParams = ServoParams()) -> ServoResult:
    """Servo the end-effector marker onto ``target`` (camera frame, m).

    Parameters
    ----------
    elbow_sign : float
        The elbow's side (+1/-1).
    compensator : BacklashCompensator, optional
        Backlash compensation, shared across runs (it remembers directions).
    params : ServoParams
        Tolerance, iterations, the largest step (default 1 rad), frames, retries, speed.

    Raises
    ------
    ServoError
        The marker was lost, the target is out of reach, or the error grew three times
        in a row; the robot is stopped first.
    """
    tolerance, max_iterations = params.tolerance, params.max_iterations
    max_step = 1.0 if params.max_step is None else params.max_step
    tracker = MarkerTracker()
    result = ServoResult(False, 0, math.inf)
    a1, a2 = rig.links["a1"], rig.links["a2"]

    def measure() -> np.ndarray:
        return measure_tracked(robot, camera, detector, rig.marker.id, tracker, params.frames,
                               params.retries)

    marker = measure()
    for iteration in range(max_iterations + 1):
        if result.add(float(np.linalg.norm(marker - target)), tolerance, robot):
            break
        if iteration == max_iterations:
            result.reason = f"not within {tolerance * 1000:.1f} mm after {max_iterations} moves"
            break
        try:
            step = scara_step(calibration, marker, target, a1, a2, elbow_sign)
        except (ParameterError, OutOfReachError) as exc:                # out of the arm's reach
            robot.stop()
            raise ServoError(f"{exc}: the robot was stopped") from None
        delta = {"shoulder": step.delta_shoulder, "elbow": step.delta_elbow, "z": step.delta_z}
        largest = max(abs(v) for v in delta.values())
        if largest > max_step:
            delta = {k: v * max_step / largest for k, v in delta.items()}
        try:
            if compensator is not None:
                compensator.move(robot, delta, params.speed)
            else:
                robot.move_joints(delta, params.speed)
        except JointLimitError as exc:              # refused, nothing moved
            raise ServoError(f"the target is out of reach: {exc}") from None
        tracker.commanded_move(None, sigma=max(0.005, 0.5 * result.final_error))
        result.iterations = iteration + 1
        marker = measure()
    return result
