"""The simulated rig against its own ground truth: rendering, markers, steppers, gripper."""

from __future__ import annotations

import copy
import hashlib
import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import mujoco
import numpy as np
import pytest
import yaml
from scipy.optimize import fsolve

from drivers.rigs import rig_path
from drivers.rigs.kinematics import tool_tip
from drivers.robots.base import JointLimitError, Robot
from drivers.sim import (
    SIZE_CLASSES,
    ErrorProfile,
    RigError,
    SceneObject,
    SimHaltedError,
    SimRig,
    TargetMarker,
    load_rig,
    parse_rig,
)
from drivers.sim.stepper import play

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def vicra():
    return load_rig("vicra")


@pytest.fixture(scope="module")
def dobot():
    return load_rig("dobot")


def raw_rig(name: str) -> dict:
    return yaml.safe_load(rig_path(name).read_text())


def detect(frame, dictionary="DICT_4X4_50"):
    aruco = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    detector = cv2.aruco.ArucoDetector(aruco, cv2.aruco.DetectorParameters())
    corners, ids, _ = detector.detectMarkers(cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY))
    return {} if ids is None else {int(i): c[0] for i, c in zip(ids.ravel(), corners,
                                                                 strict=True)}


def true_corners_px(sim: SimRig, geom: str, size: float) -> np.ndarray:
    """Projected corners (4, 2) of a marker geom in ArUco's order, with the true intrinsics."""
    gid = mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_GEOM, geom)
    center = sim.data.geom_xpos[gid]
    R = sim.data.geom_xmat[gid].reshape(3, 3)
    top = center + R[:, 2] * sim.model.geom_size[gid][2]
    half = size / 2
    corners = [top + R[:, 0] * a * half + R[:, 1] * b * half
               for a, b in ((-1, 1), (1, 1), (1, -1), (-1, -1))]
    T = sim.T_cam_robot
    points = np.array(corners) @ T[:3, :3].T + T[:3, 3]
    return sim.true_intrinsics().project(points)


# --- rig files ---------------------------------------------------------------------------------
def test_both_rigs_load_in_si_units(vicra, dobot):
    assert vicra.kind == "scara" and dobot.kind == "dobot"
    assert vicra.links["a1"] == pytest.approx(0.3)
    shoulder = vicra.joint("shoulder")
    assert shoulder.backlash == pytest.approx(math.radians(0.25))
    assert shoulder.steps_per_unit == pytest.approx(44.444 * 180 / math.pi)
    assert vicra.joint("z").unit == "m" and vicra.joint("z").limits[1] == pytest.approx(0.55)
    assert dobot.links["rear_arm"] == pytest.approx(0.135)


@pytest.mark.parametrize("path, value, field", [
    (("links_mm", "a1"), -300, "links_mm.a1"),
    (("joints", "elbow", "steps_per_unit"), 0, "joints.elbow.steps_per_unit"),
    (("joints", "z", "limits"), [100, 50], "joints.z.limits"),
    (("joints", "shoulder", "start"), 170, "joints.shoulder.start"),
    (("marker", "size_mm"), "big", "marker.size_mm"),
    (("marker", "dictionary"), "DICT_9X9_1", "marker.dictionary"),
    (("camera", "position_mm"), [-30, 0, 4000], "camera.position_mm/pan_deg/tilt_deg"),
    (("camera", "tilt_deg"), -30, "camera.position_mm/pan_deg/tilt_deg"),
    (("camera", "pan_deg"), 180, "camera.position_mm/pan_deg/tilt_deg"),
    (("joints", "shoulder", "unit"), "mm", "joints.shoulder.unit"),
    (("marker", "id"), 48, "marker.id"),
    (("marker", "dictionary"), "CORNER_REFINE_NONE", "marker.dictionary"),
    (("tool", "limits_deg"), [-360, 360], "tool.limits_deg"),
    (("workspace", "radius_mm"), [280, 900], "workspace.radius_mm"),
])
def test_impossible_values_name_their_field(path, value, field):
    raw = raw_rig("vicra")
    node = raw
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    with pytest.raises(RigError, match=f"vicra.yaml: {field}:"):
        parse_rig(raw, source="vicra.yaml")


