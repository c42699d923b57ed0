"""Hand-eye calibration of an arm that reports Cartesian tool positions (paper 001, III.B).

``T_cam_robot`` maps robot-frame points into the camera frame. The arm moves only
in x, y, z and yaw, and the marker sits at ``t_marker_tool`` in the tool frame,
whose z stays parallel to the robot's.

- :func:`three_point`: eqs 1-7 as published: a move along the robot's x, then one
  along its y, give the rotation; eq 7 the translation.
- :func:`fit_least_squares`: all the points the arm visits, fitted by nonlinear
  least squares: rotation, translation, optionally the marker's offset in the tool
  and a depth scale (measured camera points = scale x true ones, as a depth sensor's
  scale error makes them).
- :func:`solve_absolute_orientation`: the closed-form rigid (or similarity) fit of two
  point sets (Kabsch/Umeyama), the general solver used when points are known in
  both frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibration.scara import MIN_CHORD_M, CalibrationError, DegenerateDataError

MIN_MOVE_M = MIN_CHORD_M          # each move of the 3-point method, against the marker's noise
MIN_MOVES_SINE = 0.1              # the two moves at least 6 deg from parallel
MAX_ORIENTATION_CONDITION = 1e3   # of the points' spread: beyond it they lie on a line
MAX_FIT_CONDITION = 1e4           # scaled Jacobian; the simulated Dobot calibrations give 40-70


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    norm = np.linalg.norm(v)
    if not np.isfinite(norm):
        raise CalibrationError(f"{what}: a marker position is NaN; repeat the move with the "
                               f"marker in view")
    if norm < MIN_MOVE_M:
        raise DegenerateDataError(f"{what}: the marker moved {norm * 1000:.1f} mm, below the "
                                  f"minimum {MIN_MOVE_M * 1000:.0f} mm; repeat the move with "
                                  f"the marker in view")
    return v / norm


def _transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def three_point(marker_cam: np.ndarray, tool_robot_0: np.ndarray,
                t_marker_tool: np.ndarray) -> np.ndarray:
    """Paper 001's 3-point calibration (eqs 1-7).

    Parameters
    ----------
    marker_cam : ndarray, shape (3, 3)
        Marker centres (camera frame, m) at positions 0, 1 (moved along robot x) and
        2 (moved along robot y from 1, at the same height).
    tool_robot_0 : ndarray, shape (3,)
        Tool position at position 0 in the robot frame (m), tool x along robot x.
    t_marker_tool : ndarray, shape (3,)
        Marker position in the tool frame (m).

    Returns
    -------
    ndarray, shape (4, 4)
        ``T_cam_robot``.
    """
    m = np.asarray(marker_cam, float)
    if m.shape != (3, 3):
        raise DegenerateDataError(f"three_point needs 3 marker positions (3, 3), got "
                                  f"{m.shape}")
    x = _unit(m[1] - m[0], "move along x")                                  # eq 1
    b = m[2] - m[1]                                                         # eq 3
    z_raw = np.cross(x, _unit(b, "move along y"))
    if np.linalg.norm(z_raw) < MIN_MOVES_SINE:
        raise DegenerateDataError(f"the marker positions are (nearly) collinear: the two moves "
                                  f"are {math.degrees(math.asin(np.linalg.norm(z_raw))):.1f} "
                                  f"deg from parallel, below the minimum "
                                  f"{math.degrees(math.asin(MIN_MOVES_SINE)):.0f} deg; move "
                                  f"along x, then y")
    z = z_raw / np.linalg.norm(z_raw)                                       # eq 2
    y = np.cross(z, x)                                                      # eq 5
    R = np.column_stack([x, y, z])                                          # eq 4
    t = m[0] - R @ (np.asarray(t_marker_tool) + np.asarray(tool_robot_0))   # eq 7
    return _transform(R, t)


def solve_absolute_orientation(points_from: np.ndarray, points_to: np.ndarray,
                               with_scale: bool = False) -> tuple[np.ndarray, float]:
    """``T`` (4, 4) and scale ``s`` minimising ``|s R p_from + t - p_to|`` (Umeyama 1991).

    Raises CalibrationError when the points are fewer than 3 or collinear.
    """
    a, b = np.asarray(points_from, float), np.asarray(points_to, float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3:
        raise CalibrationError(f"need matching points (N, 3), got {a.shape} and {b.shape}")
    if len(a) < 3:
        raise DegenerateDataError(f"{len(a)} points, fewer than the 3 needed")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise CalibrationError("a point is NaN: a capture without the marker?")
    mean_a, mean_b = a.mean(axis=0), b.mean(axis=0)
    A, B = a - mean_a, b - mean_b
    singular = np.linalg.svd(A, compute_uv=False)
    condition = singular[0] / singular[1] if singular[1] > 0 else math.inf
    if not condition <= MAX_ORIENTATION_CONDITION:
        raise DegenerateDataError(f"the points are collinear or repeated (condition number "
                                  f"{condition:.3g} of their spread, above the limit "
                                  f"{MAX_ORIENTATION_CONDITION:g}): visit points that span an "
                                  f"area, not a line")
    U, S, Vt = np.linalg.svd(B.T @ A)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    scale = float(np.trace(np.diag(S) @ D) / np.sum(A ** 2)) if with_scale else 1.0
    t = mean_b - scale * R @ mean_a
    return _transform(R, t), scale


@dataclass(frozen=True)
class CartesianFit:
    """Result of :func:`fit_least_squares`.

    Attributes
    ----------
    T_cam_robot : ndarray, shape (4, 4)
    t_marker_tool : ndarray, shape (3,)
        Marker offset in the tool frame (m), fitted or as given.
    depth_scale : float
        Measured / true camera-frame distances (1 when not fitted).
    residuals : ndarray, shape (N,)
        Distances (m) between the measured and the predicted marker centres.
    """

    T_cam_robot: np.ndarray
    t_marker_tool: np.ndarray
    depth_scale: float
    residuals: np.ndarray

    @property
    def rms(self) -> float:
        return float(np.sqrt(np.mean(self.residuals ** 2)))


def marker_in_robot(tool_robot: np.ndarray, yaw: np.ndarray, t_marker_tool: np.ndarray
                    ) -> np.ndarray:
    """Marker centres (N, 3) in the robot frame from tool positions (N, 3), yaws (N,) about
    the robot's z (rad) and the marker's offset (3,) in the tool frame (m)."""
    yaw = np.asarray(yaw, float).reshape(-1, 1)
    return tool_robot + Rotation.from_euler("z", yaw).apply(t_marker_tool)


def fit_least_squares(marker_cam: np.ndarray, tool_robot: np.ndarray, yaw: np.ndarray,
                      t_marker_tool: np.ndarray, fit_marker_offset: bool = False,
                      fit_depth_scale: bool = False) -> CartesianFit:
    """Least-squares 4-DOF hand-eye fit over many visited points.

    Parameters
    ----------
    marker_cam : ndarray, shape (N, 3)
        Measured marker centres (camera frame, m).
    tool_robot : ndarray, shape (N, 3)
        Tool positions the arm reported (robot frame, m).
    yaw : ndarray, shape (N,)
        Tool yaw about the robot's z at each point (rad).
    t_marker_tool : ndarray, shape (3,)
        Marker offset in the tool frame (m); the starting guess when fitted.
    fit_marker_offset, fit_depth_scale : bool
        Also fit the offset's x and y (its z cannot be told from the translation when
        the tool stays vertical) and the depth scale.
    """
    marker_cam = np.asarray(marker_cam, float)
    tool_robot = np.asarray(tool_robot, float)
    yaw = np.asarray(yaw, float)
    t_marker_tool = np.asarray(t_marker_tool, float)
    if len(marker_cam) < 4:
        raise DegenerateDataError(f"least squares: {len(marker_cam)} points, fewer than the 4 "
                                  f"needed")
    T0, _ = solve_absolute_orientation(marker_in_robot(tool_robot, yaw, t_marker_tool),
                                       marker_cam)
    x0 = np.concatenate([Rotation.from_matrix(T0[:3, :3]).as_rotvec(), T0[:3, 3],
                         t_marker_tool[:2] if fit_marker_offset else [],
                         [0.0] if fit_depth_scale else []])

    def unpack(x):
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        offset = t_marker_tool.copy()
        k = 6
        if fit_marker_offset:
            offset[:2] = x[k:k + 2]
            k += 2
        scale = float(np.exp(x[k])) if fit_depth_scale else 1.0
        return R, x[3:6], offset, scale

    def residual(x):
        R, t, offset, scale = unpack(x)
        predicted = scale * (marker_in_robot(tool_robot, yaw, offset) @ R.T + t)
        return (predicted - marker_cam).ravel()

    solution = least_squares(residual, x0, method="lm" if len(x0) <= 3 * len(marker_cam)
                             else "trf")
    _check_determined(solution.jac, fit_marker_offset, fit_depth_scale)
    R, t, offset, scale = unpack(solution.x)
    residuals = np.linalg.norm(residual(solution.x).reshape(-1, 3), axis=1)
    return CartesianFit(_transform(R, t), offset, scale, residuals)


def _check_determined(jacobian: np.ndarray, fit_marker_offset: bool, fit_depth_scale: bool
                      ) -> None:
    """Refuse a fit whose parameters the points do not determine (e.g. the marker's offset
    with one tool yaw only): the condition number of the Jacobian, its columns scaled to
    unit length so that units do not count, above :data:`MAX_FIT_CONDITION`."""
    J = np.asarray(jacobian, float)
    norms = np.linalg.norm(J, axis=0)
    names = ["rotation x", "rotation y", "rotation z", "translation x", "translation y",
             "translation z"] + (["offset x", "offset y"] if fit_marker_offset else []) + (
        ["depth scale"] if fit_depth_scale else [])
    if np.any(norms == 0) or not np.all(np.isfinite(J)):
        weakest = names[int(np.argmin(norms))]
        raise DegenerateDataError(f"least squares: the points do not determine the "
                                  f"{weakest} (condition number inf, above the limit "
                                  f"{MAX_FIT_CONDITION:g})")
    _, singular, vt = np.linalg.svd(J / norms, full_matrices=False)
    condition = singular[0] / singular[-1] if singular[-1] > 0 else math.inf
    if condition > MAX_FIT_CONDITION:
        weakest = names[int(np.argmax(np.abs(vt[-1])))]
        raise DegenerateDataError(f"least squares: the points do not determine the {weakest} "
                                  f"(condition number {condition:.3g}, above the limit "
                                  f"{MAX_FIT_CONDITION:g}): vary the tool's yaw and position "
                                  f"more")
