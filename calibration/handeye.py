"""A general eye-to-hand solver for 6-DOF data: a fixed camera, a target on the tool.

With ``T_base_tool`` (robot base -> tool flange, from the arm) and ``T_cam_target``
(target pose in the camera, from PnP) for N poses, find ``T_base_cam`` (the camera in
the base) and ``T_tool_target`` with ``T_base_tool_i T_tool_target = T_base_cam
T_cam_target_i``. A closed-form start (Park and Martin's rotation from the pairwise
motions, then linear least squares for the translation) is refined by nonlinear
least squares on all poses at once.

It needs rotations about two non-parallel axes: 4-DOF (x, y, z, yaw) motion leaves it
undetermined, which is why the SCARA and Dobot have their own methods
(``calibration.scara``, ``calibration.cartesian``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calibration.scara import CalibrationError, DegenerateDataError


@dataclass(frozen=True)
class EyeToHand:
    """``T_base_cam`` and ``T_tool_target`` (4, 4), and per-pose residuals (m, rad)."""

    T_base_cam: np.ndarray
    T_tool_target: np.ndarray
    translation_residuals: np.ndarray
    rotation_residuals: np.ndarray


def _sqrtm_inv(M: np.ndarray) -> np.ndarray:
    values, vectors = np.linalg.eigh(M)
    return vectors @ np.diag(1.0 / np.sqrt(values)) @ vectors.T


def _check(transforms, name: str) -> np.ndarray:
    T = np.asarray(transforms, float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise CalibrationError(f"{name}: need an (N, 4, 4) stack of transforms, got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise CalibrationError(f"{name}: a pose is NaN (a capture without the target?)")
    return T


def solve_eye_to_hand(T_base_tool, T_cam_target) -> EyeToHand:
    """Solve ``T_base_tool_i Y = X T_cam_target_i`` for X = T_base_cam, Y = T_tool_target.

    Raises CalibrationError for fewer than 3 poses or motions that turn about one axis only.
    """
    A_all, B_all = _check(T_base_tool, "T_base_tool"), _check(T_cam_target, "T_cam_target")
    if len(A_all) != len(B_all):
        raise CalibrationError(f"need matching poses, got {len(A_all)} and {len(B_all)}")
    if len(A_all) < 3:
        raise DegenerateDataError(f"{len(A_all)} poses, fewer than the 3 needed")
    # Y from the pairwise motions: (A_i^-1 A_j) Y = Y (B_i^-1 B_j), i.e. AX = XB.
    alphas, betas, pairs = [], [], []
    for i in range(len(A_all)):
        for j in range(i + 1, len(A_all)):
            A = np.linalg.inv(A_all[i]) @ A_all[j]
            B = np.linalg.inv(B_all[i]) @ B_all[j]
            alpha = Rotation.from_matrix(A[:3, :3]).as_rotvec()
            beta = Rotation.from_matrix(B[:3, :3]).as_rotvec()
            if np.linalg.norm(alpha) > np.radians(2):
                alphas.append(alpha)
                betas.append(beta)
                pairs.append((A, B))
    if len(alphas) < 2 or np.linalg.matrix_rank(np.array(alphas), tol=0.05) < 2:
        spread = (np.linalg.svd(np.array(alphas), compute_uv=False)[1] if len(alphas) >= 2
                  else 0.0)
        raise DegenerateDataError(f"the tool turned about one axis only (or too little: the "
                                  f"motions' second rotation axis spans {spread:.3f} rad, "
                                  f"below the minimum 0.05): a 6-DOF hand-eye fit needs "
                                  f"rotations about two different axes")
    M = sum(np.outer(b, a) for a, b in zip(alphas, betas, strict=True))
    R_Y = _sqrtm_inv(M.T @ M) @ M.T
    if np.linalg.det(R_Y) < 0:
        raise CalibrationError("degenerate rotations: no proper rotation fits the motions")
    # (R_A - I) t_Y = R_Y t_B - t_A for every pair.
    lhs = np.concatenate([A[:3, :3] - np.eye(3) for A, _ in pairs])
    rhs = np.concatenate([R_Y @ B[:3, 3] - A[:3, 3] for A, B in pairs])
    t_Y = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    Y = np.eye(4)
    Y[:3, :3], Y[:3, 3] = R_Y, t_Y
    X_each = [A @ Y @ np.linalg.inv(B) for A, B in zip(A_all, B_all, strict=True)]
    rotations = Rotation.from_matrix([x[:3, :3] for x in X_each]).mean().as_rotvec()
    x0 = np.concatenate([rotations, np.mean([x[:3, 3] for x in X_each], axis=0),
                         Rotation.from_matrix(R_Y).as_rotvec(), t_Y])

    def unpack(p):
        X, Yp = np.eye(4), np.eye(4)
        X[:3, :3], X[:3, 3] = Rotation.from_rotvec(p[:3]).as_matrix(), p[3:6]
        Yp[:3, :3], Yp[:3, 3] = Rotation.from_rotvec(p[6:9]).as_matrix(), p[9:12]
        return X, Yp

    def residual(p, scale=0.1):
        X, Yp = unpack(p)
        out = []
        for A, B in zip(A_all, B_all, strict=True):
            lhs_pose, rhs_pose = A @ Yp, X @ B
            out.append(lhs_pose[:3, 3] - rhs_pose[:3, 3])
            delta = lhs_pose[:3, :3].T @ rhs_pose[:3, :3]
            out.append(scale * Rotation.from_matrix(delta).as_rotvec())  # 1 rad ~ 10 cm
        return np.concatenate(out)

    solution = least_squares(residual, x0, loss="soft_l1", f_scale=0.01)
    X, Y = unpack(solution.x)
    r = residual(solution.x, scale=1.0).reshape(-1, 2, 3)
    return EyeToHand(X, Y, np.linalg.norm(r[:, 0], axis=1), np.linalg.norm(r[:, 1], axis=1))
