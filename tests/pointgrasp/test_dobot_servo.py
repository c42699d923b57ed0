"""Paper 001's IK visual servoing on the simulated Dobot, scored by the simulator's truth."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from calibration.correction import AxisLinear
from drivers.rigs.kinematics import dobot_ik
from drivers.sim import SimRig, load_rig
from pointgrasp.apps.experiments import dobot_experiment, dobot_grid
from pointgrasp.control.dobot import servo_dobot, vision_tool_position
from pointgrasp.control.servo import ServoError, ServoParams
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.tasks.calibrate import measure_marker

RIG = load_rig("dobot")


@pytest.fixture
def make_sim():
    """Builds simulated Dobots and closes them after the test (an unclosed one's renderer
    can spoil the frames of the next)."""
    sims = []

    def make(**kwargs):
        sim = SimRig(RIG, objects=0, targets=0, **kwargs)
        sims.append(sim)
        return sim

    yield make
    for sim in sims:
        sim.close()


def _detector() -> MarkerDetector:
    return MarkerDetector(RIG.marker.dictionary, RIG.marker.size)


def _marker_cam(T: np.ndarray, tip: np.ndarray) -> np.ndarray:
    """Nominal marker centre (camera frame) with the tool tip at ``tip`` (robot frame)."""
    return T[:3, :3] @ (tip + [0.0, 0.0, RIG.marker.height_above_tool_tip]) + T[:3, 3]


def test_vision_tool_position_inverts_the_calibration_exactly():
    angle = 0.3
    T = np.eye(4)
    T[:3, :3] = [[math.cos(angle), -math.sin(angle), 0], [0, 0, -1],
                 [math.sin(angle), math.cos(angle), 0]]
    T[:3, 3] = [0.1, 0.2, 0.6]
    tip = np.array([0.25, -0.03, 0.02])
    assert vision_tool_position(_marker_cam(T, tip), T, RIG) == pytest.approx(tip, abs=1e-12)
    # A fitted depth scale folded in: a similarity is inverted as well.
    S = np.diag([1.02, 1.02, 1.02, 1.0]) @ T
    assert vision_tool_position(1.02 * _marker_cam(T, tip), S, RIG) == pytest.approx(
        tip, abs=1e-12)
    correction = AxisLinear(np.array([2.0, 1.0]), np.array([0.1, -0.01]))
    corrected = vision_tool_position(_marker_cam(T, tip), T, RIG, correction)
    assert corrected == pytest.approx([0.6, -0.04, 0.02], abs=1e-12)


def test_servo_with_the_true_calibration_on_the_ideal_rig(make_sim):
    sim = make_sim(seed=0, profile="ideal")
    T = sim.T_cam_robot
    tip = np.array([0.22, 0.05, 0.03])
    result = servo_dobot(sim.robot, sim.camera, _detector(), RIG, T, _marker_cam(T, tip),
                         params=ServoParams(tolerance=0.001))
    assert result.converged and result.final_error <= 0.001
    assert result.iterations <= 2
    assert np.linalg.norm(sim.tool_tip_robot() - tip) < 0.001


def test_servo_converges_despite_the_unknown_start_and_lost_steps(make_sim):
    """Realistic rig: the marker goes back to where the camera saw it, though the firmware's
    joint belief is off by the unknown start and by steps lost in a too-fast move."""
    sim = make_sim(seed=3)
    detector = _detector()
    q = dobot_ik(RIG, np.array([0.24, -0.04, 0.04]), guess=sim.robot.logical)
    sim.robot.move_joints({n: q[n] - sim.robot.logical[n] for n in q})
    seen = measure_marker(sim.camera, detector, RIG.marker.id, frames=4)[0]
    true_then = sim.marker_center_robot()
    sim.robot.move_joints({"base": math.radians(15)}, speed=1.6)     # loses steps
    sim.robot.move_joints({"base": math.radians(-5), "rear_arm": math.radians(-4)})
    assert sum(abs(v) for v in sim.lost_steps().values()) > 100
    result = servo_dobot(sim.robot, sim.camera, detector, RIG, sim.T_cam_robot, seen,
                         params=ServoParams(tolerance=0.001))
    assert result.converged and result.final_error <= 0.001
    assert result.errors[0] > 0.003 and result.iterations >= 2   # the open-loop move missed
    assert np.linalg.norm(sim.marker_center_robot() - true_then) < 0.0015


def test_a_target_out_of_reach_moves_nothing(make_sim):
    sim = make_sim(seed=0, profile="ideal")
    T = sim.T_cam_robot
    before = dict(sim.robot.logical)
    for tip in ([0.5, 0.0, 0.05],                 # beyond the arm's reach
                [-0.05, 0.25, 0.05],              # the base would pass +90 degrees
                [0.12, 0.0, -0.12]):              # the rear arm would leave its limits
        with pytest.raises(ServoError, match="out of reach"):
            servo_dobot(sim.robot, sim.camera, _detector(), RIG, T,
                        _marker_cam(T, np.array(tip)))
    assert sim.robot.logical == before and not sim.arm.halted
    for joint in RIG.joints:
        lo, hi = joint.limits
        assert lo <= sim.joint_positions()[joint.name] <= hi


def test_a_lost_marker_stops_the_robot(make_sim):
    sim = make_sim(seed=0, profile="ideal")
    T = sim.T_cam_robot
    sim.set_camera_pose(RIG.camera.pan + math.radians(120), RIG.camera.tilt)  # looks away
    with pytest.raises(ServoError, match="not seen"):
        servo_dobot(sim.robot, sim.camera, _detector(), RIG, T,
                    _marker_cam(T, np.array([0.22, 0.0, 0.03])))
    assert sim.arm.halted


def test_the_grid_is_a_square_inside_the_workspace():
    points, cells = dobot_grid(RIG, 10)
    assert points.shape == (100, 3) and len({tuple(c) for c in cells.tolist()}) == 100
    radius = np.hypot(points[:, 0], points[:, 1])
    assert RIG.workspace_radius[0] <= radius.min() and radius.max() <= RIG.workspace_radius[1]
    assert np.ptp(points[:, 0]) == pytest.approx(np.ptp(points[:, 1]))
    assert np.all(np.linalg.norm(np.diff(points, axis=0), axis=1) < 0.02)   # serpentine


def test_a_small_dobot_experiment():
    calls = []
    report = dobot_experiment(seed=0, grid=3, servo_targets=2, progress=calls.append)
    json.dumps(report)
    assert len(calls) == 9 + 2
    assert {"calibration", "grid", "servo", "failures", "paper"} <= set(report)
    grid = report["grid"]
    assert grid["points"] == 9 and grid["fit_points"] + grid["held_out_points"] == 9
    for table in (grid, grid["robot"]):
        assert {"before", "before_held_out", "after", "after_in_sample"} <= set(table)
        assert {"mean_mm", "max_mm", "dx_max_mm", "dy_max_mm", "sigma_x_mm", "sigma_y_mm",
                "sigma_d_mm"} <= set(table["after"])
    # The correction, fitted on the other points, does not make the held-out ones worse.
    assert grid["after"]["mean_mm"] <= grid["before_held_out"]["mean_mm"]
    servo = report["servo"]
    assert {"trials", "mean_error_mm", "max_error_mm", "fraction_under_5mm",
            "median_iterations", "errors_mm"} <= set(servo)
    assert servo["trials"] >= 1 and servo["max_error_mm"] < 6.0    # the paper's largest
