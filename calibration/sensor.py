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
from dataclasses import dataclass, replace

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


# --- the depth scale from the arm's commanded displacements -----------------------------------
DEPTH_OUTLIER_FACTOR = 4.0       # a point this many sigmas off (deleted residual) is dropped
DEPTH_OUTLIER_FLOOR_M = 0.001    # sigma taken as at least this (sub-mm noise: no outliers)


@dataclass(frozen=True)
class DepthScale:
    """A depth sensor's scale, ``measured depth = scale x true depth`` (+ ``offset``).

    Attributes
    ----------
    scale, std : float
        The scale and its standard error (from the residuals).
    n : int
        Points used (after ``rejected`` outlying ones were dropped).
    residual_rms : float
        RMS (m) of the points' 3-D residuals about the fit.
    offset, offset_std : float
        Depth offset (m) and its standard error; 0 and NaN when not fitted.
    """

    scale: float
    std: float
    n: int
    residual_rms: float
    rejected: int = 0
    offset: float = 0.0
    offset_std: float = float("nan")

    def to_dict(self) -> dict:
        return {"scale": self.scale, "std": self.std, "n": self.n,
                "residual_rms_mm": 1000 * self.residual_rms, "rejected": self.rejected,
                "offset_mm": 1000 * self.offset, "offset_std_mm": 1000 * self.offset_std}


def fit_depth_scale(measured: np.ndarray, commanded: np.ndarray, with_offset: bool = False,
                    reject: bool = True) -> DepthScale:
    """The depth scale from depth-only marker positions at known commanded displacements.

    A depth scale ``s`` scales depth-only points (the pixel's ray times the depth) about
    the camera centre, so their displacements are ``s`` times the true ones, which the
    arm commanded. The fit is ``measured_i = a + s R commanded_i`` over all points at
    once (every pair's displacement enters, each point once), ``R`` the unknown rotation
    robot -> camera: for a 1-D track (commanded distances along one unknown direction,
    ``b = s u``) a linear least-squares line, for 3-D steps Umeyama's similarity.

    Parameters
    ----------
    measured : ndarray, shape (N, 3)
        Depth-only marker centres (camera frame, m): ``(x/z, y/z, 1) * depth``.
    commanded : ndarray, shape (N,) or (N, 3)
        Where the arm was sent (m): distances along the track, or robot-frame positions.
    with_offset : bool
        Also fit a depth offset ``o`` (``measured depth = s true + o``), 1-D tracks only:
        ``measured_i = a + t_i b + o ray_i``. Displacements see it only through the
        change of the rays along the track, so it is poorly determined (``offset_std``).
    reject : bool
        Drop, one at a time, the point whose leaving out lowers the squared residuals by
        over ``DEPTH_OUTLIER_FACTOR^2`` times the 3 sigma^2 noise explains (sigma at least
        ``DEPTH_OUTLIER_FLOOR_M``): a step lost, a marker half hidden. At least 4
        points are kept.

    Raises
    ------
    DegenerateSensorDataError
        Fewer than 4 points (5 with the offset), or commanded positions that do not spread.
    """
    measured = np.asarray(measured, dtype=float)
    commanded = np.asarray(commanded, dtype=float)
    if measured.ndim != 2 or measured.shape[1] != 3 or len(commanded) != len(measured):
        raise SensorCalibrationError(f"need measured (N, 3) and commanded (N,) or (N, 3), got "
                                     f"{measured.shape} and {commanded.shape}")
    if not (np.all(np.isfinite(measured)) and np.all(np.isfinite(commanded))):
        raise SensorCalibrationError("depth-scale points contain NaN or infinite values")
    if with_offset and commanded.ndim != 1:
        raise SensorCalibrationError("a depth offset is fitted on a 1-D track only")
    keep = np.ones(len(measured), bool)
    while True:
        fit, residuals = _depth_scale_once(measured[keep], commanded[keep], with_offset)
        if not reject or keep.sum() <= 4 + with_offset:
            break
        # Leave each point out in turn: an outlier at the end of the travel pulls the
        # line toward itself, but leaving it out drops the squared residuals by far
        # more than the ~3 sigma^2 (one point's 3 coordinates) that noise explains.
        total = float(np.sum(residuals ** 2))
        best, drop = None, 0.0
        for index in np.flatnonzero(keep):
            trial = keep.copy()
            trial[index] = False
            without = _depth_scale_once(measured[trial], commanded[trial], with_offset)[1]
            sigma2 = float(np.sum(without ** 2)) / (3 * trial.sum() - 6 - with_offset)
            gain = (total - float(np.sum(without ** 2))) / max(
                3 * sigma2, DEPTH_OUTLIER_FLOOR_M ** 2)
            if gain > drop:
                best, drop = index, gain
        if best is None or drop <= DEPTH_OUTLIER_FACTOR ** 2:
            break
        keep[best] = False
    return replace(fit, rejected=int(np.count_nonzero(~keep)))


