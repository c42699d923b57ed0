"""Sensor errors: sigma_RGB of the marker tracker, sigma_d and the radial bend of the depth.

Paper 002, section 3.1, and a depth bend the papers do not model. Pure functions on
camera-frame points (m) or depth images:

- :func:`sigma_rgb_from_line`: the marker is moved along a vertical line by the
  translational joint; an orthogonal-distance-regression line is fitted to the
  ArUco centres, and each centre's z is compared with the z of the point of its
  optical ray closest to that line.
- :func:`fit_depth_bend`: the radial bend of the depth, from one view of a plane.
- :func:`sigma_depth_from_plane`: the points of a plane (found by RANSAC and refitted
  by least squares, see ``pointgrasp.perception.plane``) deviate from it along their optical
  rays; the deviations' spread is sigma_d.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from calibration.scara import DegenerateDataError, check_stands_out, pooled_noise


class SensorCalibrationError(ValueError):
    """Too few or degenerate measurements to estimate a sensor's uncertainty."""


class DegenerateSensorDataError(SensorCalibrationError, DegenerateDataError):
    """Too few points, or points that do not span the shape measured (a line, a plane);
    the message gives the measure and its limit."""


@dataclass(frozen=True)
class LineFit:
    """An orthogonal-distance-regression line ``point + t * direction`` (camera frame, m)."""

    point: np.ndarray
    direction: np.ndarray


