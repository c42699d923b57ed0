"""Hand-eye calibration of a SCARA arm for relative servoing: the shoulder axis in the camera.

Paper 002, section 3.3 and Appendix 2. Relative joint-space servoing needs only the
shoulder axis: its direction ``z_R`` and one point ``t_R`` on it, in the camera
frame (m).

- :func:`two_step`: ``z_R`` is the supporting plane's normal, and one shoulder
  rotation by a known angle gives ``t_R`` from eq 9,
  ``p_M(1) = R(z_R, dq2) (p_M(0) - t_R) + t_R``.
- :func:`fit_axis`: several shoulder rotations (at one or more elbow angles and
  heights) give circles about the axis: their plane's normal is ``z_R`` without
  assuming the table is perpendicular to the robot, and a least-squares circle
  centre gives ``t_R``; a track of the marker while the vertical joint moves gives
  the direction too. A bootstrap over the points estimates the result's uncertainty.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

MIN_ROTATION_RAD = math.radians(2.0)     # eq 9 amplifies marker noise by 1 / (2 sin(dq / 2))
MIN_CHORD_M = 0.005                      # a few times an RGB-D marker's noise at 1 m
MIN_ARC_CHORD_M = 0.02
MIN_TRACK_M = 0.02
# A shape must stand out of the noise the data show: an arc's RMS spread across its chord
# (what makes it a circle), a track's along its line, against the RMS noise pooled over
# the scatter that no true arc or line has (arcs out of their planes, the track across
# its line). Collinear points give at most 3.8 in 3000 simulated trials of 5-point arcs;
# the simulated calibrations give 10.7 or more.
MIN_SIGNAL_TO_NOISE = 5.0
NUMERIC_CONDITION_LIMIT = 1e9            # beyond it a shape is degenerate to rounding


class CalibrationError(ValueError):
    """The measurements cannot give a calibration; the message says what to redo."""


class DegenerateDataError(CalibrationError):
    """The measurements do not determine the result: too few, collinear, too small a
    motion. The message gives the measure and its limit, and what to redo."""


def spread(points: np.ndarray) -> np.ndarray:
    """Singular values (largest first) of the centred points (N, D): the RMS spread along
    each principal direction is ``spread / sqrt(N)``."""
    return np.linalg.svd(points - points.mean(axis=0), compute_uv=False)


def pooled_noise(planar: list[np.ndarray], linear: list[np.ndarray]) -> float | None:
    """RMS noise (m) of points that should lie each set in a plane (``planar``) or on a
    line (``linear``), from their scatter off them; None when no set has more points
    than its shape needs (an exact fit shows no noise)."""
    squares, dof = 0.0, 0
    for points in planar:
        squares += float(spread(points)[2] ** 2)
        dof += len(points) - 3
    for points in linear:
        squares += float(np.sum(spread(points)[1:] ** 2))
        dof += 2 * (len(points) - 2)
    return math.sqrt(squares / dof) if dof > 0 else None


def check_stands_out(points: np.ndarray, direction: int, noise: float | None, name: str,
                     what: str, redo: str) -> None:
    """Raise DegenerateDataError when the RMS spread of ``points`` along their principal
    direction ``direction`` (0-based) is within rounding of zero, or below
    :data:`MIN_SIGNAL_TO_NOISE` times ``noise``."""
    values = spread(points)
    rms = values[direction] / math.sqrt(len(points))
    if values[direction] <= values[0] / NUMERIC_CONDITION_LIMIT or values[0] == 0:
        raise DegenerateDataError(f"{name}: {what} is {rms * 1000:.3g} mm (0.0 times the "
                                  f"noise); {redo}")
    if noise is not None and noise > 0 and rms < MIN_SIGNAL_TO_NOISE * noise:
        raise DegenerateDataError(f"{name}: {what} is {rms * 1000:.2g} mm, {rms / noise:.1f} "
                                  f"times the noise the data show ({noise * 1000:.2g} mm), "
                                  f"below the minimum {MIN_SIGNAL_TO_NOISE:g}; {redo}")


@dataclass(frozen=True)
class AxisCalibration:
    """The shoulder axis in the camera frame.

    Attributes
    ----------
    z_axis : ndarray, shape (3,)
        Unit direction of the axis, pointing up (robot +z).
    point : ndarray, shape (3,)
        A point on the axis (m).
    method : str
    axis_sigma_deg : float
        Estimated standard error of the direction (degrees); NaN when unknown.
    point_sigma : float
        Estimated standard error of the point across the axis (m); NaN when unknown.
    residual_rms : float
        RMS distance (m) of the measurements from the model fitted.
    """

    z_axis: np.ndarray
    point: np.ndarray
    method: str
    axis_sigma_deg: float = float("nan")
    point_sigma: float = float("nan")
    residual_rms: float = float("nan")
    details: dict = field(default_factory=dict)

    def height(self, p_cam: np.ndarray) -> np.ndarray:
        """Height (m) of camera-frame points (N, 3) or (3,) along the axis (eq 4)."""
        return (np.asarray(p_cam) - self.point) @ self.z_axis

    def radial(self, p_cam: np.ndarray) -> np.ndarray:
        """Vector from the axis to each point, across the axis (eq 8), same shape as input."""
        p = np.asarray(p_cam) - self.point
        return p - np.multiply.outer(p @ self.z_axis, self.z_axis)

    def to_dict(self) -> dict:
        return {"method": self.method, "z_axis": self.z_axis.tolist(),
                "point": self.point.tolist(), "axis_sigma_deg": self.axis_sigma_deg,
                "point_sigma_m": self.point_sigma, "residual_rms_m": self.residual_rms,
                **self.details}


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) by ``angle`` (rad) about the direction ``axis`` (3,)."""
    axis = np.asarray(axis, float)
    return Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()