def test_missing_value_names_its_field():
    raw = raw_rig("dobot")
    del raw["joints"]["forearm"]["backlash"]
    with pytest.raises(RigError, match=r"^dobot.yaml: joints.forearm.backlash: missing$"):
        parse_rig(raw, source="dobot.yaml")


def test_bad_rig_file_is_one_line_exit_2(tmp_path):
    raw = raw_rig("vicra")
    raw["links_mm"]["a2"] = -1
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(raw))
    for rig in (str(bad), "no-such-rig"):
        result = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "record", "--rig", rig,
                                 "--out", str(tmp_path / "out"), "--frames", "1"],
                                capture_output=True, text=True, cwd=REPO)
        assert result.returncode == 2
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert "Traceback" not in result.stderr
    assert "links_mm.a2" in subprocess.run(
        [sys.executable, "-m", "pointgrasp.cli", "record", "--rig", str(bad), "--out",
         str(tmp_path / "out")], capture_output=True, text=True, cwd=REPO).stderr


# --- rendering ---------------------------------------------------------------------------------
def test_frames_carry_the_nominal_intrinsics(vicra):
    sim = SimRig(vicra, seed=0)
    frame = sim.camera.read()
    assert frame.color.shape == (480, 640, 3) and frame.depth.dtype == np.float32
    assert frame.intrinsics.horizontal_fov_deg == pytest.approx(60.0)
    # ... while the renders use the true ones, a little off.
    assert sim.true_intrinsics().fx != pytest.approx(frame.intrinsics.fx, abs=1e-6)
    assert (frame.id, sim.camera.read().id) == ("000000", "000001")
    sim.close()


def table_depth(sim: SimRig, intrinsics) -> np.ndarray:
    """Analytic depth (H, W) of the true table plane along each pixel's ray (inf if missed)."""
    normal_r, offset_r = sim.table_plane_robot()
    T = sim.T_cam_robot
    normal = T[:3, :3] @ normal_r
    offset = offset_r - normal @ T[:3, 3]
    k = intrinsics
    v, u = np.mgrid[0:k.height, 0:k.width]
    rays = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], axis=-1)
    return -offset / (rays @ normal)


def table_pixels(sim: SimRig, frame, margin_px: int = 6) -> np.ndarray:
    """Mask of pixels that see the bare table top, away from edges (from a segmentation render)."""
    expected = table_depth(sim, sim.true_intrinsics())
    mask = np.abs(frame.depth - expected) < 0.004
    return cv2.erode(mask.astype(np.uint8), np.ones((2 * margin_px + 1,) * 2)).astype(bool)


def test_ideal_depth_is_the_true_plane(vicra):
    sim = SimRig(vicra, seed=4, profile="ideal", objects=2, targets=0)
    frame = sim.camera.read()
    expected = table_depth(sim, sim.true_intrinsics())
    mask = table_pixels(sim, frame)
    assert mask.mean() > 0.3
    assert np.abs(frame.depth[mask] - expected[mask]).max() < 5e-4


def test_noisy_depth_of_a_plane_follows_the_noise_model(vicra):
    profile = replace(ErrorProfile.ideal(), depth_noise=True)
    sim = SimRig(vicra, seed=5, profile=profile, objects=0, targets=0)
    clean = SimRig(vicra, seed=5, profile="ideal", objects=0, targets=0)
    frame = sim.camera.read()
    mask = table_pixels(clean, clean.camera.read()) & (frame.depth > 0)
    expected = table_depth(sim, sim.true_intrinsics())[mask]
    residual = frame.depth[mask] - expected
    sigma = sim.camera.noise.sigma(expected)
    # Quantisation of the disparity to 1/8 px adds (step^2 / 12) to the variance.
    fb = sim.camera.intrinsics.fx * sim.camera.noise.baseline
    step = expected ** 2 / fb / sim.camera.noise.disparity_subpixel
    normalised = residual / np.sqrt(sigma ** 2 + step ** 2 / 12)
    assert abs(np.mean(residual)) < 3e-4
    assert 0.9 < np.std(normalised) < 1.1


