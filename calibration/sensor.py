"""Sensor uncertainty: sigma_RGB of the marker tracker and sigma_d of the depth sensor.

Paper 002, section 3.1. Both are pure functions on camera-frame points (m):

- :func:`sigma_rgb_from_line`: the marker is moved along a vertical line by the
  translational joint; an orthogonal-distance-regression line is fitted to the
  ArUco centres, and each centre's z is compared with the z of the point of its
  optical ray closest to that line.
- :func:`sigma_depth_from_plane`: the points of a plane (found by RANSAC and refitted
  by least squares, see ``pointgrasp.plane``) deviate from it along their optical
  rays; the deviations' spread is sigma_d.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class SensorCalibrationError(ValueError):
    """Too few or degenerate measurements to estimate a sensor's uncertainty."""


@dataclass(frozen=True)
class LineFit:
    """An orthogonal-distance-regression line ``point + t * direction`` (camera frame, m)."""

    point: np.ndarray
    direction: np.ndarray


def fit_line_odr(points: np.ndarray) -> LineFit:
    """Orthogonal-distance-regression (total least squares) line through points (N, 3), m."""
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
        raise SensorCalibrationError(f"need at least 3 points (N, 3), got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise SensorCalibrationError("points contain NaN or infinite values")
    center = points.mean(axis=0)
    _, singular, vt = np.linalg.svd(points - center, full_matrices=False)
    if singular[0] < 1e-9:
        raise SensorCalibrationError("the points do not span a line (all equal)")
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
        raise SensorCalibrationError(f"need at least 5 marker positions, got {len(points_rgb)}")
    line = fit_line_odr(points_rgb)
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
        raise SensorCalibrationError(f"need at least 100 plane points, got {len(points)}")
    deviations = depth_deviations(points, normal, offset)
    deviations = deviations[np.isfinite(deviations)]
    robust = 1.4826 * np.median(np.abs(deviations - np.median(deviations)))
    kept = deviations[np.abs(deviations - np.median(deviations)) <= trim * max(robust, 1e-6)]
    return float(np.std(kept))
