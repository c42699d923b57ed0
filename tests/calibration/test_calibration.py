"""Calibration math on synthetic data with known truth, and the real 6-DOF eye-to-hand set."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import yaml
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from calibration.cartesian import (
    fit_least_squares,
    marker_in_robot,
    solve_absolute_orientation,
    three_point,
)
from calibration.correction import fit_axis_linear, fit_planar_affine
from calibration.handeye import solve_eye_to_hand
from calibration.scara import (
    CalibrationError,
    DegenerateDataError,
    fit_axis,
    fit_circle_2d,
    rotation_about,
    two_step,
)
from calibration.store import (
    CalibrationFileError,
    CalibrationRecord,
    read_calibration,
    write_calibration,
)
from tests.conftest import json_values, realdata

unit_vectors = st.lists(st.floats(-1, 1), min_size=3, max_size=3).map(np.array).filter(
    lambda v: np.linalg.norm(v) > 0.3).map(lambda v: v / np.linalg.norm(v))


def transform(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def apply(T, points):
    return np.asarray(points) @ T[:3, :3].T + T[:3, 3]


def random_camera(rng) -> np.ndarray:
    """A T_cam_robot of a camera ~1 m from the robot, looking down at it."""
    R = Rotation.from_euler("xyz", [rng.uniform(-2.4, -2.0), rng.uniform(-0.2, 0.2),
                                    rng.uniform(-0.3, 0.3)]).as_matrix()
    return transform(R, rng.uniform([-0.2, -0.2, 0.8], [0.2, 0.2, 1.2]))


# --- SCARA ---------------------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(unit_vectors, st.floats(-0.5, 0.5), st.floats(0.05, 1.2) | st.floats(-1.2, -0.05))
def test_two_step_recovers_the_axis_exactly(axis, offset, angle):
    axis = axis if axis[2] >= 0 else -axis
    across = np.cross(axis, [0, 1.0, 0])
    assume(np.linalg.norm(across) > 0.2)
    point = np.array([0.1, -0.2, 0.9]) + offset * np.cross(axis, [1.0, 0, 0])
    m0 = point + 0.4 * across / np.linalg.norm(across)
    m1 = rotation_about(axis, angle) @ (m0 - point) + point
    result = two_step(axis, m0, m1, angle)
    np.testing.assert_allclose(result.z_axis, axis, atol=1e-12)
    # The point found lies on the true axis.
    d = result.point - point
    assert np.linalg.norm(d - (d @ axis) * axis) < 1e-9


@settings(max_examples=60, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(0.02, 0.8), st.integers(0, 2**31))
def test_circle_fit_is_exact(cx, cy, radius, seed):
    angles = np.random.default_rng(seed).uniform(0, 2 * np.pi, 6)
    points = np.column_stack([cx + radius * np.cos(angles), cy + radius * np.sin(angles)])
    assume(np.ptp(angles) > 0.5)
    center, r, rms = fit_circle_2d(points)
    np.testing.assert_allclose(center, [cx, cy], atol=1e-7)
    assert r == pytest.approx(radius, abs=1e-7) and rms < 1e-7


def scara_measurements(T_cam_robot, rng, noise=0.0, tilt_deg=0.0):
    """Arcs at two radii and heights, a vertical track, and a tilted 'table' normal."""
    arcs = []
    for radius, height, start in ((0.45, 0.4, 0.2), (0.3, 0.3, -0.1)):
        angles = start + np.radians(6) * np.arange(5)
        pts = np.column_stack([radius * np.cos(angles), radius * np.sin(angles),
                               np.full(5, height)])
        arcs.append(apply(T_cam_robot, pts) + rng.normal(0, noise, (5, 3)))
    track = np.column_stack([np.full(5, 0.3), np.full(5, 0.1), 0.4 - 0.02 * np.arange(5)])
    track = apply(T_cam_robot, track) + rng.normal(0, noise, (5, 3))
    tilt = rotation_about(np.array([1.0, 0, 0]), np.radians(tilt_deg))
    normal = T_cam_robot[:3, :3] @ tilt @ [0, 0, 1.0]
    return arcs, track, normal


def test_least_squares_axis_ignores_a_tilted_table():
    rng = np.random.default_rng(0)
    T = random_camera(rng)
    arcs, track, normal = scara_measurements(T, rng, tilt_deg=1.5)
    true_axis = T[:3, 2]
    result = fit_axis(arcs, track, normal, bootstrap=0)
    np.testing.assert_allclose(result.z_axis, true_axis, atol=1e-9)
    d = result.point - T[:3, 3]
    assert np.linalg.norm(d - (d @ true_axis) * true_axis) < 1e-9
    # The paper's method takes the table for the axis: off by the tilt.
    paper = two_step(normal, arcs[0][0], arcs[0][1], np.radians(6))
    assert math.degrees(math.acos(paper.z_axis @ true_axis)) == pytest.approx(1.5, abs=1e-6)


def test_least_squares_axis_with_noise_and_its_uncertainty():
    rng = np.random.default_rng(1)
    errors, sigmas = [], []
    for _ in range(20):
        T = random_camera(rng)
        arcs, track, normal = scara_measurements(T, rng, noise=0.0002, tilt_deg=0.5)
        result = fit_axis(arcs, track, normal, bootstrap=32, rng=rng, direction="arcs+track")
        errors.append(math.degrees(math.acos(np.clip(result.z_axis @ T[:3, 2], -1, 1))))
        sigmas.append(result.axis_sigma_deg)
    assert np.median(errors) < 0.3
    # The bootstrap sigma is of the error's order (it is conservative on 5-point arcs).
    assert 0.5 * np.median(errors) < np.median(sigmas) < 6 * np.median(errors)


def test_bad_scara_measurements_say_what_to_redo():
    m0 = np.array([0.3, 0.0, 1.0])
    with pytest.raises(DegenerateDataError, match="0.50 deg is below the minimum 2 deg"):
        two_step(np.array([0, -0.5, -0.8]), m0, m0 + 0.001, math.radians(0.5))
    with pytest.raises(DegenerateDataError, match="moved 1.0 mm across the axis .* minimum 5 mm"):
        two_step(np.array([0, -0.5, -0.8]), m0, m0 + 0.001, math.radians(10))
    with pytest.raises(CalibrationError, match="NaN"):
        two_step(np.array([0, -0.5, -0.8]), m0, np.full(3, np.nan), math.radians(10))
    with pytest.raises(CalibrationError, match="rotate the shoulder over a wider angle"):
        fit_axis([np.tile(m0, (5, 1))])
    with pytest.raises(CalibrationError, match="no shoulder rotations"):
        fit_axis([])


# --- Cartesian -----------------------------------------------------------------------------------
def test_three_point_is_exact_without_noise():
    rng = np.random.default_rng(2)
    T = random_camera(rng)
    offset = np.array([0.05, 0.0, 0.07])
    tool = np.array([[0.2, 0.0, 0.05], [0.25, 0.0, 0.05], [0.25, 0.05, 0.05]])
    markers = apply(T, marker_in_robot(tool, np.zeros(3), offset))
    np.testing.assert_allclose(three_point(markers, tool[0], offset), T, atol=1e-12)
    with pytest.raises(DegenerateDataError, match="moved 0.0 mm, below the minimum 5 mm"):
        three_point(np.array([markers[0]] * 3), tool[0], offset)


def workspace_error(T_est, T_true, points) -> float:
    """Worst distance (m) between where two calibrations put workspace points."""
    return float(np.max(np.linalg.norm(apply(T_est, points) - apply(T_true, points), axis=1)))


def test_least_squares_over_many_points_beats_three_points():
    """Paper 001's claim, measured: ~5 mm worst case from 3 points at 1.4 mm noise; a fit
    over 20 points brings it near the noise."""
    rng = np.random.default_rng(3)
    grid = np.stack(np.meshgrid(np.linspace(0.15, 0.3, 5), np.linspace(-0.1, 0.1, 5), [0.05]),
                    -1).reshape(-1, 3)
    offset = np.array([0.05, 0.0, 0.07])
    worst3, worst20 = [], []
    for _ in range(40):
        T = random_camera(rng)
        tool3 = np.array([[0.2, 0.0, 0.05], [0.3, 0.0, 0.05], [0.3, 0.1, 0.05]])
        m3 = apply(T, marker_in_robot(tool3, np.zeros(3), offset)) + rng.normal(0, 0.0014, (3, 3))
        worst3.append(workspace_error(three_point(m3, tool3[0], offset), T, grid))
        tool20 = grid[rng.choice(len(grid), 20, replace=False)] + rng.uniform(0, 0.1, (20, 3)) * [
            0, 0, 1]
        yaw = rng.uniform(-0.8, 0.8, 20)
        m20 = apply(T, marker_in_robot(tool20, yaw, offset)) + rng.normal(0, 0.0014, (20, 3))
        worst20.append(workspace_error(fit_least_squares(m20, tool20, yaw, offset).T_cam_robot,
                                       T, grid))
    assert 3.0e-3 < np.median(worst3) < 9e-3
    assert np.median(worst20) < 1.6e-3
    assert np.median(worst20) < np.median(worst3) / 3


def test_least_squares_fits_depth_scale_and_marker_offset():
    rng = np.random.default_rng(4)
    T = random_camera(rng)
    tool = rng.uniform([0.15, -0.15, 0.0], [0.3, 0.15, 0.1], (25, 3))
    yaw = rng.uniform(-1, 1, 25)
    offset_true = np.array([0.04, -0.01, 0.07])
    measured = 1.015 * apply(T, marker_in_robot(tool, yaw, offset_true))
    fit = fit_least_squares(measured, tool, yaw, np.array([0.0, 0.0, 0.07]),
                            fit_marker_offset=True, fit_depth_scale=True)
    assert fit.depth_scale == pytest.approx(1.015, abs=1e-9)
    np.testing.assert_allclose(fit.t_marker_tool, offset_true, atol=1e-9)
    np.testing.assert_allclose(fit.T_cam_robot, T, atol=1e-9)
    assert fit.rms < 1e-9


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31), st.floats(0.5, 2.0))
def test_absolute_orientation_property(seed, scale):
    rng = np.random.default_rng(seed)
    T = random_camera(rng)
    points = rng.uniform(-0.3, 0.3, (10, 3))
    fitted, s = solve_absolute_orientation(points, scale * apply(T, points) - (scale - 1) * 0,
                                           with_scale=True)
    assert s == pytest.approx(scale, rel=1e-9)
    np.testing.assert_allclose(fitted[:3, :3], T[:3, :3], atol=1e-9)


def test_degenerate_point_sets_are_refused():
    line = np.outer(np.linspace(0, 1, 6), [1.0, 2.0, 0.5])
    with pytest.raises(CalibrationError, match="collinear"):
        solve_absolute_orientation(line, line + 1)
    with pytest.raises(CalibrationError, match="collinear"):
        solve_absolute_orientation(np.ones((5, 3)), np.ones((5, 3)))
    with pytest.raises(CalibrationError, match="NaN"):
        solve_absolute_orientation(np.full((4, 3), np.nan), np.ones((4, 3)))


# --- correction ----------------------------------------------------------------------------------
def test_axis_linear_and_affine_corrections_are_exact():
    rng = np.random.default_rng(5)
    reference = rng.uniform(-0.2, 0.2, (30, 2))
    measured = reference * [1.03, 0.98] + [0.004, -0.002]
    correction = fit_axis_linear(measured, reference)
    np.testing.assert_allclose(correction.apply(measured), reference, atol=1e-12)
    A = np.array([[0.99, 0.02], [-0.015, 1.01]])
    skewed = reference @ A.T + [0.01, 0.0]
    affine = fit_planar_affine(skewed, reference)
    np.testing.assert_allclose(affine.apply(skewed), reference, atol=1e-12)
    with pytest.raises(DegenerateDataError, match="all 5 measured values are equal"):
        fit_axis_linear(np.ones((5, 2)), reference[:5])
    with pytest.raises(CalibrationError, match="collinear"):
        fit_planar_affine(np.column_stack([np.arange(5.0), np.arange(5.0)]), reference[:5])


# --- 6-DOF eye-to-hand ---------------------------------------------------------------------------
def test_eye_to_hand_is_exact_on_6dof_motion_and_refuses_4dof():
    rng = np.random.default_rng(6)
    X = transform(Rotation.random(random_state=1).as_matrix(), [0.1, 1.2, 0.3])
    Y = transform(Rotation.random(random_state=2).as_matrix(), [0.05, 0.1, 0.2])
    A = [transform(Rotation.random(random_state=10 + i).as_matrix(), rng.uniform(-0.5, 0.5, 3))
         for i in range(8)]
    B = [np.linalg.inv(X) @ a @ Y for a in A]
    result = solve_eye_to_hand(A, B)
    np.testing.assert_allclose(result.T_base_cam, X, atol=1e-8)
    np.testing.assert_allclose(result.T_tool_target, Y, atol=1e-8)
    yaw_only = [transform(Rotation.from_euler("z", 0.3 * i).as_matrix(), [0.1 * i, 0, 0])
                for i in range(6)]
    with pytest.raises(CalibrationError, match="one axis only"):
        solve_eye_to_hand(yaw_only, [np.linalg.inv(X) @ a @ Y for a in yaw_only])


def test_opencv_hand_eye_fails_on_noise_free_4dof_motion():
    """What the issue reports, measured: AX=XB needs two rotation axes."""
    X = transform(Rotation.from_euler("x", 2.3).as_matrix(), [0.0, 0.3, 1.0])   # T_cam_robot
    marker_in_gripper = transform(np.eye(3), [0.0, 0.0, 0.1])
    R_b2g, t_b2g, R_t2c, t_t2c = [], [], [], []
    for i in range(12):
        gripper = transform(Rotation.from_euler("z", 0.25 * i - 1.2).as_matrix(),
                            [0.3 + 0.02 * i, 0.1 * math.sin(i), 0.2 + 0.01 * i])
        base2gripper = np.linalg.inv(gripper)
        target = X @ gripper @ marker_in_gripper
        R_b2g.append(base2gripper[:3, :3])
        t_b2g.append(base2gripper[:3, 3])
        R_t2c.append(target[:3, :3])
        t_t2c.append(target[:3, 3])
    errors = {}
    for name in ("TSAI", "PARK"):
        R, t = cv2.calibrateHandEye(R_b2g, t_b2g, R_t2c, t_t2c,
                                    method=getattr(cv2, f"CALIB_HAND_EYE_{name}"))
        cam_in_base = np.linalg.inv(X)[:3, 3]
        errors[name] = np.linalg.norm(t.ravel() - cam_in_base)
    assert all(not np.isfinite(e) or e > 0.05 for e in errors.values()), errors


def test_real_charuco_eye_to_hand_puts_the_camera_where_expected():
    folder = realdata("charuco-eye-to-hand")
    K = np.array([[1352.02747, 0, 789.67065], [0, 1356.14287, 627.2995], [0, 0, 1]])
    board = cv2.aruco.CharucoBoard((5, 7), 0.036195, 0.018256,
                                   cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250))
    detector = cv2.aruco.CharucoDetector(board)
    A, B = [], []
    for image in sorted(folder.glob("images/*.png")):
        pose = yaml.safe_load((folder / "poses" / f"{image.stem}.yaml").read_text())
        R = Rotation.from_quat([pose["qx"], pose["qy"], pose["qz"], pose["qw"]]).as_matrix()
        corners, ids, _, _ = detector.detectBoard(cv2.imread(str(image), cv2.IMREAD_GRAYSCALE))
        if ids is None or len(ids) < 6:
            continue
        object_points, image_points = board.matchImagePoints(corners, ids)
        ok, rvec, tvec = cv2.solvePnP(object_points, image_points, K, None)
        A.append(transform(R, [pose["x"], pose["y"], pose["z"]]))
        B.append(transform(cv2.Rodrigues(rvec)[0], tvec.ravel()))
    assert len(A) >= 8
    result = solve_eye_to_hand(A, B)
    assert np.linalg.norm(result.T_base_cam[:3, 3] - [-0.031, 1.269, 0.281]) < 0.02
    assert np.median(result.translation_residuals) < 0.01


# --- calibration files ---------------------------------------------------------------------------
def test_calibration_file_round_trip_and_refusals(tmp_path):
    camera = {"width": 640, "height": 480, "fx": 554.3, "fy": 554.3, "cx": 319.5, "cy": 239.5}
    record = CalibrationRecord("vicra", camera, "least_squares",
                               {"z_axis": np.array([0.0, -0.5, -0.866]), "point": [0, 0, 1.0]},
                               {"track": np.zeros((3, 3))}, {"residual_rms_mm": 0.3})
    path = write_calibration(tmp_path / "cal.json", record)
    back = read_calibration(path, rig="vicra", camera=camera)
    assert back.result["z_axis"] == [0.0, -0.5, -0.866] and back.method == "least_squares"
    with pytest.raises(CalibrationFileError, match="belongs to rig 'vicra', not 'dobot'"):
        read_calibration(path, rig="dobot")
    with pytest.raises(CalibrationFileError, match="another camera"):
        read_calibration(path, camera=dict(camera, fx=600.0))
    newer = json.loads(path.read_text())
    newer["version"] = 99
    (tmp_path / "newer.json").write_text(json.dumps(newer))
    with pytest.raises(CalibrationFileError, match="newer"):
        read_calibration(tmp_path / "newer.json")
    (tmp_path / "junk.json").write_text("{not json")
    with pytest.raises(CalibrationFileError, match="not a readable"):
        read_calibration(tmp_path / "junk.json")
    with pytest.raises(CalibrationFileError, match="no such calibration"):
        read_calibration(tmp_path / "missing.json")
    assert not list(tmp_path.glob(".cal.json*"))       # no temporary file left behind


# --- depth bend ---------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(k=st.floats(-0.02, 0.02), tilt=st.floats(0.3, 1.1), offset=st.floats(0.5, 1.5),
       scale=st.floats(0.97, 1.03))
def test_depth_bend_is_recovered_from_a_plane(k, tilt, offset, scale):
    """A plane seen by a camera whose depth bends by 1 + k r^2 (and has a scale error,
    which keeps a plane planar): the bend comes back, and taking it out flattens the plane."""
    from calibration.sensor import fit_depth_bend, radius2_image

    h, w, f = 120, 160, 140.0
    cx, cy = (w - 1) / 2, (h - 1) / 2
    normal = np.array([0.0, -math.sin(tilt), -math.cos(tilt)])     # toward the camera
    v, u = np.mgrid[0:h, 0:w]
    rays = np.stack([(u - cx) / f, (v - cy) / f, np.ones_like(u, float)], -1)
    depth = -offset / (rays @ normal)            # where each ray meets n . p + offset = 0
    depth = depth * scale * (1 + k * radius2_image((h, w), cx, cy))
    bend = fit_depth_bend(depth, f, f, cx, cy, np.ones((h, w), bool))
    assert bend.k == pytest.approx(k, abs=2e-5)
    assert bend.rms_after <= bend.rms_before + 1e-12
    assert bend.rms_after < 1e-5


# --- degenerate data: refused with the measure and its limit ------------------------------------
def test_degenerate_scara_data_is_refused_with_its_measure():
    """Known truth: the simulated camera and arcs of ``scara_measurements``. Each case is
    the good data made degenerate one way; the good data are accepted."""
    rng = np.random.default_rng(11)
    T = random_camera(rng)
    arcs, track, normal = scara_measurements(T, rng, noise=0.0005)
    good = fit_axis(arcs, track, normal, bootstrap=0)
    assert math.degrees(math.acos(good.z_axis @ T[:3, 2])) < 1.0
    # Collinear marker positions: the arc's points on its chord, plus the same noise.
    chord = np.linspace(arcs[0][0], arcs[0][-1], 5) + rng.normal(0, 0.0005, (5, 3))
    with pytest.raises(DegenerateDataError,
                       match=r"arc 0: .*collinear.* times the noise .* below the minimum 5"):
        fit_axis([chord, arcs[1]], track, normal)
    exact_line = np.linspace(arcs[0][0], arcs[0][-1], 5)
    with pytest.raises(DegenerateDataError, match=r"collinear: .*\(0.0 times the noise\)"):
        fit_axis([exact_line], track, normal)
    # Fewer points than the method needs.
    with pytest.raises(DegenerateDataError, match="arc 1: 2 marker positions, fewer than the 3"):
        fit_axis([arcs[0], arcs[1][:2]], track, normal)
    with pytest.raises(DegenerateDataError, match="vertical track: 2 marker positions"):
        fit_axis(arcs, track[:2], normal)
    # All track positions at one height: noise about one point.
    still = track[0] + rng.normal(0, 0.0005, (5, 3))
    with pytest.raises(DegenerateDataError, match=r"moved \d\.\d mm \(its positions are at "
                                                  r"one height\), below the minimum 20 mm"):
        fit_axis(arcs, still, normal)
    # A shoulder rotation too small to define the axis (eq 9).
    m0 = apply(T, [0.45, 0.0, 0.4])
    m1 = apply(T, [0.45 * math.cos(0.01), 0.45 * math.sin(0.01), 0.4])
    with pytest.raises(DegenerateDataError, match="0.57 deg is below the minimum 2 deg"):
        two_step(T[:3, 2], m0, m1, 0.01)
    with pytest.raises(CalibrationError, match="rotation is nan"):
        two_step(T[:3, 2], m0, m1, float("nan"))
    assert issubclass(DegenerateDataError, CalibrationError)
    assert issubclass(DegenerateDataError, ValueError)


def test_degenerate_cartesian_data_is_refused_with_its_measure():
    rng = np.random.default_rng(12)
    T = random_camera(rng)
    offset = np.array([0.05, 0.0, 0.07])
    # Paper 001's three points with the second move along the first: collinear.
    tool = np.array([[0.2, 0.0, 0.05], [0.25, 0.0, 0.05], [0.3, 0.001, 0.05]])
    markers = apply(T, marker_in_robot(tool, np.zeros(3), offset))
    with pytest.raises(DegenerateDataError, match=r"collinear: the two moves are 1\.1 deg from "
                                                  r"parallel, below the minimum 6 deg"):
        three_point(markers, tool[0], offset)
    # Least squares over a grid: good, then fewer points, a line, one yaw for the offset.
    tool = rng.uniform([0.15, -0.15, 0.0], [0.3, 0.15, 0.1], (20, 3))
    yaw = rng.uniform(-0.8, 0.8, 20)
    measured = apply(T, marker_in_robot(tool, yaw, offset)) + rng.normal(0, 0.001, (20, 3))
    fit = fit_least_squares(measured, tool, yaw, offset, fit_marker_offset=True,
                            fit_depth_scale=True)
    np.testing.assert_allclose(fit.t_marker_tool[:2], offset[:2], atol=0.005)
    with pytest.raises(DegenerateDataError, match="3 points, fewer than the 4 needed"):
        fit_least_squares(measured[:3], tool[:3], yaw[:3], offset)
    line = np.outer(np.linspace(0.15, 0.3, 8), [1.0, 0.5, 0.0])
    with pytest.raises(DegenerateDataError, match=r"collinear .*condition number .* above the "
                                                  r"limit 1000"):
        fit_least_squares(apply(T, marker_in_robot(line, np.zeros(8), offset)), line,
                          np.zeros(8), offset)
    same_yaw = np.zeros(20)
    measured = apply(T, marker_in_robot(tool, same_yaw, offset)) + rng.normal(0, 0.001, (20, 3))
    with pytest.raises(DegenerateDataError, match=r"do not determine the offset .*condition "
                                                  r"number .* above the limit 10000"):
        fit_least_squares(measured, tool, same_yaw, offset, fit_marker_offset=True)


def test_degenerate_corrections_are_refused_relative_to_their_noise():
    rng = np.random.default_rng(13)
    reference = rng.uniform(-0.2, 0.2, (30, 2))
    measured = reference * [1.03, 0.98] + rng.normal(0, 0.001, (30, 2))
    fit_axis_linear(measured, reference)                       # spread 400 mm, noise 1 mm
    fit_planar_affine(measured, reference)
    # y spans 2 mm at 1 mm of noise: its gain is noise.
    narrow = measured.copy()
    narrow[:, 1] = rng.uniform(-0.001, 0.001, 30)
    with pytest.raises(DegenerateDataError, match=r"axis 1: .* standard error is \d+\.\d+, above "
                                                  r"the limit 0.05"):
        fit_axis_linear(narrow, reference)
    with pytest.raises(DegenerateDataError, match=r"nearly collinear .* above the limit 0.05"):
        fit_planar_affine(narrow, reference)
    with pytest.raises(DegenerateDataError, match="2 .measured, reference. rows, fewer than the 3"):
        fit_axis_linear(measured[:2], reference[:2])


def test_degenerate_sensor_data_is_refused():
    from calibration.sensor import (
        DegenerateSensorDataError,
        SensorCalibrationError,
        sigma_rgb_from_line,
    )

    rng = np.random.default_rng(14)
    line = np.column_stack([np.full(8, 0.1), np.full(8, 0.05), np.linspace(0.8, 0.9, 8)])
    assert sigma_rgb_from_line(line + rng.normal(0, 0.001, (8, 3))) > 0
    at_one_height = line[0] + rng.normal(0, 0.001, (8, 3))
    with pytest.raises(DegenerateSensorDataError,
                       match=r"one height.* times the noise .* below the minimum 5"):
        sigma_rgb_from_line(at_one_height)
    with pytest.raises(DegenerateDataError, match="4 marker positions, fewer than the 5"):
        sigma_rgb_from_line(line[:4])
    assert issubclass(DegenerateSensorDataError, SensorCalibrationError)


# --- calibration files: hostile documents -------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(st.one_of(st.binary(max_size=300), json_values.map(json.dumps),
                 st.dictionaries(st.sampled_from(["rig", "camera", "method", "result", "created",
                                                  "measurements", "quality", "version"]),
                                 json_values).map(
                     lambda d: json.dumps({"format": "pointgrasp-calibration", "version": 1,
                                           "rig": "vicra", "camera": {}, "method": "m",
                                           "result": {}, "created": 0, **d}))),
       st.booleans())
def test_reading_any_file_gives_a_record_or_a_calibration_file_error(tmp_path_factory, data,
                                                                     checked):
    path = tmp_path_factory.mktemp("cal") / "cal.json"
    path.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8", "surrogatepass"))
    camera = {"width": 640, "height": 480, "fx": 570.0, "fy": 570.0, "cx": 319.5, "cy": 239.5}
    try:
        record = read_calibration(path, rig="vicra" if checked else None,
                                  camera=camera if checked else None)
    except CalibrationFileError as exc:
        assert "\n" not in str(exc)
        return
    assert isinstance(record, CalibrationRecord) and isinstance(record.result, dict)


@pytest.mark.parametrize("text, reason", [
    ("[" * 100_000 + "]" * 100_000, "nested deeper than 64 levels"),
    ('{"a":' * 100_000 + "1" + "}" * 100_000, "nested deeper than 64 levels"),
    ('{"format": "pointgrasp-calibration", "version": ' + "9" * 5000 + "}",
     "an integer of 5000 digits"),
    ('{"format": "pointgrasp-calibration", "rig": "\\udc80"}', "not valid Unicode"),
    ('{"format": "pointgrasp-calibration", "version": true}', "newer"),
])
def test_hostile_calibration_files_are_refused(tmp_path, text, reason):
    path = tmp_path / "cal.json"
    path.write_text(text)
    with pytest.raises(CalibrationFileError, match=reason):
        read_calibration(path)
