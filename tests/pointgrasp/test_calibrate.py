"""The calibration procedure and commands on the simulated rig."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from drivers.sim import SimRig, load_rig
from pointgrasp.errors import PerceptionError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.tasks.calibrate import (
    bend_corrected,
    calibrate_least_squares,
    calibrate_two_step,
    capture_scara,
    measure_depth_bend,
    plane_moved,
    supporting_plane,
)

REPO = Path(__file__).resolve().parents[2]


def run(*args):
    return subprocess.run([sys.executable, "-m", "pointgrasp.cli", *args], capture_output=True,
                          text=True, cwd=REPO)


def test_least_squares_beats_the_two_step_method_on_a_tilted_table():
    rig = load_rig("vicra")
    sim = SimRig(rig, seed=0, objects=0, targets=0)       # realistic: the table tilts 0.3-0.6 deg
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size)
    start = sim.joint_positions()
    camera = bend_corrected(sim.camera, measure_depth_bend(sim.camera).k)
    capture = capture_scara(sim.robot, camera, detector, rig.marker.id)
    true_axis = sim.T_cam_robot[:3, 2]
    errors = {}
    for calibration in (calibrate_two_step(capture), calibrate_least_squares(capture)):
        errors[calibration.method] = math.degrees(math.acos(calibration.z_axis @ true_axis))
        d = sim.T_cam_robot[:3, 3] - calibration.point
        assert np.linalg.norm(d - (d @ calibration.z_axis) * calibration.z_axis) < 0.02
    assert errors["least_squares"] < 0.5          # one trial; the median over 20 is 0.29
    assert errors["two_step"] > errors["least_squares"]
    # The table's tilt is what the two-step method cannot see.
    assert errors["two_step"] == pytest.approx(math.degrees(sim.errors.table_tilt), abs=0.3)
    # The arm came back (within the backlash it took up).
    back = sim.joint_positions()
    assert abs(back["shoulder"] - start["shoulder"]) < math.radians(0.5)


def test_capture_needs_the_marker_in_view():
    rig = load_rig("vicra")
    sim = SimRig(rig, seed=0, profile="ideal", objects=0, targets=0)
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size, sizes={0: 0.04})
    with pytest.raises(PerceptionError, match="marker 7 not seen"):
        capture_scara(sim.robot, sim.camera, detector, 7)


def test_a_moved_camera_makes_the_calibration_stale():
    rig = load_rig("vicra")
    sim = SimRig(rig, seed=0, objects=0, targets=0)
    plane = supporting_plane(sim.camera)
    assert plane_moved(plane.normal, plane.offset, supporting_plane(sim.camera)) is None
    sim.set_camera_pose(rig.camera.pan, rig.camera.tilt + math.radians(2))
    reason = plane_moved(plane.normal, plane.offset, supporting_plane(sim.camera))
    assert reason is not None and "camera was moved" in reason


def test_calibrate_command_writes_reuses_and_refreshes(tmp_path):
    out = tmp_path / "cal.json"
    first = run("calibrate", "--out", str(out), "--json")
    assert first.returncode == 0, first.stderr
    summary = json.loads(first.stdout)
    assert summary["status"] == "calibrated" and summary["simulated_axis_error_deg"] < 0.5
    stored = json.loads(out.read_text())
    assert stored["rig"] == "vicra" and stored["format"] == "pointgrasp-calibration"
    assert len(stored["measurements"]["arcs"]) == 2
    again = run("calibrate", "--out", str(out), "--json")
    assert json.loads(again.stdout)["status"] == "valid"
    other = run("calibrate", "--out", str(out), "--seed", "1", "--json")   # another set-up
    assert json.loads(other.stdout)["status"] == "calibrated"
    assert "recalibrating" in other.stderr
    wrong = run("calibrate", "--rig", "sim:dobot", "--method", "two_step", "--out",
                str(tmp_path / "d.json"))
    assert wrong.returncode == 2 and len(wrong.stderr.strip().splitlines()) == 1
    ideal = run("calibrate", "--rig", "sim:dobot", "--profile", "ideal", "--out",
                str(tmp_path / "d.json"), "--json")
    assert ideal.returncode == 0, ideal.stderr
    assert json.loads(ideal.stdout)["simulated_workspace_max_error_mm"] < 5.0
    # Another rig's file, a newer or a damaged one is not overwritten unless --force.
    dobot_file = tmp_path / "d.json"
    vicra_over_dobot = run("calibrate", "--out", str(dobot_file))
    assert vicra_over_dobot.returncode == 2 and "belongs to rig 'dobot'" in vicra_over_dobot.stderr
    (tmp_path / "bad.json").write_text('{"format": "pointgrasp-calibration", "version": 7}')
    newer = run("calibrate", "--out", str(tmp_path / "bad.json"), "--json")
    assert newer.returncode == 2 and "newer" in newer.stderr
    damaged = json.loads(out.read_text())
    damaged["measurements"] = {"plane_normal": [1, 2]}
    (tmp_path / "damaged.json").write_text(json.dumps(damaged))
    result = run("calibrate", "--out", str(tmp_path / "damaged.json"))
    assert result.returncode == 2 and "malformed" in result.stderr
    assert "Traceback" not in result.stderr
    forced = run("calibrate", "--out", str(tmp_path / "damaged.json"), "--force", "--json")
    assert json.loads(forced.stdout)["status"] == "calibrated"


def test_calibration_experiment_reports_every_method():
    result = run("experiment", "calibration", "--trials", "2", "--seed", "3", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    methods = report["methods"]
    assert {"two_step", "three_point", "least_squares", "opencv_tsai"} <= set(methods)
    for name in ("two_step", "least_squares", "three_point"):
        assert methods[name]["failed"] == 0
        assert set(methods[name]["axis_error_deg"]) == {"median", "p95"}
        assert set(methods[name]["position_error_mm"]) == {"median", "p95"}
    # OpenCV's solvers cannot place the axis from 4-DOF motion.
    assert (methods["opencv_tsai"]["axis_offset_mm"]["median"]
            > 5 * methods["least_squares"]["axis_offset_mm"]["median"])
    # Two trials test the plumbing; the accuracy figures come from 20 (README).
    assert methods["least_squares"]["axis_error_deg"]["median"] < 1.0


def test_calibration_through_the_serial_driver_and_fake_firmware():
    """The same procedure over G-code: MarlinRobot talking to the fake Marlin on a pty."""
    from drivers.robots.marlin import MarlinRobot
    from drivers.sim.firmware import FakeMarlin

    rig = load_rig("vicra")
    sim = SimRig(rig, seed=0, objects=0, targets=0)
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size)
    with FakeMarlin(sim.arm, time_scale=0, boot_delay_s=0.05) as firmware, \
            MarlinRobot(rig, firmware.port, banner_quiet_s=0.05) as robot:
        camera = bend_corrected(sim.camera, measure_depth_bend(sim.camera).k)
        capture = capture_scara(robot, camera, detector, rig.marker.id)
    axis = calibrate_least_squares(capture)
    assert math.degrees(math.acos(axis.z_axis @ sim.T_cam_robot[:3, 2])) < 0.5


def test_vision_rezeroes_the_vertical_joint():
    """The firmware believes z is at the rig file's start; the arm started up to 20 mm off.
    After the vision homing its belief is within a few mm of the fingertips' true height."""
    from pointgrasp.tasks.calibrate import rezero_height

    rig = load_rig("vicra")
    sim = SimRig(rig, seed=4, objects=0, targets=0)
    try:
        detector = MarkerDetector(rig.marker.dictionary, rig.marker.size)
        camera = bend_corrected(sim.camera, measure_depth_bend(sim.camera).k)
        true_tip = float(sim.tool_tip_robot()[2])
        believed, seen = rezero_height(sim.robot, camera, detector, rig)
        assert abs(believed - true_tip) > 0.005        # the unknown start
        assert sim.robot.logical["z"] == seen
        # Seeds 1-5 measured +3.5 to +10.3 mm (seed 4: +8.1), always high: a bias of the
        # marker against the depth plane that no refinement of its corners moves.
        assert abs(seen - true_tip) < 0.010
    finally:
        sim.close()


