"""IK visual servoing of the Dobot (paper 001, III.C): IK from the firmware's belief, then
``IK(target) - IK(marker)`` as a relative joint move, repeated until vision agrees."""

from __future__ import annotations

import math

import numpy as np

from calibration.correction import AxisLinear, PlanarAffine
from drivers.errors import OutOfReachError
from drivers.frames import Camera
from drivers.rigs import RigSpec
from drivers.rigs.kinematics import dobot_ik, marker_position
from drivers.robots.base import JointLimitError, Robot
from pointgrasp.control.backlash import BacklashCompensator
from pointgrasp.control.servo import ServoError, ServoParams, ServoResult, measure_tracked
from pointgrasp.errors import ParameterError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.markers.tracker import MarkerTracker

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


def _move_tracked(robot: Robot, rig: RigSpec, T_cam_robot: np.ndarray, tracker: MarkerTracker,
                  compensator: BacklashCompensator | None, delta: dict[str, float],
                  speed: float) -> None:
    """Move the joints by ``delta`` (rad) and tell ``tracker`` where the marker went, by the
    nominal kinematics of the firmware's belief before and after (camera frame)."""
    before = dict(robot.logical)
    try:                                        # a refused move moves nothing (Robot protocol)
        if compensator is not None:
            compensator.move(robot, delta, speed)
        else:
            robot.move_joints(delta, speed)
    except JointLimitError as exc:
        raise ServoError(f"the target is out of reach: {exc}") from None
    after = dict(robot.logical)
    R_cam_robot = np.asarray(T_cam_robot, float)[:3, :3]
    shift = R_cam_robot @ (marker_position(rig, after) - marker_position(rig, before))
    tracker.commanded_move(shift, sigma=max(0.005, 0.5 * float(np.linalg.norm(shift))))


def servo_dobot(robot: Robot, camera: Camera, detector: MarkerDetector, rig: RigSpec,
                T_cam_robot: np.ndarray, target_cam: np.ndarray, *,
                correction: AxisLinear | PlanarAffine | None = None,
                compensator: BacklashCompensator | None = None,
                params: ServoParams = ServoParams()) -> ServoResult:
    """Servo the Dobot's end-effector marker onto ``target_cam`` by inverse kinematics.

    Paper 001, III.C and section IV: the target goes into the robot frame through the
    calibration (and the optional correction, eq 8); the first move sets the joints to
    the target's IK from where the firmware believes they are (``robot.logical``, off by
    the unknown start and any lost steps). Then, until the marker is within tolerance:
    measure it, map it into the robot frame, move by ``dq = IK(target) - IK(marker)``
    (steps 1-7), which closes the loop on vision alone.

    Parameters
    ----------
    robot, camera, detector, rig
        A Dobot (joints ``base``, ``rear_arm``, ``forearm``, rad) whose ``logical``
        belief (rad) seeds the IK; the camera; a detector of ``rig.marker.id``; the
        Dobot's description (links, joint limits, marker offset).
    T_cam_robot : ndarray, shape (4, 4)
        The calibration: maps robot-frame points (m) into the camera frame (rigid, or a
        similarity with a fitted depth scale folded in, as :func:`vision_tool_position`).
    target_cam : ndarray, shape (3,)
        Wanted marker centre, camera frame (m) (a point above a target, not the target).
    correction : AxisLinear or PlanarAffine, optional
        Maps tool positions vision gives to true ones (robot frame, m). It changes the
        path, not where the loop ends (the marker onto the target as the camera sees both).
    compensator : BacklashCompensator, optional
        Backlash compensation (it remembers directions across runs).
    params : ServoParams
        ``tolerance`` (m, camera frame), ``max_iterations`` (the open-loop move
        included), ``max_step`` (rad, of a corrective move, default 10 deg; the first
        move goes all the way, as the paper's does), ``frames``, ``retries``, ``speed``.

    Returns
    -------
    ServoResult
        ``iterations``: moves made; ``errors``/``final_error``: measured distances (m)
        after each move; ``converged`` False with a ``reason`` when the moves ran out.

    Raises
    ------
    ServoError
        The target (or the measured marker) is out of reach or a move would leave a
        joint's limits: nothing is commanded. The marker was not seen in ``frames +
        retries`` frames, or the error grew three times in a row: the robot is stopped.
    """
    tolerance, max_iterations = params.tolerance, params.max_iterations
    max_step = DOBOT_MAX_STEP if params.max_step is None else params.max_step
    target_cam = np.asarray(target_cam, float)
    tracker = MarkerTracker()
    result = ServoResult(False, 0, math.inf)
    goal = _dobot_joints(rig, vision_tool_position(target_cam, T_cam_robot, rig, correction),
                         robot.logical, "the target")

    def move(delta: dict[str, float]) -> None:
        _move_tracked(robot, rig, T_cam_robot, tracker, compensator, delta, params.speed)
        result.iterations += 1

    # Section IV: the first move by IK from where the firmware believes the joints are.
    move({name: goal[name] - robot.logical[name] for name in goal})
    while True:
        marker = measure_tracked(robot, camera, detector, rig.marker.id, tracker,
                                 params.frames, params.retries)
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