def test_realistic_depth_has_the_drawn_scale_error(vicra):
    sim = SimRig(vicra, seed=6, profile="realistic", objects=0, targets=0)
    assert 0.01 <= abs(sim.errors.depth_scale - 1) <= 0.02
    clean = SimRig(vicra, seed=6, profile="ideal", objects=0, targets=0)
    frame = sim.camera.read()
    mask = table_pixels(clean, clean.camera.read()) & (frame.depth > 0)
    expected = table_depth(sim, sim.true_intrinsics())
    ratio = np.median(frame.depth[mask] / expected[mask])
    # The radial bend adds at most depth_radial at the corners on top of the scale.
    assert ratio == pytest.approx(sim.errors.depth_scale, abs=sim.errors.depth_radial + 1e-3)


@pytest.mark.parametrize("name", ["vicra", "dobot"])
@pytest.mark.parametrize("profile", ["ideal", "realistic"])
def test_markers_are_detected_at_their_true_corners(name, profile):
    sim = SimRig(load_rig(name), seed=2, profile=profile, objects=0,
                 targets=[TargetMarker(7, (0.36, -0.12) if name == "vicra" else (0.2, -0.1))])
    found = detect(sim.camera.read())
    marker = sim.rig.marker
    expected = {marker.id: true_corners_px(sim, "end_marker",
                                           marker.size * sim.errors.marker_scale),
                7: true_corners_px(sim, "target7", 0.05 * sim.errors.marker_scale)}
    for marker_id, corners in expected.items():
        assert marker_id in found, f"marker {marker_id} not detected"
        assert np.abs(found[marker_id] - corners).max() <= 1.5


# --- steppers, through the Robot protocol --------------------------------------------------------
def test_play_operator():
    assert play(0.0, 0.1, 0.2) == 0.0          # inside the play: the joint stays
    assert play(0.0, 0.3, 0.2) == pytest.approx(0.2)
    assert play(0.2, 0.1, 0.2) == pytest.approx(0.2)
    assert play(0.2, -0.2, 0.2) == pytest.approx(-0.1)


def marker_px(sim: SimRig) -> np.ndarray:
    return detect(sim.camera.read())[sim.rig.marker.id].mean(axis=0)


def test_backlash_shows_on_every_reversal(vicra):
    profile = replace(ErrorProfile.ideal(), backlash=True)
    sim = SimRig(vicra, seed=1, profile=profile, objects=0, targets=0)
    robot = sim.robot
    assert isinstance(robot, Robot)
    step = math.radians(6)
    robot.move_joints({"elbow": step})             # take up the play in + direction
    moves, pixels = [], []
    for sign in (1, -1, 1, -1):
        before, px_before = sim.joint_positions()["elbow"], marker_px(sim)
        robot.move_joints({"elbow": sign * step})
        moves.append(sign * (sim.joint_positions()["elbow"] - before))
        pixels.append(np.linalg.norm(marker_px(sim) - px_before))
    backlash = vicra.joint("elbow").backlash
    # The first move continues in the same direction; each reversal loses the play.
    assert moves[0] == pytest.approx(step, abs=5e-4)
    for moved in moves[1:]:
        assert moved == pytest.approx(step - backlash, abs=5e-4)
    # ... and the camera sees it: reversals move the marker ~4 % less.
    assert np.mean(pixels[1:]) < pixels[0] * (1 - 0.5 * backlash / step)