def fit_line_odr(points: np.ndarray) -> LineFit:
    """Orthogonal-distance-regression (total least squares) line through points (N, 3), m."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise SensorCalibrationError(f"need points of shape (N, 3), got {points.shape}")
    if len(points) < 3:
        raise DegenerateSensorDataError(f"{len(points)} points, fewer than the 3 needed")
    if not np.all(np.isfinite(points)):
        raise SensorCalibrationError("points contain NaN or infinite values")
    center = points.mean(axis=0)
    _, singular, vt = np.linalg.svd(points - center, full_matrices=False)
    if singular[0] < 1e-9:
        raise DegenerateSensorDataError(f"the points do not span a line (all equal: spread "
                                        f"{singular[0]:.2g} m)")
    return LineFit(center, vt[0])


def ray_z_at_line(points: np.ndarray, line: LineFit) -> np.ndarray:
    """z (m) of the point of each point's optical ray closest to ``line``, shape (N,).

    The ray of a camera-frame point ``p`` runs from the optical centre through ``p``.
    """
    points = np.asarray(points, dtype=float)
    rays = points / np.linalg.norm(points, axis=1, keepdims=True)
    d, p0 = line.direction, line.point
    # Closest points of ray s * r and line p0 + t * d: solve the 2x2 normal equations.
    rd = rays @ d
    denominator = 1.0 - rd ** 2
    if np.any(denominator < 1e-9):
        raise SensorCalibrationError("a point's optical ray is parallel to the line")
    s = (rays @ p0 - rd * (d @ p0)) / denominator
    return s * rays[:, 2]


def sigma_rgb_from_line(points_rgb: np.ndarray) -> float:
    """sigma_RGB (m): spread of ArUco z along the optical rays about an ODR line.

    Parameters
    ----------
    points_rgb : ndarray, shape (N, 3)
        Marker centres from the marker tracker alone (camera frame, m) while the
        marker moves along a straight (vertical) line; N >= 5.

    Returns
    -------
    float
        RMS (m) of ``z_RGB - z_ray``, where ``z_ray`` is the z of the point of the
        centre's optical ray closest to the fitted line (the line fit takes out their
        mean, so this is their standard deviation).
    """
    points_rgb = np.asarray(points_rgb, dtype=float)
    if len(points_rgb) < 5:
        raise DegenerateSensorDataError(f"{len(points_rgb)} marker positions, fewer than the 5 "
                                        f"needed")
    line = fit_line_odr(points_rgb)
    try:
        check_stands_out(points_rgb, 0, pooled_noise([], [points_rgb]), "marker line",
                         "the marker's RMS travel along the line (were its positions at one "
                         "height?)", "move the vertical joint further")
    except DegenerateDataError as exc:
        raise DegenerateSensorDataError(str(exc)) from None
    errors = points_rgb[:, 2] - ray_z_at_line(points_rgb, line)
    return float(np.sqrt(np.mean(errors ** 2)))


def depth_deviations(points: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """z deviations (m) of points (N, 3) from the plane ``normal . p + offset = 0`` along
    their optical rays: ``z_point - z_plane_on_ray``, shape (N,)."""
    points = np.asarray(points, dtype=float)
    normal = np.asarray(normal, dtype=float)
    along = points @ normal
    if np.any(np.abs(along) < 1e-12):
        raise SensorCalibrationError("a point's optical ray is parallel to the plane")
    # The ray s * p meets the plane at s = -offset / (n . p); z scales by s.
    scale = -offset / along
    return points[:, 2] * (1.0 - scale)


def sigma_depth_from_plane(points: np.ndarray, normal: np.ndarray, offset: float,
                           trim: float = 3.5) -> float:
    """sigma_d (m): spread of a plane's points about it, along their optical rays.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Inliers of the plane (camera frame, m); N >= 100.
    normal, offset
        The plane, ``normal . p + offset = 0``, from a RANSAC fit refined by least squares.
    trim : float
        Deviations beyond ``trim`` robust standard deviations (MAD) are left out, so
        that the odd mixed pixel at an edge does not inflate the estimate.
    """
    points = np.asarray(points, dtype=float)
    if len(points) < 100:
        raise DegenerateSensorDataError(f"{len(points)} plane points, fewer than the 100 "
                                        f"needed")
    deviations = depth_deviations(points, normal, offset)
    deviations = deviations[np.isfinite(deviations)]
    robust = 1.4826 * np.median(np.abs(deviations - np.median(deviations)))
    kept = deviations[np.abs(deviations - np.median(deviations)) <= trim * max(robust, 1e-6)]
    return float(np.std(kept))


def radius2_image(shape: tuple[int, int], cx: float, cy: float) -> np.ndarray:
    """Squared distance of each pixel from (cx, cy), 1 at the corners of a centred image,
    shape (H, W): the variable of the depth bend."""
    h, w = shape
    v, u = np.mgrid[0:h, 0:w]
    return ((u - cx) ** 2 + (v - cy) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)


@dataclass(frozen=True)
class DepthBend:
    """A radial depth bend, ``depth_measured = depth_true * (1 + k r^2)``.

    ``rms_before`` and ``rms_after``: the plane's residual RMS (m) before and after it is
    taken out.
    """

    k: float
    rms_before: float
    rms_after: float


def fit_depth_bend(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                   plane_mask: np.ndarray, bound: float = 0.05) -> DepthBend:
    """The radial bend of a depth camera from one view of a plane.

    A wrong focal length, principal point or depth scale map a plane to a plane (they are
    linear in the points); a bend ``1 + k r^2`` does not. So ``k`` is the value that
    makes the plane's pixels, divided by the bend, most planar (the least eigenvalue
    of their scatter), searched within ``+-bound``.

    Parameters
    ----------
    depth : ndarray, shape (H, W)
        Depth along the optical axis (m), 0 where none.
    fx, fy, cx, cy : float
        The intrinsics (px).
    plane_mask : ndarray of bool, shape (H, W)
        Pixels of the plane (RANSAC inliers); they should cover much of the image.
    """
    from scipy.optimize import minimize_scalar

    mask = np.asarray(plane_mask, bool) & (depth > 0)
    if np.count_nonzero(mask) < 1000:
        raise DegenerateSensorDataError(f"{np.count_nonzero(mask)} plane pixels, fewer than "
                                        f"the 1000 needed")
    v, u = np.nonzero(mask)
    z = depth[mask].astype(float)
    points = np.column_stack([(u - cx) / fx * z, (v - cy) / fy * z, z])
    r2 = radius2_image(depth.shape, cx, cy)[mask]

    def residual_ms(k: float) -> float:
        corrected = points / (1.0 + k * r2)[:, None]
        corrected -= corrected.mean(axis=0)
        return float(np.linalg.svd(corrected, compute_uv=False)[-1] ** 2 / len(corrected))

    best = minimize_scalar(residual_ms, bounds=(-bound, bound), method="bounded",
                           options={"xatol": 1e-6})
    flat = residual_ms(0.0)
    if flat <= best.fun:                   # no bend: the search stops within xatol of 0
        return DepthBend(0.0, math.sqrt(flat), math.sqrt(flat))
    return DepthBend(float(best.x), math.sqrt(flat), math.sqrt(best.fun))
