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

from calibration.correction import AxisLinear, PlanarAffine
from calibration.scara import AxisCalibration
from drivers.errors import OutOfReachError
from drivers.frames import Camera
from drivers.rigs.kinematics import dobot_ik, elbow_from_radius
from drivers.rigs.spec import RigSpec
from drivers.robots.base import JointLimitError, Robot
from pointgrasp.errors import ParameterError, PointgraspError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.markers.tracker import MarkerTracker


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


@dataclass
class ServoResult:
    """How a servo run went: iterations, the final error as vision saw it, the history."""

    converged: bool
    iterations: int
    final_error: float
    errors: list[float] = field(default_factory=list)
    reason: str = ""
    grew: int = 0                  # measurements in a row whose error grew

    def add(self, error: float, tolerance: float, robot: Robot) -> bool:
        """Record a measured error (m); True once it is within ``tolerance``.

        Raises
        ------
        ServoError
            When the error has grown, by more than ``tolerance`` each time, three
            measurements in a row; the robot is stopped.
        """
        self.errors.append(error)
        self.final_error = error
        if error <= tolerance:
            self.converged = True
            return True
        # Growth within the tolerance is measurement noise near the goal, not divergence.
        grew = len(self.errors) > 1 and error > self.errors[-2] + tolerance
        self.grew = self.grew + 1 if grew else 0
        if self.grew >= 3:
            robot.stop()
            raise ServoError(f"the servo error grew three times in a row (now "
                             f"{error * 1000:.1f} mm): the robot was stopped")
        return False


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

    def move(self, robot: Robot, delta: dict[str, float], speed: float = 0.5) -> None:
        """``robot.move_joints`` of ``delta`` compensated; the directions are kept only
        once the move is made (a refused move changes nothing)."""
        saved = dict(self.direction)
        try:
            robot.move_joints(self.compensate(delta), speed)
        except BaseException:
            self.direction = saved
            raise


def measure_tracked(robot: Robot, camera: Camera, detector: MarkerDetector, marker_id: int,
                    tracker: MarkerTracker, frames: int = 2, retries: int = 4) -> np.ndarray:
    """Fold ``frames`` fresh measurements of marker ``marker_id`` into ``tracker`` and
    return its position (camera frame, m, shape (3,)).

    When none of them shows the marker, up to ``retries`` more frames are read; if the
    marker is still not seen (occluded, out of view), the robot is stopped and
    :class:`ServoError` raised: an old track position is never servoed on.
    """
    seen_frames = 0
    for index in range(frames + retries):
        seen = detector.measure(camera.read()).markers.get(marker_id)
        if seen is not None:
            tracker.update(seen)
            seen_frames += 1
        if seen_frames and index >= frames - 1:
            return tracker.position
    robot.stop()
    raise ServoError(f"marker {marker_id} not seen in {frames + retries} frames (occluded "
                     f"or out of view): the robot was stopped")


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

    def measure() -> np.ndarray:
        return measure_tracked(robot, camera, detector, rig.marker.id, tracker, frames)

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
                compensator.move(robot, delta)
            else:
                robot.move_joints(delta)
        except JointLimitError as exc:              # refused, nothing moved
            raise ServoError(f"the target is out of reach: {exc}") from None
        tracker.commanded_move(None, sigma=max(0.005, 0.5 * result.final_error))
        result.iterations = iteration + 1
        marker = measure()
    return result


# --- Dobot: IK visual servoing (paper 001, III.C) ----------------------------------------------

DOBOT_MAX_STEP = math.radians(10.0)     # largest joint change of one corrective move (rad)


def vision_tool_position(marker_cam: np.ndarray, T_cam_robot: np.ndarray, rig: RigSpec,
                         correction: AxisLinear | PlanarAffine | None = None) -> np.ndarray:
    """Where vision puts the Dobot's tool tip: the marker centre in the robot frame, less
    the marker's offset above the tip, then the optional correction (eq 8).

    Parameters
    ----------
    marker_cam : ndarray, shape (3,)
        Marker centre, camera frame (m).
    T_cam_robot : ndarray, shape (4, 4)
        The calibration: maps robot-frame points into the camera frame. Rigid, or a
        similarity when a depth scale ``s`` was fitted (``diag(s, s, s, 1) @ T``).
    rig : RigSpec
        Gives ``marker.height_above_tool_tip`` (m; the tool stays vertical, so the
        offset is along the robot's z whatever the joints).
    correction : AxisLinear or PlanarAffine, optional
        Maps tool positions vision gives (robot frame, m) to true ones. An
        ``AxisLinear`` with D gains corrects the first D columns (x, y[, z]).

    Returns
    -------
    ndarray, shape (3,)
        Tool tip, robot frame (m).
    """
    T_robot_cam = np.linalg.inv(np.asarray(T_cam_robot, float))
    tool = T_robot_cam[:3, :3] @ np.asarray(marker_cam, float) + T_robot_cam[:3, 3]
    tool[2] -= rig.marker.height_above_tool_tip
    if isinstance(correction, AxisLinear):
        k = len(correction.gain)
        tool[:k] = correction.apply(tool[:k])
    elif correction is not None:
        tool = correction.apply(tool[None, :])[0]
    return tool


def _dobot_joints(rig: RigSpec, tool: np.ndarray, guess: dict[str, float], what: str,
                  check_limits: bool = True) -> dict[str, float]:
    """IK (rad) of a tool position (robot frame, m), as a ServoError when out of reach
    (or, with ``check_limits``, beyond a joint's limits)."""
    try:
        q = dobot_ik(rig, tool, guess=guess)
    except (ParameterError, OutOfReachError) as exc:
        raise ServoError(f"{what} is out of reach: {exc}") from None
    for name, value in q.items() if check_limits else ():
        lo, hi = rig.joint(name).limits
        if not lo <= value <= hi:
            raise ServoError(f"{what} is out of reach: {name} would be at "
                             f"{math.degrees(value):.1f} deg, outside its limits "
                             f"{math.degrees(lo):g}..{math.degrees(hi):g} deg")
    return q


