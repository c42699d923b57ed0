"""Marker measurement, fusion, tracking and sensor-noise calibration against known truth."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from calibration.sensor import (
    SensorCalibrationError,
    depth_deviations,
    fit_line_odr,
    sigma_depth_from_plane,
    sigma_rgb_from_line,
)
from drivers.frames import RGBDFrame
from drivers.sim import ErrorProfile, SimRig, TargetMarker, load_rig
from pointgrasp.errors import ParameterError
from pointgrasp.markers.detection import (
    FUSED,
    R_BOARD_MARKER,
    RGB_ONLY,
    MarkerDetector,
    MarkerMeasurement,
)
from pointgrasp.markers.noise_calibration import calibrate_noise
from pointgrasp.markers.tracker import MarkerTracker
from tests.conftest import realdata

REPO = Path(__file__).resolve().parents[2]
NOISE_ONLY = replace(ErrorProfile.ideal(), depth_noise=True, color_noise=2.5, blur_sigma=0.6)
TARGET_XY = (0.42, -0.12)


def rig_looking_at(distance: float, tilt_deg: float = 60.0):
    """The VICRA rig with its camera ``distance`` (m) from the point TARGET_XY on the table."""
    rig = load_rig("vicra")
    tilt = math.radians(tilt_deg)
    view = np.array([math.cos(tilt), 0.0, -math.sin(tilt)])
    position = np.array([*TARGET_XY, 0.0]) - distance * view
    return replace(rig, camera=replace(rig.camera, position=tuple(position), tilt=tilt, pan=0.0))


def target_sim(distance: float, profile=NOISE_ONLY, seed: int = 1) -> SimRig:
    return SimRig(rig_looking_at(distance), seed=seed, profile=profile, objects=0,
                  targets=[TargetMarker(5, TARGET_XY, 0.3, size=0.05)])


def true_center(sim: SimRig, marker_id: int) -> np.ndarray:
    return np.array(next(m["center"] for m in sim.truth()["markers"] if m["id"] == marker_id))


DETECTOR = MarkerDetector("DICT_4X4_50", size=0.04, sizes={5: 0.05})
CONTOUR_DETECTOR = MarkerDetector("DICT_4X4_50", size=0.04, sizes={5: 0.05}, refine="subpix")
"""OpenCV's corners, whose z is biased far by the threshold: the fusion's own subject."""


# --- fusion ------------------------------------------------------------------------------------
@pytest.mark.parametrize("distance", [0.5, 1.0, 1.5])
def test_fusion_beats_aruco_alone_in_z(distance):
    sim = target_sim(distance)
    truth = true_center(sim, 5)
    assert truth[2] == pytest.approx(distance, abs=0.01)
    errors_rgb, errors_fused = [], []
    for _ in range(8):
        marker = CONTOUR_DETECTOR.measure(sim.camera.read()).markers[5]
        assert marker.status == FUSED
        errors_rgb.append(marker.position_rgb - truth)
        errors_fused.append(marker.position - truth)
    rms_rgb = np.sqrt(np.mean(np.square(errors_rgb), axis=0))
    rms_fused = np.sqrt(np.mean(np.square(errors_fused), axis=0))
    # OpenCV's z is far worse than its x and y (and biased far); fusion removes most of it.
    assert rms_rgb[2] > 10 * max(rms_rgb[0], rms_rgb[1])
    assert np.mean(errors_rgb, axis=0)[2] > 0
    assert rms_fused[2] < rms_rgb[2] / 3
    assert rms_fused[2] < 0.003
    # The reported sigma covers the fused error.
    assert np.all(np.abs(np.mean(errors_fused, axis=0)) < 3 * marker.sigma + 5e-4)


@pytest.mark.parametrize("distance", [0.5, 1.0, 1.5])
def test_fitted_edges_take_the_bias_out_of_arucos_z(distance):
    """On the simulated camera (noise, blur) the edge fit's z is 5-20x closer than OpenCV's."""
    sim = target_sim(distance)
    truth = true_center(sim, 5)
    frame = sim.camera.read()
    fitted = DETECTOR.measure(frame).markers[5].position_rgb - truth
    contour = CONTOUR_DETECTOR.measure(frame).markers[5].position_rgb - truth
    assert contour[2] > 0.002                              # OpenCV's: farther than it is
    assert abs(fitted[2]) < 0.3 * contour[2] and abs(fitted[2]) < 0.012, (fitted, contour)
    assert np.all(np.abs(fitted[:2]) < 0.001)


def test_fusion_follows_equations_1_and_2():
    sim = target_sim(1.0)
    frame = sim.camera.read()
    marker = DETECTOR.measure(frame).markers[5]
    k = frame.intrinsics
    z_rgb = marker.position_rgb[2]
    sigma_rgb = DETECTOR.noise.sigma_rgb(z_rgb, k.fx, 0.05)
    sigma_d = DETECTOR.noise.sigma_depth(marker.depth_z, marker.depth_pixels)
    z = (sigma_d ** 2 * z_rgb + sigma_rgb ** 2 * marker.depth_z) / (sigma_rgb ** 2 + sigma_d ** 2)
    np.testing.assert_allclose(marker.position, marker.position_rgb * z / z_rgb, rtol=1e-12)


def test_pose_faces_the_camera_and_the_table():
    sim = target_sim(1.0)
    marker = DETECTOR.measure(sim.camera.read()).markers[5]
    table_normal = np.array(sim.truth()["plane"]["normal"])
    # Lying on the table, the marker's z axis is the table normal (toward the camera).
    assert math.degrees(math.acos(marker.rotation[:, 2] @ table_normal)) < 5.0


def test_ippe_ambiguity_is_resolved_by_the_expected_normal():
    sim = target_sim(1.5)
    frame = sim.camera.read()
    normal = np.array(sim.truth()["plane"]["normal"])
    for expected in (normal, -normal):
        marker = DETECTOR.measure(frame, expected_normal=expected).markers[5]
        # The two IPPE solutions tilt opposite ways; the one nearer ``expected`` wins.
        other = DETECTOR.measure(frame, expected_normal=-expected).markers[5]
        assert marker.rotation[:, 2] @ expected >= other.rotation[:, 2] @ expected


# --- bad input ---------------------------------------------------------------------------------
def test_no_depth_gives_rgb_only():
    frame = target_sim(1.0).camera.read()
    for depth in (np.zeros_like(frame.depth), np.full_like(frame.depth, np.nan)):
        marker = DETECTOR.measure(replace(frame, depth=depth)).markers[5]
        assert marker.status == RGB_ONLY and marker.depth_z is None
        np.testing.assert_array_equal(marker.position, marker.position_rgb)
        assert marker.sigma[2] > 0.005                  # ArUco's sigma, not the fused one


def test_holes_around_the_centre_are_tolerated():
    frame = target_sim(1.0).camera.read()
    marker = DETECTOR.measure(frame).markers[5]
    u, v = np.rint(marker.corners.mean(axis=0)).astype(int)
    depth = frame.depth.copy()
    depth[v - 2:v + 3, u - 2:u + 3:2] = 0.0             # a comb of holes at the centre
    holed = DETECTOR.measure(replace(frame, depth=depth)).markers[5]
    assert holed.status == FUSED
    assert holed.position[2] == pytest.approx(marker.position[2], abs=0.002)


def test_no_marker_duplicates_and_border():
    frame = target_sim(1.0).camera.read()
    blank = replace(frame, color=np.full_like(frame.color, 200))
    result = DETECTOR.measure(blank)
    assert result.markers == {} and result.rejected == []
    marker = DETECTOR.measure(frame).markers[5]
    x0, y0 = np.floor(marker.corners.min(axis=0)).astype(int) - 8
    x1, y1 = np.ceil(marker.corners.max(axis=0)).astype(int) + 8
    patch = frame.color[y0:y1, x0:x1]
    doubled = frame.color.copy()
    doubled[y0:y1, x0 - 120:x1 - 120] = patch            # a second marker 5
    result = DETECTOR.measure(replace(frame, color=doubled))
    assert 5 not in result.markers and result.rejected == [(5, "2 markers with id 5 in view")]
    for shift in (8, 14):                                 # at the edge, and cut by it
        cut = np.full_like(frame.color, 200)
        h, w = patch.shape[:2]
        cut[:h, :w - shift] = patch[:, shift:]
        assert 5 not in DETECTOR.measure(replace(frame, color=cut)).markers


def test_bad_parameters_raise_typed_errors():
    with pytest.raises(ParameterError, match="unknown ArUco dictionary"):
        MarkerDetector("DICT_7X7_9")
    with pytest.raises(ParameterError, match="positive length"):
        MarkerDetector(size=-0.04)
    with pytest.raises(ParameterError, match="positive length"):
        MarkerDetector(size=float("nan"))


# --- tracking ----------------------------------------------------------------------------------
def test_tracker_beats_single_frames_and_gates_outliers():
    sim = target_sim(1.0)
    truth = true_center(sim, 5)
    tracker = MarkerTracker()
    single = []
    for _ in range(16):
        marker = DETECTOR.measure(sim.camera.read()).markers[5]
        update = tracker.update(marker)
        single.append(np.linalg.norm(marker.position - truth))
    assert update.status == "updated"
    assert np.linalg.norm(tracker.position - truth) < 0.7 * np.sqrt(np.mean(np.square(single)))
    # An outlier 5 cm off (a wrong marker, a glitch) is gated out ...
    outlier = replace(marker, position=marker.position + [0.05, 0.0, 0.0])
    assert tracker.update(outlier).status == "rejected"
    assert np.linalg.norm(tracker.position - truth) < 0.002
    # ... but when the marker keeps showing up there, it really moved (lost steps).
    assert tracker.update(outlier).status == "rejected"
    assert tracker.update(outlier).status == "restarted"
    np.testing.assert_allclose(tracker.position, outlier.position)


def test_tracker_follows_a_commanded_move():
    sim = SimRig(load_rig("vicra"), seed=2, profile=NOISE_ONLY, objects=0, targets=0)
    detector = MarkerDetector(sim.rig.marker.dictionary, sim.rig.marker.size)
    tracker = MarkerTracker()
    for _ in range(3):
        tracker.update(detector.measure(sim.camera.read()).markers[0])
    sim.robot.move_joints({"z": -0.05})
    tracker.commanded_move(None, sigma=0.06)              # a move of unknown effect
    update = tracker.update(detector.measure(sim.camera.read()).markers[0])
    assert update.status == "updated"
    assert np.linalg.norm(update.position - true_center(sim, 0)) < 0.004
    assert tracker.update(None).status == "coasting"


def test_tracker_needs_a_first_measurement():
    with pytest.raises(ParameterError):
        MarkerTracker().update(None)
    with pytest.raises(ParameterError):
        MarkerTracker(gate_probability=1.5)


# --- sensor noise calibration --------------------------------------------------------------------
def test_odr_line_and_ray_deviations_are_exact():
    direction = np.array([0.1, -1.0, 0.2]) / np.linalg.norm([0.1, -1.0, 0.2])
    points = np.array([0.05, 0.1, 0.8]) + np.outer(np.linspace(-0.1, 0.1, 9), direction)
    line = fit_line_odr(points)
    assert abs(line.direction @ direction) == pytest.approx(1.0)
    assert sigma_rgb_from_line(points) == pytest.approx(0.0, abs=1e-12)
    # Push the points along their optical rays: the ray-z deviation is what was added.
    pushed = points * (1 + np.array([0.01, -0.01] * 4 + [0.0]))[:, None]
    assert sigma_rgb_from_line(pushed) > 0.003
    normal = np.array([0.0, -0.5, -math.sqrt(0.75)])
    plane_points = np.random.default_rng(0).uniform(-0.3, 0.3, (500, 3))
    plane_points[:, 2] = 1.0
    plane_points[:, 2] = (-0.9 - normal[:2] @ plane_points[:, :2].T) / normal[2]
    np.testing.assert_allclose(depth_deviations(plane_points, normal, 0.9), 0.0, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0005, 0.01), st.floats(0.5, 2.0), st.integers(0, 2**32 - 1))
def test_sigma_d_recovers_ray_noise(sigma, distance, seed):
    rng = np.random.default_rng(seed)
    normal = np.array([0.0, -0.5, -math.sqrt(0.75)])
    offset = distance
    pixels = rng.uniform(-0.4, 0.4, (2000, 2))
    rays = np.column_stack([pixels, np.ones(len(pixels))])
    z = -offset / (rays @ normal)
    z_noisy = z + rng.normal(0, sigma, len(z))
    points = rays * z_noisy[:, None]
    assert sigma_depth_from_plane(points, normal, offset) == pytest.approx(sigma, rel=0.12)


def test_sensor_calibration_input_is_checked():
    with pytest.raises(SensorCalibrationError):
        sigma_rgb_from_line(np.zeros((3, 3)))
    with pytest.raises(SensorCalibrationError):
        fit_line_odr(np.ones((6, 3)))
    with pytest.raises(SensorCalibrationError):
        fit_line_odr(np.full((6, 3), np.nan))
    with pytest.raises(SensorCalibrationError):
        sigma_depth_from_plane(np.ones((10, 3)), np.array([0, 0, 1.0]), -1.0)


def test_calibrated_sigmas_match_the_simulator():
    rig = load_rig("vicra")
    sim = SimRig(rig, seed=3, profile=NOISE_ONLY, objects=0, targets=0)
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size)
    result = calibrate_noise(sim.robot, sim.camera, detector, rig.marker.id, steps=12,
                             step=-0.015)
    # The simulator's own depth noise at the table's depth, with its quantisation.
    noise, k = sim.camera.noise, sim.camera.intrinsics
    z = result.plane_z
    quantum = z * z / (k.fx * noise.baseline) / noise.disparity_subpixel
    assert result.sigma_d == pytest.approx(math.hypot(noise.sigma(z), quantum / math.sqrt(12)),
                                           rel=0.3)
    # ArUco's true z noise along the same line, from the ground truth (a linear trend,
    # the size bias, is no noise: the ODR line absorbs it too).
    twin = SimRig(rig, seed=3, profile=NOISE_ONLY, objects=0, targets=0)
    twin.robot.move_joints({"z": -0.015})
    errors, depths = [], []
    for index in range(12):
        if index:
            twin.robot.move_joints({"z": -0.015})
        seen = detector.measure(twin.camera.read()).markers[0]
        truth = true_center(twin, 0)
        errors.append(seen.position_rgb[2] - truth[2])
        depths.append(truth[2])
    design = np.column_stack([depths, np.ones(len(depths))])
    residual = errors - design @ np.linalg.lstsq(design, errors, rcond=None)[0]
    true_sigma_rgb = np.sqrt(np.sum(residual ** 2) / (len(residual) - 2))
    assert result.sigma_rgb == pytest.approx(true_sigma_rgb, rel=0.3)
    assert result.noise.corner_sigma_px > 0


# --- the command -------------------------------------------------------------------------------
def test_marker_command_on_a_simulated_capture(tmp_path):
    out = tmp_path / "sim"
    subprocess.run([sys.executable, "-m", "pointgrasp.cli", "record", "--profile", "ideal",
                    "--seed", "4", "--frames", "2", "--targets", "2", "--out", str(out)],
                   check=True, capture_output=True, cwd=REPO)
    result = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "marker", str(out),
                             "--size", "0.04", "--id", "0", "--json", "--overlay",
                             str(tmp_path / "ov")], capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 0, result.stderr
    truth = json.loads((out / "truth.json").read_text())["frames"]
    frames = json.loads(result.stdout)["frames"]
    assert [f["id"] for f in frames] == ["000000", "000001"]
    for frame in frames:
        (marker,) = frame["markers"]
        assert set(marker) >= {"id", "position", "position_rgb", "depth_z", "sigma", "status"}
        assert marker["status"] == "fused"
        expected = next(m for m in truth[frame["id"]]["markers"] if m["id"] == 0)
        # Without --calibration the depth carries the uncalibrated scale's 2 % prior, so
        # ArUco's noisier z shares the fused one (3 mm when depth alone weighed).
        assert np.linalg.norm(np.subtract(marker["position"], expected["center"])) < 0.006
    assert sorted(p.name for p in (tmp_path / "ov").iterdir()) == ["000000.png", "000001.png"]
    bad = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "marker", str(out),
                          "--dictionary", "DICT_NOPE"], capture_output=True, text=True, cwd=REPO)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


# --- real photos -------------------------------------------------------------------------------
def _camera_yml(path: Path) -> tuple[np.ndarray, np.ndarray]:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K = storage.getNode("camera_matrix").mat()
    distortion = storage.getNode("distortion_coefficients").mat().ravel()
    storage.release()
    return K, distortion


def _photo_frame(path: Path, K: np.ndarray) -> RGBDFrame:
    from drivers.frames import Intrinsics

    color = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    h, w = color.shape[:2]
    k = Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h)
    return RGBDFrame(color, np.zeros((h, w), np.float32), k, id=path.stem)


@pytest.mark.parametrize("image", ["singlemarkersoriginal.jpg", "choriginal.jpg",
                                   "chocclusion_original.jpg"])
def test_gold_corners_are_reproduced(image):
    folder = realdata("aruco-photos")
    gold = json.loads((folder / "gold_corners.json").read_text())["images"][image]
    detector = MarkerDetector(gold["dictionary"], size=0.02, refine="none")
    ids, corners = detector.detect_corners(cv2.cvtColor(cv2.imread(str(folder / image)),
                                                        cv2.COLOR_BGR2RGB))
    found = dict(zip(ids, corners, strict=True))
    for marker_id, expected in gold["corners"].items():
        assert int(marker_id) in found
        assert np.abs(found[int(marker_id)] - np.array(expected)).max() <= 1.0


def board_pose(frame: RGBDFrame, K, distortion):
    """ChArUco board pose (R_cam_board, t) on a tutorial photo: 5x7, 0.04 m squares."""
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    board = cv2.aruco.CharucoBoard((5, 7), 0.04, 0.02, dictionary)
    grey = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    object_points, image_points = board.matchImagePoints(corners, ids)
    ok, rvec, tvec = cv2.solvePnP(object_points, image_points, K, distortion)
    assert ok and len(ids) >= 12
    return board, cv2.Rodrigues(rvec)[0], tvec.ravel()


@pytest.mark.parametrize("image", ["choriginal.jpg", "img_00.jpg", "img_02.jpg"])
def test_single_marker_pose_against_the_charuco_board(image):
    folder = realdata("aruco-photos")
    K, distortion = _camera_yml(folder / "tutorial_camera_charuco.yml")
    frame = _photo_frame(folder / image, K)
    board, R_board, t_board = board_pose(frame, K, distortion)
    detector = MarkerDetector("DICT_6X6_250", size=0.02, distortion=distortion)
    found = detector.measure(frame, expected_normal=R_board[:, 2] * -1)
    assert found.markers
    ratios, angles = [], []
    for marker_id, marker in found.markers.items():
        index = list(board.getIds().ravel()).index(marker_id)
        center_board = board.getObjPoints()[index].reshape(4, 3).mean(axis=0)
        expected = R_board @ center_board + t_board
        ratios.append(marker.position_rgb[2] / expected[2])
        # The board's frame (y down the rows) is the marker's (y up) turned 180 deg about x.
        R_expected = R_board @ R_BOARD_MARKER
        angles.append(math.degrees(math.acos(np.clip(
            (np.trace(R_expected.T @ marker.rotation) - 1) / 2, -1, 1))))
    bias = np.median(ratios) - 1
    # The README of the photos measured +2.5 % with subpixel refinement (a print or corner
    # bias); the fused depth on a real rig removes it.
    assert 0.0 < bias < 0.05, bias
    assert np.median(angles) < 8.0


def test_marker_measurement_serialises():
    sim = target_sim(1.0)
    marker = DETECTOR.measure(sim.camera.read()).markers[5]
    assert isinstance(marker, MarkerMeasurement)
    document = marker.to_dict()
    assert json.loads(json.dumps(document)) == document
    assert document["status"] == "fused" and len(document["sigma"]) == 3