class SlippingShoulder:
    """The simulated arm with a shoulder coupling that slips: the joint turns by only
    ``share`` of every move (a fault of real arms); everything else is the arm's own."""

    def __init__(self, robot, share: float):
        self.robot, self.share = robot, share

    def move_joints(self, delta, speed: float = 0.5) -> None:
        delta = dict(delta)
        if "shoulder" in delta:
            delta["shoulder"] *= self.share
        self.robot.move_joints(delta, speed)

    def __getattr__(self, name):
        return getattr(self.robot, name)


@pytest.mark.parametrize("method", ["least_squares", "two_step"])
def test_a_shoulder_that_barely_turns_gives_no_calibration(method):
    """Degenerate data from the real capture: the shoulder turns 0.06 deg a step, so the
    arcs are points and the rotation cannot define the axis. calibrate_rig refuses with
    the measure, before any record exists to be written (the commands write only what it
    returns)."""
    from calibration.scara import DegenerateDataError
    from pointgrasp.tasks.calibrate import calibrate_rig
    from pointgrasp.tasks.rigs import OpenRig

    rig = load_rig("vicra")
    sim = SimRig(rig, seed=0, profile="ideal", objects=0, targets=0)
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size)
    slipping = OpenRig(rig, SlippingShoulder(sim.robot, 0.01), sim.camera, sim)
    reason = (r"arc 0: the marker moved \d+\.\d mm, below the minimum 20 mm"
              if method == "least_squares" else
              r"moved \d\.\d mm across the axis .* below the minimum 5 mm")
    with pytest.raises(DegenerateDataError, match=reason):
        calibrate_rig(slipping, detector, method)