def _depth_scale_once(measured: np.ndarray, commanded: np.ndarray, with_offset: bool
                      ) -> tuple[DepthScale, np.ndarray]:
    """One least-squares fit of :func:`fit_depth_scale`: the result and residuals (N, 3)."""
    n = len(measured)
    if n < 4 + with_offset:
        raise DegenerateSensorDataError(f"{n} depth-scale points, fewer than the "
                                        f"{4 + with_offset} needed")
    centred_m = measured - measured.mean(axis=0)
    if commanded.ndim == 1:
        spread = float(np.sum((commanded - commanded.mean()) ** 2))
    else:
        spread = float(np.sum((commanded - commanded.mean(axis=0)) ** 2))
    if spread < 1e-8:
        raise DegenerateSensorDataError(f"the commanded positions spread {math.sqrt(spread):.2g}"
                                        f" m: move the arm further")
    if commanded.ndim == 1:
        return _line_scale(measured, commanded, with_offset)
    # Umeyama: the similarity's scale is trace(S D) / spread of the commanded points.
    centred_c = commanded - commanded.mean(axis=0)
    u, singular, vt = np.linalg.svd(centred_m.T @ centred_c)
    signs = np.array([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    scale = float(singular @ signs) / spread
    rotation = u @ np.diag(signs) @ vt
    residuals = centred_m - scale * centred_c @ rotation.T
    dof = 3 * n - 7
    sigma2 = float(np.sum(residuals ** 2)) / max(dof, 1)
    rms = math.sqrt(float(np.mean(np.sum(residuals ** 2, axis=1))))
    return DepthScale(scale, math.sqrt(sigma2 / spread), n, rms), residuals


def _line_scale(measured: np.ndarray, t: np.ndarray, with_offset: bool
                ) -> tuple[DepthScale, np.ndarray]:
    """The 1-D track's linear fit ``measured_i = a + t_i b (+ o ray_i)``; scale ``|b|``."""
    n = len(measured)
    rays = measured / measured[:, 2:3]
    # Unknowns a (3), b (3)[, o]: the three coordinates' equations stacked.
    design = np.zeros((3 * n, 7 if with_offset else 6))
    for axis in range(3):
        rows = slice(axis, 3 * n, 3)
        design[rows, axis] = 1.0
        design[rows, 3 + axis] = t
        if with_offset:
            design[rows, 6] = rays[:, axis]
    target = measured.reshape(-1)
    solution, *_ = np.linalg.lstsq(design, target, rcond=None)
    residuals = (target - design @ solution).reshape(n, 3)
    dof = 3 * n - design.shape[1]
    sigma2 = float(np.sum(residuals ** 2)) / dof
    covariance = sigma2 * np.linalg.pinv(design.T @ design)
    b = solution[3:6]
    scale = float(np.linalg.norm(b))
    direction = b / scale
    std = math.sqrt(float(direction @ covariance[3:6, 3:6] @ direction))
    rms = math.sqrt(float(np.mean(np.sum(residuals ** 2, axis=1))))
    if with_offset:
        return DepthScale(scale, std, n, rms, offset=float(solution[6]),
                          offset_std=math.sqrt(float(covariance[6, 6]))), residuals
    return DepthScale(scale, std, n, rms), residuals