def test_too_fast_moves_lose_steps(vicra):
    profile = replace(ErrorProfile.ideal(), lost_steps=True)
    sim = SimRig(vicra, seed=1, profile=profile, objects=0, targets=0)
    before, px_before = sim.joint_positions()["shoulder"], marker_px(sim)
    sim.robot.move_joints({"shoulder": math.radians(-10)}, speed=0.5)
    slow = sim.joint_positions()["shoulder"] - before
    px_slow = np.linalg.norm(marker_px(sim) - px_before)
    assert slow == pytest.approx(math.radians(-10), abs=5e-4)
    assert sim.lost_steps()["shoulder"] == 0
    before, px_before = sim.joint_positions()["shoulder"], marker_px(sim)
    sim.robot.move_joints({"shoulder": math.radians(-10)}, speed=1.6)
    fast = sim.joint_positions()["shoulder"] - before
    lost = sim.lost_steps()["shoulder"]
    assert lost < 0          # signed like the move: the motor fell short
    assert fast == pytest.approx(math.radians(-10) - lost * vicra.joint("shoulder").step,
                                 abs=5e-4)
    assert np.linalg.norm(marker_px(sim) - px_before) < 0.8 * px_slow


def test_an_overloaded_joint_slips(vicra):
    """Driving the tool down onto a wide box stalls the vertical joint: its motor slips."""
    profile = replace(ErrorProfile.ideal(), lost_steps=True)
    tip = tool_tip(vicra, vicra.start)
    block = SceneObject("box", (tip[0], tip[1]), (0.2, 0.2, 0.1))
    sim = SimRig(vicra, seed=1, profile=profile, objects=[block], targets=0)
    sim.robot.move_joints({"z": 0.03 - tip[2]}, speed=0.5)
    assert sim.joint_positions()["z"] > 0.095          # the box stops the tool
    assert sim.lost_steps()["z"] < 0                   # the motor slipped, unreported
    assert sim.robot.logical["z"] == pytest.approx(0.03)


def test_unknown_start_differs_from_what_firmware_believes(vicra):
    realistic = SimRig(vicra, seed=3, objects=0, targets=0)
    ideal = SimRig(vicra, seed=3, profile="ideal", objects=0, targets=0)
    start = vicra.start
    assert ideal.joint_positions()["shoulder"] == pytest.approx(start["shoulder"], abs=1e-3)
    offsets = [abs(realistic.joint_positions()[j] - start[j]) for j in ("shoulder", "elbow")]
    assert max(offsets) > math.radians(0.5)


def test_moves_past_a_limit_are_refused_not_clipped(vicra):
    sim = SimRig(vicra, seed=0, profile="ideal", objects=0, targets=0)
    before = sim.joint_positions()
    with pytest.raises(JointLimitError, match="shoulder would reach 130.00 deg"):
        sim.robot.move_joints({"shoulder": math.radians(130), "elbow": 0.1})
    assert sim.joint_positions() == pytest.approx(before)
    sim.robot.move_joints({"shoulder": math.radians(120)})   # exactly at the limit is fine


def test_stop_halts_the_arm(vicra):
    sim = SimRig(vicra, seed=0, profile="ideal", objects=0, targets=0)
    sim.robot.stop()
    with pytest.raises(SimHaltedError):
        sim.robot.move_joints({"z": 0.01})


# --- gripper -----------------------------------------------------------------------------------
def dobot_lower(rig, tip_height: float) -> dict[str, float]:
    """Rear-arm and forearm changes that lower the Dobot's tip, keeping its reach (nominal IK)."""
    start = rig.start
    reach = np.hypot(*tool_tip(rig, start)[:2])

    def residual(angles):
        q = dict(start, rear_arm=angles[0], forearm=angles[1])
        tip = tool_tip(rig, q)
        return [np.hypot(*tip[:2]) - reach, tip[2] - tip_height]

    rear, fore = fsolve(residual, [start["rear_arm"], start["forearm"]])
    return {"rear_arm": rear - start["rear_arm"], "forearm": fore - start["forearm"]}


