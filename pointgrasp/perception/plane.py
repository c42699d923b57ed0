"""The dominant (supporting) plane: RANSAC, least-squares refit, uncertainty.

The RANSAC here is vectorised numpy seeded by a ``numpy.random.Generator``:
it repeats exactly for a given seed and, by scoring all hypotheses at once on
a random subset, runs in about 2 ms on 70 000 points, where Open3D's tensor
``segment_plane`` takes about 11 ms (and its legacy one does not repeat).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import cv2
import numpy as np

from pointgrasp.errors import NoPlaneError
from pointgrasp.perception.geometry import plane_basis


@dataclass(frozen=True)
class Plane:
    """A plane ``normal . p + offset = 0`` in the camera frame.

    Attributes
    ----------
    normal : ndarray, shape (3,)
        Unit normal, pointing toward the camera (the origin has positive distance).
    offset : float
        Distance of the camera from the plane (m).
    inlier_ratio : float
        Fraction of the points handed to the fit that lie within the threshold.
    inliers : ndarray, shape (N,), bool
        Consensus set of the final fit, over the points handed to the fit.
    rms : float
        Root-mean-square distance of the inliers from the plane (m).
    normal_covariance : ndarray, shape (3, 3)
        Covariance of the normal (rad^2, tangent to the unit sphere).
    offset_sigma : float
        Standard deviation of the plane's position at the inlier centroid (m).
    centroid : ndarray, shape (3,)
        Centroid of the inliers (m).
    outline : ndarray, shape (K, 3) or None
        The inliers' convex outline as half-planes in :attr:`basis`
        coordinates: (x, y) is inside when ``a x + b y + c <= 0`` for every
        row (a, b, c); None when the inliers span no area.
    """

    normal: np.ndarray
    offset: float
    inlier_ratio: float
    inliers: np.ndarray
    rms: float
    normal_covariance: np.ndarray
    offset_sigma: float
    centroid: np.ndarray
    outline: np.ndarray | None = None

    @property
    def normal_sigma_deg(self) -> float:
        """Largest standard deviation of the normal's direction (degrees)."""
        return float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(self.normal_covariance)[-1], 0))))

    @cached_property
    def basis(self) -> np.ndarray:
        """Two orthonormal in-plane directions, shape (3, 2): plane coordinates are
        ``points @ basis``."""
        return plane_basis(self.normal)

    def over(self, points: np.ndarray, margin: float = 0.01) -> np.ndarray:
        """Which ``points`` (N, 3) lie over the plane's extent (within ``margin`` m of it),
        shape (N,), bool; all when the outline is unknown."""
        if self.outline is None:
            return np.ones(len(points), bool)
        # (K, 3) edge normals in camera coordinates; (K, N) products reduce fast over K.
        edges = (self.basis @ self.outline[:, :2].T).T.astype(np.float32)
        signed = edges @ np.asarray(points, np.float32).T + \
            self.outline[:, 2:].astype(np.float32)
        return signed.max(axis=0) <= margin

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distances (m) of ``points`` (..., 3); positive on the camera's side."""
        return points @ self.normal + self.offset


