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
from dataclasses import dataclass, field

import numpy as np

from calibration.scara import AxisCalibration
from drivers.frames import Camera
from drivers.rig import RigSpec
from drivers.robot import JointLimitError, Robot
from pointgrasp.errors import PointgraspError
from pointgrasp.marker import MarkerDetector
from pointgrasp.tracker import MarkerTracker


class ServoError(PointgraspError):
    """The servo loop stopped the robot: the target is unreachable, the marker was lost,
    or the error grew instead of shrinking."""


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


def elbow_from_radius(radius: float, a1: float, a2: float, sign: float) -> float:
    """The elbow angle q3 (rad) that puts the wrist ``radius`` (m) from the shoulder axis."""
    c = (radius * radius - a1 * a1 - a2 * a2) / (2 * a1 * a2)
    if abs(c) > 1 + 1e-9:
        raise ServoError(f"a point {radius * 1000:.0f} mm from the shoulder axis is out of the "
                         f"arm's reach ({abs(a1 - a2) * 1000:.0f}-{(a1 + a2) * 1000:.0f} mm)")
    return math.copysign(math.acos(max(-1.0, min(1.0, c))), sign)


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


@dataclass
class ServoResult:
    """How a servo run went: iterations, the final error as vision saw it, the history."""

    converged: bool
    iterations: int
    final_error: float
    errors: list[float] = field(default_factory=list)
    reason: str = ""


class BacklashCompensator:
    """Adds a joint's backlash to a move whenever its direction reverses (paper 002, 5.2).

    The first move of each joint should go the positive way (``take_up``), so that the
    direction is known from then on.
    """

    def __init__(self, backlash: dict[str, float]):
        self.backlash = dict(backlash)
        self.direction: dict[str, float] = {}

    def take_up(self, robot: Robot, amount: dict[str, float]) -> None:
        robot.move_joints(amount)
        for name, value in amount.items():
            self.direction[name] = math.copysign(1.0, value)

    def compensate(self, delta: dict[str, float]) -> dict[str, float]:
        out = {}
        for name, value in delta.items():
            sign = math.copysign(1.0, value) if value else 0.0
            extra = 0.0
            if sign and self.direction.get(name, sign) != sign:
                extra = sign * self.backlash.get(name, 0.0)
            if sign:
                self.direction[name] = sign
            out[name] = value + extra
        return out


def servo_scara(robot: Robot, camera: Camera, detector: MarkerDetector, rig: RigSpec,
                calibration: AxisCalibration, target: np.ndarray, tolerance: float = 0.001,
                max_iterations: int = 10, max_step: float = 1.0, elbow_sign: float = 1.0,
                compensator: BacklashCompensator | None = None, frames: int = 2,
                ) -> ServoResult:
    """Servo the end-effector marker onto ``target`` (camera frame, m).

    Parameters
    ----------
    tolerance : float
        Distance (m) between marker and target at which the loop stops.
    max_iterations : int
    max_step : float
        Largest joint change per iteration (rad, or m for z); bigger steps are scaled.
    elbow_sign : float
        The elbow's side (+1/-1).
    compensator : BacklashCompensator, optional
        Backlash compensation, shared across runs (it remembers directions).
    frames : int
        Frames averaged by the tracker at each measurement.

    Raises
    ------
    ServoError
        The marker was lost, the target is out of reach, or the error grew three times
        in a row; the robot is stopped first.
    """
    tracker = MarkerTracker()
    result = ServoResult(False, 0, math.inf)
    a1, a2 = rig.links["a1"], rig.links["a2"]
    grew = 0

    def measure() -> np.ndarray:
        for _ in range(frames):
            seen = detector.measure(camera.read()).markers.get(rig.marker.id)
            if seen is not None:
                tracker.update(seen)
        if not tracker.started:
            robot.stop()
            raise ServoError(f"marker {rig.marker.id} not seen: the robot was stopped")
        return tracker.position

    marker = measure()
    for iteration in range(max_iterations + 1):
        error = float(np.linalg.norm(marker - target))
        result.errors.append(error)
        result.final_error = error
        if error <= tolerance:
            result.converged = True
            break
        if len(result.errors) > 1 and error > result.errors[-2]:
            grew += 1
            if grew >= 3:
                robot.stop()
                raise ServoError(f"the servo error grew three times in a row (now "
                                 f"{error * 1000:.1f} mm): the robot was stopped")
        else:
            grew = 0
        if iteration == max_iterations:
            result.reason = f"not within {tolerance * 1000:.1f} mm after {max_iterations} moves"
            break
        try:
            step = scara_step(calibration, marker, target, a1, a2, elbow_sign)
        except ServoError:
            robot.stop()
            raise
        delta = {"shoulder": step.delta_shoulder, "elbow": step.delta_elbow, "z": step.delta_z}
        largest = max(abs(v) for v in delta.values())
        if largest > max_step:
            delta = {k: v * max_step / largest for k, v in delta.items()}
        if compensator is not None:
            delta = compensator.compensate(delta)
        try:
            robot.move_joints(delta)
        except JointLimitError as exc:              # refused, nothing moved
            raise ServoError(f"the target is out of reach: {exc}") from None
        tracker.commanded_move(None, sigma=max(0.005, 0.5 * error))
        result.iterations = iteration + 1
        marker = measure()
    return result