@pytest.mark.parametrize("name", ["vicra", "dobot"])
@pytest.mark.parametrize("size_class", list(SIZE_CLASSES))
def test_gripper_lifts_a_box_of_each_size(name, size_class):
    rig = load_rig(name)
    low, high = SIZE_CLASSES[size_class]
    width = (low + high) / 2 * rig.gripper_max_width
    height = rig.finger_length * 1.2
    tip = tool_tip(rig, rig.start)
    probe = SimRig(rig, seed=0, profile="ideal", objects=0, targets=0)
    wrist = probe.data.xmat[mujoco.mj_name2id(probe.model, mujoco.mjtObj.mjOBJ_BODY,
                                              "wrist")].reshape(3, 3)
    yaw = math.atan2(wrist[1, 1], wrist[0, 1])      # the fingers close along the wrist's y
    box = SceneObject("box", (tip[0], tip[1]), (width, 1.3 * width, height), yaw)
    sim = SimRig(rig, seed=0, profile="ideal", objects=[box], targets=0)
    z_before = sim.object_poses_robot()[0][0][2]
    grasp_height = height - 0.8 * rig.finger_length
    if name == "vicra":
        down = {"z": grasp_height - tip[2]}
    else:
        down = dobot_lower(rig, grasp_height)
    sim.robot.move_joints(down, speed=0.3)
    sim.robot.set_gripper(0.0)
    sim.robot.move_joints({k: -v for k, v in down.items()}, speed=0.3)
    lifted = sim.object_poses_robot()[0][0][2] - z_before
    assert lifted == pytest.approx(tip[2] - grasp_height, abs=0.01)
    sim.robot.set_gripper(rig.gripper_max_width)
    sim._advance(1.0)
    assert sim.object_poses_robot()[0][0][2] - z_before < 0.005   # released, it falls back


# --- determinism and truth -----------------------------------------------------------------------
RUN = """
import hashlib, json, math
from drivers.sim import SimRig, load_rig
sim = SimRig(load_rig("vicra"), seed={seed})
sim.robot.move_joints({{"shoulder": math.radians(5), "z": -0.02}}, speed=1.5)
frame = sim.camera.read()
digest = hashlib.sha256(frame.color.tobytes() + frame.depth.tobytes()).hexdigest()
print(json.dumps([digest, sim.joint_positions(), sim.lost_steps()]))
"""


def test_same_seed_same_run_in_two_processes():
    def run(seed):
        out = subprocess.run([sys.executable, "-c", RUN.format(seed=seed)], capture_output=True,
                             text=True, cwd=REPO, check=True).stdout
        return json.loads(out)

    first, second, other = run(11), run(11), run(12)
    assert first == second
    assert other[0] != first[0]


def test_truth_matches_the_contract(vicra):
    sim = SimRig(vicra, seed=8, objects=3, targets=2)
    truth = sim.truth()
    normal = np.array(truth["plane"]["normal"])
    assert np.linalg.norm(normal) == pytest.approx(1.0)
    assert truth["plane"]["offset"] > 0 and normal[2] < 0      # toward the camera
    for obj in truth["objects"]:
        center = np.array(obj["center"])
        assert obj["shape"] in ("box", "cylinder")
        # Each object stands on the table: its centre lies half its height above the plane.
        assert normal @ center + truth["plane"]["offset"] == pytest.approx(obj["size"][2] / 2,
                                                                           abs=2e-3)
        R = np.array(obj["rotation"])
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert {m["id"] for m in truth["markers"]} == {0, 1, 2}
    assert all(m["dictionary"] == "DICT_4X4_50" for m in truth["markers"])
    assert json.loads(json.dumps(truth)) == truth


def test_realistic_draws_each_systematic_error(vicra):
    errors = SimRig(vicra, seed=9, objects=0, targets=0).errors
    assert 0.01 <= abs(errors.marker_scale - 1) <= 0.03
    assert math.radians(0.3) <= errors.table_tilt <= math.radians(0.6)
    assert abs(errors.focal_scale - 1) <= 0.01 and errors.depth_radial > 0
    ideal = SimRig(vicra, seed=9, profile="ideal", objects=0, targets=0).errors
    assert (ideal.marker_scale, ideal.depth_scale, ideal.table_tilt) == (1.0, 1.0, 0.0)


def test_camera_pose_can_change_between_calibrations(vicra):
    sim = SimRig(vicra, seed=0, profile="ideal", objects=0, targets=0)
    before = sim.truth()["markers"][0]["center"]
    sim.set_camera_pose(sim.rig.camera.pan + math.radians(3), sim.rig.camera.tilt)
    after = sim.truth()["markers"][0]["center"]
    assert np.linalg.norm(np.subtract(after, before)) > 0.01
    assert detect(sim.camera.read())   # still in view