def fit_plane_lsq(points: np.ndarray) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Total-least-squares plane through ``points`` (N, 3).

    Returns
    -------
    normal : ndarray, shape (3,)
        Unit normal, toward the camera origin.
    offset : float
    eigenvalues : ndarray, shape (3,)
        Of the point covariance, descending (m^2).
    eigenvectors : ndarray, shape (3, 3)
        Matching columns; the last one is the normal (unoriented).
    """
    points = np.asarray(points, dtype=np.float32)
    centroid = (np.ones(len(points), np.float32) @ points).astype(np.float64) / len(points)
    centered = points - centroid.astype(np.float32)
    covariance = (centered.T @ centered).astype(np.float64) / len(points)
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    eigenvalues, eigenvectors = eigenvalues[::-1], eigenvectors[:, ::-1]
    normal = eigenvectors[:, 2].copy()
    offset = -float(normal @ centroid)
    if offset < 0:
        normal, offset = -normal, -offset
    return normal, offset, eigenvalues, eigenvectors


def normal_covariance(eigenvalues: np.ndarray, eigenvectors: np.ndarray, count: int,
                      sigma2: float) -> np.ndarray:
    """Covariance (rad^2) of a least-squares plane normal.

    A plane fitted to ``count`` points with residual variance ``sigma2`` has
    its normal disturbed along each in-plane axis e_k with variance
    ``sigma2 / (count * lambda_k)`` (paper 002, eq. 11 and its reference [33]).

    Parameters
    ----------
    eigenvalues : ndarray, shape (3,)
        Point-covariance eigenvalues, descending (m^2).
    eigenvectors : ndarray, shape (3, 3)
        Matching eigenvector columns.
    """
    e1, e2 = eigenvectors[:, 0], eigenvectors[:, 1]
    l1, l2 = max(eigenvalues[0], 1e-12), max(eigenvalues[1], 1e-12)
    return sigma2 / count * (np.outer(e1, e1) / l1 + np.outer(e2, e2) / l2)


def segment_plane(points: np.ndarray, threshold: float = 0.01, iterations: int = 200,
                  rng: np.random.Generator | int | None = 0, score_sample: int = 800,
                  min_inliers: int = 500, min_inlier_ratio: float = 0.1,
                  refits: int = 1) -> Plane:
    """Find the dominant plane in ``points`` by RANSAC and refine it by least squares.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Camera-frame points (m).
    threshold : float
        Inlier distance (m).
    iterations : int
        RANSAC hypotheses (three-point samples).
    rng : Generator or int or None
        Randomness; an int seeds a new generator, so equal seeds give equal planes.
    score_sample : int
        Hypotheses are scored on this many random points; the best eight on
        about 10 000 evenly thinned points, which also serve the refits.
    min_inliers, min_inlier_ratio : int, float
        Fewer inliers than this, or a smaller fraction of the points, means
        there is no supporting plane.
    refits : int
        Least-squares refits, each on the consensus set of the previous
        plane, after the first fit to the RANSAC winner's consensus set.

    Raises
    ------
    NoPlaneError
        When no plane has enough inliers.
    """
    rng = np.random.default_rng(rng)
    points = np.asarray(points, dtype=np.float32)
    n = len(points)
    if n < max(3, min_inliers):
        raise NoPlaneError(f"only {n} points: too few for a plane")
    samples = points[rng.integers(0, n, size=(iterations, 3))]
    normals = np.cross(samples[:, 1] - samples[:, 0], samples[:, 2] - samples[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    good = norms > 1e-9
    if not np.any(good):
        raise NoPlaneError("all RANSAC samples were degenerate (collinear points)")
    normals = normals[good] / norms[good, None]
    offsets = -np.einsum("ij,ij->i", normals, samples[good, 0])
    # Score every hypothesis on a small random subset, the best few on many points.
    subset = points[rng.integers(0, n, size=min(score_sample, n))]
    scores = np.count_nonzero(np.abs(normals @ subset.T + offsets[:, None]) < threshold, axis=1)
    finalists = np.argsort(-scores, kind="stable")[:8]
    thinned = points[::max(1, n // 10000)]
    scores = np.count_nonzero(
        np.abs(normals[finalists] @ thinned.T + offsets[finalists, None]) < threshold, axis=1)
    best = int(finalists[np.argmax(scores)])
    normal, offset = normals[best], float(offsets[best])
    for _ in range(refits + 1):
        consensus = thinned[np.abs(thinned @ normal + np.float32(offset)) < threshold]
        if len(consensus) < 3:
            raise NoPlaneError("no plane: the RANSAC consensus set vanished on refitting")
        normal, offset, eigenvalues, eigenvectors = fit_plane_lsq(consensus)
        normal = normal.astype(np.float32)
    inliers = np.abs(points @ normal + np.float32(offset)) < threshold
    count = int(np.count_nonzero(inliers))
    if count < max(min_inliers, min_inlier_ratio * n):
        raise NoPlaneError(f"no plane: the best one holds {count} of {n} points "
                           f"({count / n:.1%}), too few for a supporting plane")
    normal = normal.astype(np.float64)
    normal /= np.linalg.norm(normal)
    residuals = consensus @ normal + offset
    sigma2 = float(np.mean(residuals**2))
    fitted = len(consensus)
    return Plane(normal=normal, offset=offset, inlier_ratio=count / n, inliers=inliers,
                 rms=float(np.sqrt(sigma2)),
                 normal_covariance=normal_covariance(eigenvalues, eigenvectors, fitted, sigma2),
                 offset_sigma=float(np.sqrt(sigma2 / fitted)),
                 centroid=(np.ones(fitted) @ consensus) / fitted,
                 outline=_outline(consensus, normal))


def _outline(points: np.ndarray, normal: np.ndarray) -> np.ndarray | None:
    """Half-plane equations (K, 3) of the convex hull of ``points`` in plane coordinates."""
    uv = (points @ plane_basis(normal)).astype(np.float32)
    # A 2 mm simplification keeps the outline convex and cuts its edges several-fold.
    hull = cv2.approxPolyDP(cv2.convexHull(uv), 0.002, True).reshape(-1, 2).astype(np.float64)
    if len(hull) < 3:
        return None
    edges = np.roll(hull, -1, axis=0) - hull
    normals = np.stack([edges[:, 1], -edges[:, 0]], axis=1)
    length = np.linalg.norm(normals, axis=1)
    if np.any(length == 0):
        return None
    normals /= length[:, None]
    inside = hull.mean(axis=0)
    normals *= np.where(np.einsum("kc,kc->k", normals, inside - hull) > 0, -1.0, 1.0)[:, None]
    return np.column_stack([normals, -np.einsum("kc,kc->k", normals, hull)])


def _narrow_width(points: np.ndarray) -> float:
    """Extent (m) of planar points (N, 3) across their narrower in-plane axis, 5-95 %."""
    sample = points[::max(1, len(points) // 2000)]
    centered = sample - sample.mean(axis=0)
    narrow_axis = np.linalg.svd(centered, full_matrices=False)[2][1]
    across = centered @ narrow_axis
    return float(np.percentile(across, 95) - np.percentile(across, 5))


def segment_supporting_plane(points: np.ndarray, threshold: float = 0.01,
                             iterations: int = 200, rng: np.random.Generator | int | None = 0,
                             min_inlier_ratio: float = 0.1, max_tilt_deg: float = 5.0,
                             min_rise: float = 0.15, min_width: float = 0.2) -> Plane:
    """The surface objects stand on: the dominant plane, or a parallel one well above it.

    A table seen from high up, with floor all around, can hold fewer points
    than the floor. So after the dominant plane is found, the points more than
    ``min_rise`` above it are searched for a plane tilted less than
    ``max_tilt_deg`` from it that still holds ``min_inlier_ratio`` of all the
    points and spans ``min_width`` (m) across its narrow side; the highest such
    plane is the supporting one. (The top of a box on the table is never that
    large, and a robot link close to the camera is never that wide.)

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Camera-frame points (m).
    threshold, iterations, rng, min_inlier_ratio
        As for :func:`segment_plane`.

    Returns
    -------
    Plane
        Its ``inliers`` and ``inlier_ratio`` refer to all of ``points``.
    """
    rng = np.random.default_rng(rng)
    points = np.asarray(points, dtype=np.float32)
    plane = segment_plane(points, threshold, iterations, rng,
                          min_inlier_ratio=min_inlier_ratio)
    needed = max(500, int(min_inlier_ratio * len(points)))
    for _ in range(3):                     # a floor, a table, a tray at most
        above = np.flatnonzero(plane.signed_distance(points) > min_rise)
        if len(above) < needed:
            break
        try:
            higher = segment_plane(points[above], threshold, iterations, rng,
                                   min_inliers=needed, min_inlier_ratio=0.0)
        except NoPlaneError:
            break
        if abs(higher.normal @ plane.normal) < np.cos(np.radians(max_tilt_deg)):
            break
        if _narrow_width(points[above[higher.inliers]]) < min_width:
            break
        inliers = np.zeros(len(points), bool)
        inliers[above[higher.inliers]] = True
        plane = replace(higher, inliers=inliers, inlier_ratio=float(inliers.mean()))
    return plane
