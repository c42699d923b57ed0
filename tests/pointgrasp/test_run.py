"""Grasp runs on the simulated VICRA against its ground truth, faults included."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.errors import OutOfReachError
from drivers.rigs import load_rig
from drivers.rigs.kinematics import scara_tool_angle
from drivers.sim import SceneObject, SimRig, TargetMarker
from pointgrasp.cli import main
from pointgrasp.tasks.rigs import OpenRig
from pointgrasp.tasks.run import GraspRun

RIG = load_rig("vicra")


def _run(tmp_path, objects, targets, seed=0):
    sim = SimRig(RIG, seed=seed, objects=objects, targets=targets)
    run = GraspRun(OpenRig(RIG, sim.robot, sim.camera, sim), tmp_path / "run", seed=seed)
    run.calibrate()
    run.run()
    run.close()
    return sim, run


def _distance_to_target_mm(sim, k, marker_id):
    center = sim.object_poses_robot()[k][0]
    target = next(t for t in sim.targets if t.id == marker_id)
    return 1000 * float(np.linalg.norm(center[:2] - np.array(target.xy)))


def _object_moved_mm(sim, k, start):
    return 1000 * float(np.linalg.norm(sim.object_poses_robot()[k][0] - start))


# --- eq 14 -------------------------------------------------------------------------------------
def _tool_body_y(sim):
    body = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_BODY, "tool")
    return sim.data.xmat[body].reshape(3, 3)[:, 1]


@pytest.mark.parametrize("shoulder, elbow", [(0.3, -0.4), (-0.5, 0.2), (0.1, -2.9)])
def test_tool_angle_closes_the_fingers_along_the_grasp(shoulder, elbow):
    """Eq 14 with the true axis: the fingers then close exactly along the wanted direction."""
    sim = SimRig(RIG, seed=3, profile="ideal", objects=0, targets=0)
    sim.robot.move_joints({"shoulder": shoulder, "elbow": elbow})
    T = sim.T_cam_robot
    marker = T[:3, :3] @ sim.marker_center_robot() + T[:3, 3]
    elbow_sign = math.copysign(1.0, sim.robot.logical["elbow"])
    for wanted in (0.2, 1.0, 2.5, -0.7):
        closing_robot = np.array([math.cos(wanted), math.sin(wanted), 0.0])
        angle = scara_tool_angle(T[:3, 2], T[:3, 3], marker, T[:3, :3] @ closing_robot,
                                 0.3, 0.3, elbow_sign)
        assert 0.0 <= angle <= math.pi
        sim.robot.rotate_tool(angle)
        assert abs(_tool_body_y(sim) @ closing_robot) > 0.9999


@settings(max_examples=100, deadline=None)
@given(shoulder=st.floats(-2.0, 2.0), elbow=st.floats(0.2, 2.9), sign=st.sampled_from([-1, 1]),
       wanted=st.floats(-math.pi, math.pi), tilt=st.floats(0.0, 0.5))
def test_tool_angle_geometry(shoulder, elbow, sign, wanted, tilt):
    """Any arm pose and camera rotation: y_M turned by q4 is along the closing direction."""
    a1, a2 = 0.3, 0.3
    elbow *= sign
    R = np.array([[1, 0, 0], [0, math.cos(tilt), -math.sin(tilt)],
                  [0, math.sin(tilt), math.cos(tilt)]])          # R_cam_robot
    t = np.array([0.05, -0.1, 1.0])
    wrist = np.array([a1 * math.cos(shoulder) + a2 * math.cos(shoulder + elbow),
                      a1 * math.sin(shoulder) + a2 * math.sin(shoulder + elbow), 0.4])
    link2 = shoulder + elbow
    closing = np.array([math.cos(wanted), math.sin(wanted), 0.0])
    angle = scara_tool_angle(R[:, 2], t, R @ wrist + t, R @ closing, a1, a2, sign)
    fingers = np.array([-math.sin(link2 + angle), math.cos(link2 + angle), 0.0])
    assert 0.0 <= angle <= math.pi
    assert abs(fingers @ closing) == pytest.approx(1.0, abs=1e-9)


def test_tool_angle_refuses_a_marker_out_of_reach():
    with pytest.raises(OutOfReachError, match="out of the arm's reach"):
        scara_tool_angle(np.array([0, 0, 1.0]), np.zeros(3), np.array([0.7, 0, 0]),
                         np.array([1.0, 0, 0]), 0.3, 0.3, 1.0)


# --- whole runs ---------------------------------------------------------------------------------
def test_run_places_every_object_on_its_target(tmp_path):
    sim, run = _run(tmp_path, objects=2, targets=2, seed=0)
    assert len(run.picks) == 2 and not run.stopped
    for pick in run.picks:
        assert pick.grasped and pick.placed and pick.attempts == 1
        assert pick.final_error_mm <= 1.0 and pick.servo_iterations >= 1
        assert 0 <= pick.tool_angle_deg <= 180
    # Truth: each object stands on the target it was assigned, upright.
    used = sorted(p.target_marker for p in run.picks)
    assert used == [1, 2]
    for marker_id in used:
        distances = [_distance_to_target_mm(sim, k, marker_id) for k in range(2)]
        assert min(distances) < 15
    for _, rotation in sim.object_poses_robot():
        assert rotation[2, 2] > math.cos(math.radians(5))
    folder = tmp_path / "run"
    report = json.loads((folder / "run.json").read_text())
    assert set(report) >= {"calibration", "picks"}
    assert set(report["picks"][0]) >= {"object", "servo_iterations", "final_error_mm",
                                       "grasped", "placed"}
    assert (folder / "calibration.json").exists() and (folder / "log.txt").stat().st_size
    assert (folder / "frames" / "camera.json").exists()
    assert list((folder / "frames" / "color").glob("*.png"))
    assert list((folder / "overlays").glob("*.png"))


class SlippingGripper:
    """A gripper whose first ``slips`` closings do not happen (a fault to recover from)."""

    def __init__(self, robot, slips):
        self.robot, self.slips = robot, slips

    @property
    def logical(self):
        return self.robot.logical

    def set_gripper(self, width):
        if width == 0.0 and self.slips > 0:
            self.slips -= 1
            return
        self.robot.set_gripper(width)

    def __getattr__(self, name):
        return getattr(self.robot, name)


@pytest.mark.parametrize("slips, grasped", [(1, True), (2, False)])
def test_vision_sees_a_failed_grasp_and_retries_once(tmp_path, slips, grasped):
    box = SceneObject("box", xy=(0.42, 0.05), size=(0.05, 0.07, 0.07), yaw=0.3)
    sim = SimRig(RIG, seed=1, objects=[box], targets=[TargetMarker(1, (0.38, -0.2))])
    robot = SlippingGripper(sim.robot, slips)
    run = GraspRun(OpenRig(RIG, robot, sim.camera, sim), tmp_path / "run", seed=1)
    run.calibrate()
    run.run()
    pick = run.picks[0]
    assert pick.attempts == 2 and pick.grasped is grasped and pick.placed is grasped
    if not grasped:
        assert "still on the table after 2 attempts" in pick.reason
        assert _distance_to_target_mm(sim, 0, 1) > 100
    else:
        assert _distance_to_target_mm(sim, 0, 1) < 15


def test_objects_too_wide_or_out_of_reach_are_not_attempted(tmp_path):
    wide = SceneObject("box", xy=(0.40, 0.10), size=(0.095, 0.13, 0.06), yaw=0.0)
    far = SceneObject("cylinder", xy=(0.64, -0.10), size=(0.05, 0.05, 0.07))
    sim = SimRig(RIG, seed=2, objects=[wide, far], targets=[TargetMarker(1, (0.36, -0.2))])
    start = [c.copy() for c, _ in sim.object_poses_robot()]
    run = GraspRun(OpenRig(RIG, sim.robot, sim.camera, sim), tmp_path / "run", seed=2)
    run.calibrate()
    run.run()
    reasons = sorted(p.reason for p in run.picks)
    assert len(reasons) == 2 and not any(p.grasped for p in run.picks)
    assert "outside the workspace" in reasons[0] or "outside the workspace" in reasons[1]
    assert any("wider than the gripper" in r for r in reasons)
    assert all(p.servo_iterations == 0 for p in run.picks)
    for k in range(2):
        assert _object_moved_mm(sim, k, start[k]) < 2


class CoveredCamera:
    """A camera whose colour goes dark once ``covered`` (a hand over the marker, the lights
    out): depth still shows the table, but no marker can be seen."""

    def __init__(self, camera):
        self.camera, self.covered = camera, False

    def read(self):
        frame = self.camera.read()
        return replace(frame, color=np.zeros_like(frame.color)) if self.covered else frame

    def __getattr__(self, name):
        return getattr(self.camera, name)


def test_a_marker_lost_while_servoing_stops_the_robot(tmp_path):
    sim = SimRig(RIG, seed=0, objects=1, targets=1)
    camera = CoveredCamera(sim.camera)

    def cover_when_servoing(message):
        camera.covered = camera.covered or "servo above" in message

    run = GraspRun(OpenRig(RIG, sim.robot, camera, sim), tmp_path / "run", seed=0,
                   progress=cover_when_servoing)
    run.calibrate()
    run.run()
    run.close()
    assert "not seen" in run.stopped and sim.arm.halted
    assert json.loads((tmp_path / "run" / "run.json").read_text())["stopped"] == {
        "reason": run.stopped}
    assert run.picks[0].reason == run.stopped and not run.picks[0].grasped


def test_a_lost_serial_link_stops_the_run_and_keeps_the_record(tmp_path):
    from drivers.robots.marlin import MarlinRobot
    from drivers.sim.firmware import FakeMarlin

    sim = SimRig(RIG, seed=0, objects=1, targets=1)
    with FakeMarlin(sim.arm, time_scale=0, boot_delay_s=0.05) as firmware, \
            MarlinRobot(RIG, firmware.port, banner_quiet_s=0.05, timeout_s=2) as robot:
        run = GraspRun(OpenRig(RIG, robot, sim.camera, sim), tmp_path / "run", seed=0)
        run.calibrate()
        firmware.close()                     # the USB cable is pulled
        run.run()
        run.close()
    assert run.stopped and not any(p.placed for p in run.picks)
    assert (tmp_path / "run" / "calibration.json").exists()
    assert "stopped" in (tmp_path / "run" / "log.txt").read_text()


# --- the command --------------------------------------------------------------------------------
def test_run_command_json_and_exit_codes(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["run", "--seed", "0", "--objects", "1", "--out", str(out), "--json",
                 "--quiet"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["calibration"]["status"] == "calibrated"
    assert report["picks"][0]["placed"] is True
    # A non-empty run folder is not overwritten unasked; bad options exit 2.
    assert main(["run", "--out", str(out)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["run", "--objects", "6", "--out", str(tmp_path / "x")]) == 2
    assert main(["run", "--rig", "vicra", "--out", str(tmp_path / "y")]) == 2
    assert "--port" in capsys.readouterr().err
    # A valid stored calibration is loaded instead of calibrating again.
    stored = tmp_path / "cal.json"
    assert main(["run", "--objects", "1", "--calibration", str(stored), "--out",
                 str(tmp_path / "a"), "--json", "--quiet"]) == 0
    capsys.readouterr()
    assert main(["run", "--objects", "1", "--calibration", str(stored), "--out",
                 str(tmp_path / "b"), "--json", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out)["calibration"]["status"] == "loaded"


def test_grasp_experiment_reports_the_contract(tmp_path):
    """One set of two grasps: the contract's keys, and each success is the truth's."""
    from pointgrasp.apps.experiments import grasp_experiment, plot_outcomes

    report = grasp_experiment(trials=2, seed=3, per_set=2, folder=tmp_path / "sets")
    assert set(report) >= {"trials", "successes", "success_rate", "failures"}
    assert report["trials"] == 2
    assert report["successes"] + len(report["failures"]) == 2
    assert all("reason" in f for f in report["failures"])
    assert (tmp_path / "sets" / "set00" / "run.json").exists()
    plot_outcomes(report, tmp_path / "outcomes.png")
    assert (tmp_path / "outcomes.png").stat().st_size > 1000


def test_overwrite_removes_only_a_runs_own_files(tmp_path, capsys):
    """``--overwrite`` on a folder with a file no run wrote: exit 2 naming it, nothing lost."""
    from drivers.files import OwnedFolder

    out = tmp_path / "r"
    OwnedFolder(out).write(out / "log.txt", b"an earlier run\n")
    OwnedFolder(out).write_json(out / "run.json", {"picks": []})
    (out / "notes.txt").write_text("mine")
    assert main(["run", "--out", str(out), "--overwrite", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "notes.txt" in err and len(err.strip().splitlines()) == 1
    assert (out / "notes.txt").read_text() == "mine"
    assert (out / "log.txt").read_text() == "an earlier run\n"
    # A folder of a run's files only is replaced: old files go, new ones are listed.
    (out / "notes.txt").unlink()
    assert main(["run", "--objects", "1", "--out", str(out), "--overwrite", "--quiet"]) == 0
    assert "an earlier run" not in (out / "log.txt").read_text()
    assert OwnedFolder(out).foreign() == []
    assert json.loads((out / "run.json").read_text())["stopped"] is None


def test_sigterm_stops_the_arm_and_keeps_the_record(tmp_path):
    """SIGTERM mid-run: the arm is stopped, run.json says why, exit 1."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "pointgrasp.cli", "run", "--objects", "1",
                                "--seed", "0", "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    log = out / "log.txt"
    while time.monotonic() < deadline and "calibrating" not in \
            (log.read_text() if log.exists() else ""):
        time.sleep(0.02)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 1, err
    assert "Traceback" not in err and "stopped by SIGTERM" in err
    report = json.loads((out / "run.json").read_text())
    assert report["stopped"] == {"reason": "SIGTERM"}
    assert "stopped: SIGTERM" in log.read_text()