def _unit_up(direction: np.ndarray, up_hint: np.ndarray | None) -> np.ndarray:
    """``direction`` normalised and turned to agree with ``up_hint`` (or away from the
    camera's view direction: the camera looks down on the arm)."""
    direction = np.asarray(direction, float)
    norm = np.linalg.norm(direction)
    if not np.isfinite(norm) or norm < 1e-12:
        raise CalibrationError("the axis direction is undefined (zero or NaN normal)")
    direction = direction / norm
    hint = np.array([0.0, 0.0, -1.0]) if up_hint is None else np.asarray(up_hint, float)
    return direction if direction @ hint >= 0 else -direction


def _check_points(points: np.ndarray, name: str, count: int) -> np.ndarray:
    points = np.asarray(points, float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise CalibrationError(f"{name}: need marker positions of shape (N, 3), got "
                               f"{points.shape}")
    if len(points) < count:
        raise DegenerateDataError(f"{name}: {len(points)} marker positions, fewer than the "
                                  f"{count} needed")
    if not np.all(np.isfinite(points)):
        raise CalibrationError(f"{name}: a marker position is NaN (was the marker seen in "
                               f"every capture?)")
    return points


def two_step(plane_normal: np.ndarray, marker_before: np.ndarray, marker_after: np.ndarray,
             delta_q2: float) -> AxisCalibration:
    """Paper 002's two-step calibration.

    Parameters
    ----------
    plane_normal : ndarray, shape (3,)
        Supporting plane's normal in the camera frame, toward the camera (taken as
        the robot's up).
    marker_before, marker_after : ndarray, shape (3,)
        Marker centre before and after the shoulder rotation (camera frame, m).
    delta_q2 : float
        The shoulder rotation (rad), positive about the robot's +z.
    """
    z = _unit_up(plane_normal, plane_normal)
    m0, m1 = (_check_points(np.atleast_2d(m), "two_step", 1)[0]
              for m in (marker_before, marker_after))
    if not math.isfinite(delta_q2):
        raise CalibrationError(f"the shoulder rotation is {delta_q2}")
    if abs(delta_q2) < MIN_ROTATION_RAD:
        raise DegenerateDataError(f"a shoulder rotation of {abs(math.degrees(delta_q2)):.2f} "
                                  f"deg is below the minimum "
                                  f"{math.degrees(MIN_ROTATION_RAD):.0f} deg to define the "
                                  f"axis: rotate further")
    chord = m1 - m0
    across = float(np.linalg.norm(chord - (chord @ z) * z))
    if across < MIN_CHORD_M:
        raise DegenerateDataError(f"the marker moved {across * 1000:.1f} mm across the axis "
                                  f"during the shoulder rotation, below the minimum "
                                  f"{MIN_CHORD_M * 1000:.0f} mm: check that the shoulder "
                                  f"turned and the marker was tracked")
    R = rotation_about(z, delta_q2)
    # (I - R) t = m1 - R m0 is singular along z: the least-norm solution is one point on
    # the axis (the one closest to the camera centre); the along-axis part is free. Its
    # singular value there is rounding (1e-18..1e-16, the others are both 2 sin(dq/2)):
    # rcond drops it always, not only when rounding falls below lstsq's default cutoff
    # (else the marker noise along z, divided by it, returns as mm across the axis).
    t, *_ = np.linalg.lstsq(np.eye(3) - R, m1 - R @ m0, rcond=1e-9)
    t = t - (t @ z) * z
    predicted = R @ (m0 - t) + t
    return AxisCalibration(z, t, "two_step", residual_rms=float(np.linalg.norm(predicted - m1)),
                           details={"delta_q2_deg": math.degrees(delta_q2)})


def fit_circle_2d(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares circle through 2-D points (N, 2): centre (2,), radius, RMS residual (m).

    An algebraic (Kasa) fit, refined by Gauss-Newton on the geometric distances.
    """
    x, y = points[:, 0], points[:, 1]
    A = np.column_stack([2 * x, 2 * y, np.ones(len(x))])
    solution, *_ = np.linalg.lstsq(A, x * x + y * y, rcond=None)
    center = solution[:2]
    radius = math.sqrt(max(solution[2] + center @ center, 0.0))
    for _ in range(10):
        offsets = points - center
        distances = np.linalg.norm(offsets, axis=1)
        J = np.column_stack([-offsets / distances[:, None], -np.ones(len(points))])
        residual = distances - radius
        step, *_ = np.linalg.lstsq(J, -residual, rcond=None)
        center, radius = center + step[:2], radius + step[2]
        if np.linalg.norm(step) < 1e-10:
            break
    residual = np.linalg.norm(points - center, axis=1) - radius
    return center, float(radius), float(np.sqrt(np.mean(residual ** 2)))


def _basis(z: np.ndarray) -> np.ndarray:
    """Two unit vectors (2, 3) spanning the plane across ``z``."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(z, helper)
    u /= np.linalg.norm(u)
    return np.stack([u, np.cross(z, u)])


def _axis_from_arcs(arcs: list[np.ndarray]) -> np.ndarray:
    """Normal of the planes of the arcs: the smallest principal direction of their
    points, each arc centred on its own mean (arcs at different heights share it)."""
    centred = np.concatenate([arc - arc.mean(axis=0) for arc in arcs])
    return np.linalg.svd(centred, full_matrices=False)[2][2]


def _axis_from_arcs_and_track(arcs: list[np.ndarray], track: np.ndarray) -> np.ndarray:
    """The direction minimising the summed squares of the arcs' distances from their planes
    across it and of the track's distance from a line along it (total least squares)."""
    arc_scatter = sum((a - a.mean(axis=0)).T @ (a - a.mean(axis=0)) for a in arcs)
    centred = track - track.mean(axis=0)
    track_scatter = centred.T @ centred
    across_line = np.trace(track_scatter) * np.eye(3) - track_scatter
    return np.linalg.eigh(arc_scatter + across_line)[1][:, 0]


def _fit(arcs: list[np.ndarray], track: np.ndarray | None, plane_normal, direction_from: str):
    if direction_from == "arcs+track":
        z = _axis_from_arcs_and_track(arcs, track)
    elif direction_from == "arcs":
        z = _axis_from_arcs(arcs)
    elif direction_from == "track":
        centred = track - track.mean(axis=0)
        z = np.linalg.svd(centred, full_matrices=False)[2][0]
    else:
        z = plane_normal
    z = _unit_up(z, plane_normal)
    basis = _basis(z)
    centers, weights, residuals = [], [], []
    for arc in arcs:
        center_2d, _, rms = fit_circle_2d(arc @ basis.T)
        height = float(np.mean(arc @ z))
        centers.append(center_2d @ basis + height * z)
        weights.append(len(arc))
        residuals.append(rms)
    # Project the centres onto the plane through the camera centre across the axis.
    centers = np.array(centers)
    centers -= np.outer(centers @ z, z)
    point = np.average(centers, axis=0, weights=weights)
    return z, point, float(np.sqrt(np.average(np.square(residuals), weights=weights)))


def fit_axis(arcs: list[np.ndarray], track: np.ndarray | None = None,
             plane_normal: np.ndarray | None = None, bootstrap: int = 64,
             rng: np.random.Generator | int | None = 0, direction: str = "auto",
             ) -> AxisCalibration:
    """Least-squares shoulder axis from marker arcs, and optionally a vertical track.

    Parameters
    ----------
    arcs : list of ndarray, each (K, 3)
        Marker centres (camera frame, m) while only the shoulder turns; one array per
        elbow angle / height. Each needs >= 3 points spanning >= 10 degrees of arc.
    track : ndarray, shape (N, 3), optional
        Marker centres while only the vertical joint moves.
    plane_normal : ndarray, shape (3,), optional
        Supporting plane's normal toward the camera: gives the sign of "up" (and the
        direction when nothing else can).
    bootstrap : int
        Resamplings of the points for the uncertainty estimate (0 to skip).
    direction : {"auto", "arcs", "arcs+track", "track", "plane"}
        What gives the axis direction. ``auto``: the arcs' planes alone when there are
        two or more arcs (an RGB-D camera's noise lies mostly along its rays, which the
        short vertical track turns into direction error), the arcs and the track
        together with one arc, the track or the plane normal when that is all there is.

    Returns
    -------
    AxisCalibration
        Direction as ``direction`` says (``arcs+track``: total least squares over the
        arcs' planes and the track's line); the point from the circle centres.
    """
    arcs, track = _check_measurements(arcs, track)
    direction_from = _direction_source(direction, arcs, track, plane_normal)
    z, point, rms = _fit(arcs, track, plane_normal, direction_from)
    axis_sigma, point_sigma = _bootstrap(arcs, track, plane_normal, direction_from, z, point,
                                         bootstrap, np.random.default_rng(rng))
    return AxisCalibration(z, point, "least_squares", axis_sigma, point_sigma, rms,
                           details={"direction_from": direction_from, "arcs": len(arcs),
                                    "points": sum(len(a) for a in arcs)})


def _check_measurements(arcs: list[np.ndarray], track: np.ndarray | None
                        ) -> tuple[list[np.ndarray], np.ndarray | None]:
    """The arcs and the track as float arrays, refused when too few, too short, or not
    standing out of their noise (see :func:`fit_axis`)."""
    if not arcs:
        raise DegenerateDataError("no shoulder rotations measured (0 arcs, fewer than the 1 "
                                  "needed): rotate the shoulder at least 3 times by a few "
                                  "degrees")
    arcs = [_check_points(arc, f"arc {k}", 3) for k, arc in enumerate(arcs)]
    for k, arc in enumerate(arcs):
        chord = np.linalg.norm(arc.max(axis=0) - arc.min(axis=0))
        if chord < MIN_ARC_CHORD_M:
            raise DegenerateDataError(f"arc {k}: the marker moved {chord * 1000:.1f} mm, below "
                                      f"the minimum {MIN_ARC_CHORD_M * 1000:.0f} mm; rotate "
                                      f"the shoulder over a wider angle (>= 10 deg)")
    if track is not None:
        track = _check_points(track, "vertical track", 3)
        travel = np.linalg.norm(track.max(axis=0) - track.min(axis=0))
        if travel < MIN_TRACK_M:
            raise DegenerateDataError(f"vertical track: the marker moved {travel * 1000:.1f} mm "
                                      f"(its positions are at one height), below the minimum "
                                      f"{MIN_TRACK_M * 1000:.0f} mm; move the vertical joint "
                                      f"further")
    noise = pooled_noise(arcs, [] if track is None else [track])
    for k, arc in enumerate(arcs):
        check_stands_out(arc, 1, noise, f"arc {k}", "the marker positions are (nearly) "
                         "collinear: their RMS spread across the chord",
                         "rotate the shoulder over a wider angle")
    if track is not None:
        check_stands_out(track, 0, noise, "vertical track", "the marker's RMS travel "
                         "(are its positions at one height?)", "move the vertical joint "
                         "further")
    return arcs, track


def _direction_source(direction: str, arcs: list[np.ndarray], track: np.ndarray | None,
                      plane_normal: np.ndarray | None) -> str:
    """What gives the axis direction (see ``direction`` of :func:`fit_axis`)."""
    total = sum(len(a) for a in arcs)
    if direction != "auto":
        if direction not in ("arcs", "arcs+track", "track", "plane"):
            raise ValueError(f"unknown direction source {direction!r}")
        if "track" in direction and track is None:
            raise CalibrationError(f"direction={direction!r} needs a vertical track")
        direction_from = direction
    elif total >= 4:
        direction_from = "arcs" if track is None or len(arcs) >= 2 else "arcs+track"
    else:
        direction_from = "track" if track is not None else "plane"
    if direction_from == "plane" and plane_normal is None:
        raise DegenerateDataError(f"cannot tell the axis direction from {total} marker "
                                  f"positions (4 needed) without a vertical track or the "
                                  f"plane normal")
    return direction_from


def _bootstrap(arcs: list[np.ndarray], track: np.ndarray | None,
               plane_normal: np.ndarray | None, direction_from: str, z: np.ndarray,
               point: np.ndarray, count: int, rng: np.random.Generator) -> tuple[float, float]:
    """RMS angle (deg) of the direction and RMS distance (m) of the point across the axis
    over ``count`` resamplings of the points; NaN for either when fewer than 8 resamplings
    give a fit (or ``count`` is 0)."""
    zs, points = [], []
    for _ in range(count):
        resampled = [arc[rng.integers(0, len(arc), len(arc))] for arc in arcs]
        resampled_track = None if track is None else track[rng.integers(0, len(track),
                                                                        len(track))]
        try:
            z_b, p_b, _ = _fit(resampled, resampled_track, plane_normal, direction_from)
        except (np.linalg.LinAlgError, FloatingPointError):
            continue
        if np.linalg.matrix_rank(np.concatenate(resampled) - point) < 2:
            continue
        zs.append(z_b)
        points.append(p_b - ((p_b - point) @ z) * z)     # compare across the axis only
    if len(zs) < 8:
        return float("nan"), float("nan")
    angles = np.degrees(np.arccos(np.clip(np.array(zs) @ z, -1, 1)))
    return (float(np.sqrt(np.mean(angles ** 2))),
            float(np.sqrt(np.mean(np.sum((np.array(points) - point) ** 2, 1)))))