def servo_dobot(robot: Robot, camera: Camera, detector: MarkerDetector, rig: RigSpec,
                T_cam_robot: np.ndarray, target_cam: np.ndarray,
                correction: AxisLinear | PlanarAffine | None = None, tolerance: float = 0.001,
                max_iterations: int = 10, max_step: float = DOBOT_MAX_STEP, frames: int = 2,
                retries: int = 4, speed: float = 0.5,
                compensator: BacklashCompensator | None = None) -> ServoResult:
    """Servo the Dobot's end-effector marker onto ``target_cam`` by inverse kinematics.

    Paper 001, III.C and the procedure of its section IV: the target is mapped into the
    robot frame with the calibration (and the optional correction, eq 8); the first move
    sets the joints to the target's IK from where the firmware believes they are
    (``robot.logical``, off by the unknown start and any lost steps). Then, until the
    marker is within ``tolerance`` of the target: measure the marker, map it into the
    robot frame, and move by ``dq = IK(target) - IK(marker)`` (steps 1-7), which closes
    the loop on vision alone.

    Parameters
    ----------
    robot : Robot
        A Dobot (joints ``base``, ``rear_arm``, ``forearm``, rad) with a ``logical``
        mapping, the firmware's joint belief (rad), used as the IK's first guess and for
        the first move.
    camera : Camera
    detector : MarkerDetector
        Measures ``rig.marker.id``.
    rig : RigSpec
        The Dobot's description (links, joint limits, marker offset).
    T_cam_robot : ndarray, shape (4, 4)
        The calibration: maps robot-frame points (m) into the camera frame (rigid, or a
        similarity with a fitted depth scale folded in, as :func:`vision_tool_position`).
    target_cam : ndarray, shape (3,)
        Wanted marker centre, camera frame (m) (a point above a target, not the target).
    correction : AxisLinear or PlanarAffine, optional
        Maps tool positions vision gives to true ones (robot frame, m); see
        :func:`vision_tool_position`. It changes the path, not where the loop ends (the
        marker onto the target as the camera sees both).
    tolerance : float
        Distance (m, camera frame) between measured marker and target at which the loop
        stops.
    max_iterations : int
        Most moves, the first (open-loop) one included.
    max_step : float
        Largest joint change (rad) of a corrective move; bigger ones are scaled down
        (the first move goes all the way, as the paper's does).
    frames : int
        Frames folded into the marker's Kalman track at each measurement.
    retries : int
        Further frames read, one at a time, when none of the ``frames`` showed the marker
        (ArUco misses a marker now and then); only then is it lost.
    speed : float
        Fraction of each joint's configured speed for the moves.
    compensator : BacklashCompensator, optional
        Backlash compensation (it remembers directions across runs).

    Returns
    -------
    ServoResult
        ``iterations``: moves made; ``errors``/``final_error``: measured distances (m)
        after each move; ``converged`` False with a ``reason`` when the moves ran out.

    Raises
    ------
    ServoError
        The target (or the measured marker) is out of reach or a move would leave a
        joint's limits: nothing is commanded then. The marker was not seen in any of
        ``frames + retries`` frames, or the error grew three times in a row: the robot is stopped
        (``robot.stop()``) first.
    """
    if (max_iterations < 1 or frames < 1 or retries < 0 or not max_step > 0
            or not tolerance > 0):
        raise ParameterError("max_iterations >= 1, frames >= 1, retries >= 0, max_step > 0 "
                             "and tolerance > 0 are required")
    target_cam = np.asarray(target_cam, float)
    R_cam_robot = np.asarray(T_cam_robot, float)[:3, :3]
    tracker = MarkerTracker()
    result = ServoResult(False, 0, math.inf)
    goal = _dobot_joints(rig, vision_tool_position(target_cam, T_cam_robot, rig, correction),
                         robot.logical, "the target")

    def measure() -> np.ndarray:
        return measure_tracked(robot, camera, detector, rig.marker.id, tracker, frames,
                               retries)

    def move(delta: dict[str, float]) -> None:
        before = dict(robot.logical)
        try:                                    # a refused move moves nothing (Robot protocol)
            if compensator is not None:
                compensator.move(robot, delta, speed)
            else:
                robot.move_joints(delta, speed)
        except JointLimitError as exc:
            raise ServoError(f"the target is out of reach: {exc}") from None
        after = dict(robot.logical)
        shift = R_cam_robot @ (rig.marker_position(after) - rig.marker_position(before))
        tracker.commanded_move(shift, sigma=max(0.005, 0.5 * float(np.linalg.norm(shift))))
        result.iterations += 1

    # Section IV: the first move by IK from where the firmware believes the joints are.
    move({name: goal[name] - robot.logical[name] for name in goal})
    while True:
        marker = measure()
        if result.add(float(np.linalg.norm(marker - target_cam)), tolerance, robot):
            break
        if result.iterations >= max_iterations:
            result.reason = f"not within {tolerance * 1000:.1f} mm after {max_iterations} moves"
            break
        # III.C steps 2-6: both ends of the move through the calibration and IK.
        now = _dobot_joints(rig, vision_tool_position(marker, T_cam_robot, rig, correction),
                            robot.logical, "the marker's measured position", check_limits=False)
        delta = {name: goal[name] - now[name] for name in goal}
        largest = max(abs(v) for v in delta.values())
        if largest > max_step:
            delta = {name: v * max_step / largest for name, v in delta.items()}
        move(delta)                               # step 7
    return result