def test_moves_smaller_than_a_step_add_up(vicra):
    sim = SimRig(vicra, seed=0, profile="ideal", objects=0, targets=0)
    step = vicra.joint("shoulder").step
    before = sim.joint_positions()["shoulder"]
    for _ in range(10):
        sim.robot.move_joints({"shoulder": 0.4 * step})
    assert sim.arm.rig is vicra
    assert sim.steppers[0].steps_sent == 4
    assert sim.joint_positions()["shoulder"] - before == pytest.approx(4 * step, abs=2e-4)


def test_record_writes_dataset_and_truth(tmp_path):
    out = tmp_path / "sim"
    result = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "record", "--camera", "sim",
                             "--seed", "3", "--frames", "2", "--out", str(out), "--json"],
                            capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["frames"] == 2
    truth = json.loads((out / "truth.json").read_text())["frames"]
    assert sorted(truth) == ["000000", "000001"]
    assert sorted(p.name for p in (out / "color").iterdir()) == ["000000.png", "000001.png"]
    perceived = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "perceive", str(out),
                                "--json"], capture_output=True, text=True, cwd=REPO, check=True)
    found = 0
    for frame in json.loads(perceived.stdout)["frames"]:
        expected = truth[frame["id"]]
        angle = math.degrees(math.acos(min(1.0, np.dot(frame["plane"]["normal"],
                                                         expected["plane"]["normal"]))))
        assert angle < 1.5
        # Visible objects are found (the arm's links may add more); the realistic
        # profile's 1-2 % depth scale error alone moves centres by up to 2 cm.
        for obj in expected["objects"]:
            if obj["visible_px"] >= 800:
                assert min(np.linalg.norm(np.subtract(o["center"], obj["center"]))
                           for o in frame["objects"]) < 0.05
                found += 1
        assert max(m["visible_px"] for m in expected["markers"]) >= 300
        assert [m["on"] for m in expected["markers"]] == ["arm", "table"]
    assert found >= 3
    again = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "record", "--seed", "3",
                            "--frames", "1", "--out", str(out)], capture_output=True, text=True,
                           cwd=REPO)
    assert again.returncode == 2 and "not empty" in again.stderr


def test_deepcopy_free_profiles_are_frozen():
    profile = ErrorProfile.realistic()
    with pytest.raises(AttributeError):
        profile.depth_noise = False
    assert copy.copy(profile) == profile
    assert hashlib.sha256(repr(ErrorProfile.ideal()).encode()).hexdigest()


def test_visibility_counts_what_the_arm_hides(vicra):
    # At the start pose link 1 runs along x, 0.44 m up: from the camera it hides the
    # table around (0.3, 0).
    hidden, open_ = TargetMarker(3, (0.3, 0.0)), TargetMarker(4, (0.4, -0.15))
    sim = SimRig(vicra, seed=0, profile="ideal", objects=0, targets=[hidden, open_])
    visible = sim.visible_pixels()
    assert visible["target4"] > 500
    assert visible["target3"] < 0.2 * visible["target4"]
    assert set(detect(sim.camera.read())) == {0, 4}


def test_streamed_slices_make_one_continuous_motion(dobot):
    sim = SimRig(dobot, seed=0, profile="ideal", objects=0, targets=0)
    before, start_time = sim.joint_positions()["base"], sim.time_s
    per_slice = 20                                  # microsteps per 20 ms slice
    for index in range(50):
        sim.arm.move_steps({"base": per_slice}, 0.02, ramp=0.0, settle=index == 49)
    assert sim.time_s - start_time == pytest.approx(1.0 + 0.15, abs=0.01)
    moved = sim.joint_positions()["base"] - before
    assert moved == pytest.approx(50 * per_slice * dobot.joint("base").step, abs=3e-4)
    with pytest.raises(ValueError, match="ramp"):
        sim.arm.move_steps({"base": 1}, 0.02, ramp=0.7)
