"""SCARA relative servoing (eqs 3-8) on the simulated rig, scored by its ground truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.scara import AxisCalibration
from drivers.errors import OutOfReachError
from drivers.rigs.kinematics import marker_position
from drivers.sim import SimRig, TargetMarker, load_rig
from pointgrasp.control.backlash import BacklashCompensator
from pointgrasp.control.scara import scara_step, servo_scara
from pointgrasp.control.servo import ServoError, ServoParams
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.tasks.calibrate import calibrate_least_squares, capture_scara


def test_one_step_is_exact_with_a_perfect_model():
    """With the true axis and noise-free positions, eqs 3-8 land on the target at once."""
    rig = load_rig("vicra")
    a1, a2 = rig.links["a1"], rig.links["a2"]
    axis = AxisCalibration(np.array([0.0, 0.0, 1.0]), np.zeros(3), "truth")
    q = {"shoulder": 0.3, "elbow": 1.2, "z": 0.2}
    q_target = {"shoulder": -0.4, "elbow": 0.7, "z": 0.1}
    marker, target = marker_position(rig, q), marker_position(rig, q_target)
    step = scara_step(axis, marker, target, a1, a2, elbow_sign=1.0)
    assert step.delta_shoulder == pytest.approx(-0.7, abs=1e-9)
    assert step.delta_elbow == pytest.approx(-0.5, abs=1e-9)
    assert step.delta_z == pytest.approx(-0.1, abs=1e-12)
    with pytest.raises(OutOfReachError, match="out of the arm's reach"):
        scara_step(axis, marker, np.array([0.9, 0.0, 0.3]), a1, a2, 1.0)


def test_servoing_onto_a_table_marker_on_the_realistic_rig():
    rig = load_rig("vicra")
    sim = SimRig(rig, seed=0, objects=0, targets=[TargetMarker(1, (0.42, -0.15))])
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size, sizes={1: 0.05})
    sim.robot.move_joints({"shoulder": math.radians(-12)})      # the marker into view
    calibration = calibrate_least_squares(capture_scara(sim.robot, sim.camera, detector, 0))
    seen = detector.measure(sim.camera.read()).markers[1]
    target = seen.position + 0.2 * calibration.z_axis        # marker 0.2 m above the target
    sim.robot.move_joints({"shoulder": math.radians(-13)})      # the marker well in view
    compensator = BacklashCompensator({j.name: j.backlash for j in rig.joints})
    compensator.take_up(sim.robot, {"shoulder": math.radians(2), "elbow": math.radians(2),
                                    "z": 0.005})
    result = servo_scara(sim.robot, sim.camera, detector, rig, calibration, target,
                         params=ServoParams(tolerance=0.001), compensator=compensator)
    assert result.converged and result.iterations <= 8
    # Scored as the paper does: where the tool axis meets the table, against the target.
    T = sim.T_cam_robot
    laser = T[:3, :3] @ sim.tool_axis_on_table() + T[:3, 3]
    truth = next(m["center"] for m in sim.truth()["markers"] if m["id"] == 1)
    assert np.linalg.norm(laser - truth) < 0.003


def test_a_lost_marker_stops_the_robot():
    rig = load_rig("vicra")
    sim = SimRig(rig, seed=0, profile="ideal", objects=0, targets=0)
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size)
    axis = AxisCalibration(np.array([0.0, 0.0, -1.0]), np.zeros(3), "wrong")
    sim.set_camera_pose(rig.camera.pan + math.radians(120), rig.camera.tilt)  # looks away
    with pytest.raises(ServoError, match="not seen"):
        servo_scara(sim.robot, sim.camera, detector, rig, axis, np.zeros(3))
    assert sim.arm.halted


def test_backlash_is_added_on_each_reversal_only():
    compensator = BacklashCompensator({"shoulder": 0.01})
    compensator.direction = {"shoulder": 1.0}
    assert compensator.compensate({"shoulder": 0.1}) == {"shoulder": 0.1}
    assert compensator.compensate({"shoulder": -0.1}) == {"shoulder": pytest.approx(-0.11)}
    assert compensator.compensate({"shoulder": -0.1}) == {"shoulder": -0.1}
    assert compensator.compensate({"shoulder": 0.0}) == {"shoulder": 0.0}
    assert compensator.compensate({"shoulder": 0.2}) == {"shoulder": pytest.approx(0.21)}


def test_servo_experiment_command(tmp_path):
    import json
    import subprocess
    import sys
    from pathlib import Path

    plot = tmp_path / "fig9.png"
    result = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "experiment", "servo",
                             "--trials", "5", "--seed", "2", "--json", "--plot", str(plot)],
                            capture_output=True, text=True, cwd=Path(__file__).parents[2])
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert {"trials", "mean_error_mm", "max_error_mm", "fraction_under_5mm",
            "median_iterations"} <= set(report)
    assert report["trials"] >= 3
    assert report["mean_error_mm"] < 3.0 and report["median_iterations"] <= 4
    assert plot.read_bytes()[:4] == b"\x89PNG"


def test_backlash_is_measured_from_the_marker_track():
    """A rig whose gears have worn to 0.6 deg of play: the camera measures it, whatever
    the rig file says, and the arm ends where it started."""
    from dataclasses import replace

    from pointgrasp.tasks.calibrate import (
        bring_into_view,
        calibrate_least_squares,
        capture_scara,
        estimate_backlash,
    )

    base = load_rig("vicra")
    worn = replace(base, joints=tuple(replace(j, backlash=math.radians(0.6))
                                      if j.unit == "rad" else j for j in base.joints))
    sim = SimRig(worn, seed=0, objects=0, targets=0)
    try:
        detector = MarkerDetector(base.marker.dictionary, base.marker.size)
        calibration = calibrate_least_squares(capture_scara(sim.robot, sim.camera, detector, 0))
        bring_into_view(sim.robot, sim.camera, detector, 0)
        sim.robot.move_joints({"shoulder": 0.03, "elbow": 0.03})   # the play taken up
        before = sim.joint_positions()
        measured = estimate_backlash(sim.robot, sim.camera, detector, base, calibration)
        for joint in ("shoulder", "elbow"):
            assert math.degrees(measured[joint]["backlash"]) == pytest.approx(0.6, abs=0.15)
            assert sim.joint_positions()[joint] == pytest.approx(before[joint],
                                                                 abs=math.radians(0.05))
    finally:
        sim.close()


def test_only_real_growth_of_the_error_stops_the_robot():
    """Errors wobbling within the tolerance near the goal are noise; growing by more than
    the tolerance three times in a row is divergence, and stops the arm."""
    from pointgrasp.control.servo import ServoResult

    sim = SimRig(load_rig("vicra"), seed=0, objects=0, targets=0)
    try:
        noisy = ServoResult(False, 0, math.inf)
        for error in (0.0050, 0.0012, 0.0015, 0.0018, 0.0020, 0.0022):
            assert not noisy.add(error, 0.001, sim.robot)
        assert not sim.arm.halted
        assert noisy.add(0.0009, 0.001, sim.robot) and noisy.converged
        diverging = ServoResult(False, 0, math.inf)
        diverging.add(0.004, 0.001, sim.robot)
        diverging.add(0.008, 0.001, sim.robot)
        diverging.add(0.016, 0.001, sim.robot)
        with pytest.raises(ServoError, match="grew three times"):
            diverging.add(0.032, 0.001, sim.robot)
        assert sim.arm.halted
    finally:
        sim.close()
