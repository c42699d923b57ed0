"""Plane-aligned bounding boxes and top grasps (paper 002, section 4, eqs 10-13).

For each steep planar patch i of an object the grasp vector is
``g = n_s x n_i / |n_s x n_i|`` (eq 10): horizontal and in the patch's plane,
so the fingers close along ``u = n_s x g`` onto that patch. Its orientation
uncertainty ``sigma_g = u^T Sigma_g u`` (eq 13, rad^2) comes from propagating
the patch normal's covariance through eq 10 (eqs 11-12). Among the patches
whose grasp width fits the gripper the one with the least ``sigma_g`` wins;
the box is aligned with ``n_s``, ``g`` and ``u``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import ConvexHull, QhullError

from pointgrasp.geometry import cross3, plane_basis, unit
from pointgrasp.objects import SegmentedObject
from pointgrasp.patches import Patches
from pointgrasp.plane import Plane


@dataclass(frozen=True)
class GraspParams:
    """Grasp planning parameters (m)."""

    max_width: float = 0.15
    min_width: float = 0.0
    steep_cos: float = 0.5           # |n_i . n_s| below this: the patch is a side face
    base_snap: float = 0.025         # a lowest point this close to the plane: box reaches it
    trim_fraction: float = 0.005
    min_sigma2: float = 1e-6         # floor on a patch's residual variance (m^2)
    circle_rms: float = 0.002        # side points this close to a circle: a cylinder
    circle_max_radius: float = 0.15
    circle_min_arc_deg: float = 30.0


@dataclass(frozen=True)
class Box:
    """A box aligned with the supporting plane, camera frame.

    Attributes
    ----------
    center : ndarray, shape (3,)
        Centroid (m).
    size : ndarray, shape (3,)
        Extents along the rotation's columns: g, u, n_s (m).
    rotation : ndarray, shape (3, 3)
        ``R_cam_box``; columns g (grasp vector), u = n_s x g, n_s (plane normal).
    """

    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray

    def corners(self) -> np.ndarray:
        """The eight corners, shape (8, 3), camera frame (m)."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return self.center + (signs * self.size / 2) @ self.rotation.T


@dataclass(frozen=True)
class Grasp:
    """A top grasp, camera frame.

    Attributes
    ----------
    position : ndarray, shape (3,)
        Midpoint between the fingers: the box centroid (m).
    direction : ndarray, shape (3,)
        Grasp vector g (unit); the fingers close along ``n_s x g``.
    width : float
        Distance between the box faces parallel to g (m).
    sigma_g : float
        Orientation uncertainty of g, eq 13 (rad^2).
    feasible : bool
        Whether ``width`` fits the gripper's opening.
    patch_id : int
        The patch g came from; -1 when g came from the footprint outline.
    """

    position: np.ndarray
    direction: np.ndarray
    width: float
    sigma_g: float
    feasible: bool
    patch_id: int


def grasp_uncertainty(n_s: np.ndarray, eigenvalues: np.ndarray, eigenvectors: np.ndarray,
                      count: int, sigma2: float) -> tuple[np.ndarray, float]:
    """Grasp vector of a patch and its orientation uncertainty (eqs 10-13).

    Parameters
    ----------
    n_s : ndarray, shape (3,)
        Supporting-plane normal.
    eigenvalues : ndarray, shape (3,)
        The patch's point-covariance eigenvalues, descending (m^2).
    eigenvectors : ndarray, shape (3, 3)
        Matching columns; column 2 is the patch normal.
    count : int
        Points in the patch.
    sigma2 : float
        Residual variance of the points about the patch plane (m^2).

    Returns
    -------
    g : ndarray, shape (3,)
    sigma_g : float
        ``u^T Sigma_g u`` (rad^2).
    """
    n_i = eigenvectors[:, 2]
    cross = cross3(n_s, n_i)
    length = np.sqrt(cross @ cross)
    g = cross / length
    u = cross3(n_s, g)
    # n_i = n_hat + M s (eq 11), M = [e1 e2]; dg/ds = (I - g g^T) [n_s]x M / |n_s x n_hat|.
    M = eigenvectors[:, :2]
    skew = np.array([[0, -n_s[2], n_s[1]], [n_s[2], 0, -n_s[0]], [-n_s[1], n_s[0], 0]])
    jacobian = (np.eye(3) - np.outer(g, g)) @ skew @ M / length
    sigma_s = np.diag([sigma2 / (count * max(eigenvalues[0], 1e-12)),
                       sigma2 / (count * max(eigenvalues[1], 1e-12))])
    sigma_gg = jacobian @ sigma_s @ jacobian.T                       # eq 12
    return g, float(u @ sigma_gg @ u)                                # eq 13


def _extent(values: np.ndarray, trim: float) -> tuple[float, float]:
    """(low, high) of ``values`` ignoring a fraction ``trim`` at each end."""
    k = int(trim * len(values))
    if k == 0:
        return float(values.min()), float(values.max())
    part = np.partition(values, (k, len(values) - 1 - k))
    return float(part[k]), float(part[len(values) - 1 - k])


def box_along(points: np.ndarray, plane: Plane, g: np.ndarray,
              params: GraspParams) -> Box:
    """The box of ``points`` (N, 3) with axes g, n_s x g, n_s, standing on the plane if near it."""
    n_s = plane.normal
    u = cross3(n_s, g)
    lo_g, hi_g = _extent(points @ g, params.trim_fraction)
    lo_u, hi_u = _extent(points @ u, params.trim_fraction)
    heights = points @ n_s + plane.offset
    lo_h, hi_h = _extent(heights, params.trim_fraction)
    if lo_h < params.base_snap:
        lo_h = 0.0
    center = ((lo_g + hi_g) / 2) * g + ((lo_u + hi_u) / 2) * u + \
        ((lo_h + hi_h) / 2 - plane.offset) * n_s
    return Box(center, np.array([hi_g - lo_g, hi_u - lo_u, hi_h - lo_h]),
               np.stack([g, u, n_s], axis=1))


def fit_circle(xy: np.ndarray, iterations: int = 10) -> tuple[np.ndarray, float, float]:
    """Geometric least-squares circle through 2-D points.

    An algebraic (Kasa) fit starts Gauss-Newton on the radial residuals
    ``|p - c| - r``; the algebraic fit alone shrinks circles seen over a
    partial arc with noise.

    Parameters
    ----------
    xy : ndarray, shape (N, 2)
        Points (m), N >= 3.

    Returns
    -------
    center : ndarray, shape (2,)
    radius : float
    rms : float
        Root-mean-square radial residual (m).
    """
    xy = np.asarray(xy, dtype=float)
    design = np.column_stack([xy, np.ones(len(xy))])
    (a, b, c), *_ = np.linalg.lstsq(design, -(xy**2).sum(axis=1), rcond=None)
    center = np.array([-a / 2, -b / 2])
    radius = float(np.sqrt(max(center @ center - c, 0.0)))
    for _ in range(iterations):
        offset = xy - center
        distance = np.maximum(np.hypot(offset[:, 0], offset[:, 1]), 1e-12)
        residual = distance - radius
        jacobian = np.column_stack([-offset / distance[:, None], -np.ones(len(xy))])
        step, *_ = np.linalg.lstsq(jacobian, -residual, rcond=None)
        center, radius = center + step[:2], radius + step[2]
        if np.abs(step).max() < 1e-7:
            break
    residual = np.hypot(*(xy - center).T) - radius
    return center, float(radius), float(np.sqrt(np.mean(residual**2)))


def _cylinder_footprint(obj: SegmentedObject, patches: Patches, plane: Plane,
                        params: GraspParams):
    """Circle of an upright cylinder, in plane coordinates, or None.

    An object is taken for a cylinder when its side faces (steep patches)
    turn through at least ``circle_min_arc_deg`` about the vertical and a
    circle fits its non-top points within ``circle_rms``; or, with no side
    faces in view, when a circle fits its footprint's convex outline all round.

    Returns
    -------
    (basis, center, radius) or None
        ``basis`` (3, 2) spans the plane; ``center`` (2,) in its coordinates (m).
    """
    n_s = plane.normal
    basis = plane_basis(n_s)
    steep = [p for p in obj.patch_ids if abs(patches.normal[p] @ n_s) < params.steep_cos]
    if len(steep) >= 2:
        azimuth = np.unwrap(np.sort(np.arctan2(*(patches.normal[steep] @ basis)[:, ::-1].T)))
        if np.degrees(np.ptp(azimuth)) >= params.circle_min_arc_deg:
            top = [p for p in obj.patch_ids if p not in steep]
            center, radius, rms = fit_circle(obj.points[~np.isin(obj.patch_labels, top)] @ basis)
            if radius <= params.circle_max_radius and rms <= params.circle_rms:
                return basis, center, radius
    # Seen from above (no side faces): the footprint's outline may still be a circle.
    footprint = obj.points @ basis
    try:
        outline = footprint[ConvexHull(footprint).vertices]
    except QhullError:
        return None
    if len(outline) < 8:
        return None
    center, radius, rms = fit_circle(outline)
    angles = np.sort(np.arctan2(outline[:, 1] - center[1], outline[:, 0] - center[0]))
    largest_gap = np.max(np.diff(np.append(angles, angles[0] + 2 * np.pi)))
    if radius <= params.circle_max_radius and rms <= params.circle_rms and \
            largest_gap < np.radians(90):
        return basis, center, radius
    return None


def _outline_candidates(points: np.ndarray, plane: Plane, spacing: float):
    """Grasp vectors along the edges of the footprint's minimum-area rectangle.

    Used when no side face is visible (seen from straight above). The yaw of an
    outline edge of length L traced by points ``spacing`` apart is uncertain by
    about ``spacing / L`` rad, so ``sigma_g = (spacing / L)^2``.
    """
    basis = plane_basis(plane.normal)
    uv = (points @ basis).astype(np.float32)
    (_, _), (w, h), angle = cv2.minAreaRect(uv)
    theta = np.radians(angle)
    for direction_2d, length in (((np.cos(theta), np.sin(theta)), w),
                                 ((-np.sin(theta), np.cos(theta)), h)):
        yield unit(basis @ np.asarray(direction_2d)), (spacing / max(length, 1e-6)) ** 2


def plan_grasp(obj: SegmentedObject, patches: Patches, plane: Plane, spacing: float,
               params: GraspParams = GraspParams()) -> tuple[Box, Grasp]:
    """The box and grasp of one object.

    Parameters
    ----------
    obj : SegmentedObject
    patches : Patches
    plane : Plane
        Supporting plane; ``n_s`` is its normal.
    spacing : float
        Grid spacing at the object's depth (m), for the outline fallback.
    params : GraspParams

    Returns
    -------
    Box, Grasp
    """
    n_s = plane.normal
    candidates = []                    # (feasible, sigma_g, patch, box)
    for patch in obj.patch_ids:
        eigenvectors = patches.eigenvectors[patch]
        if abs(eigenvectors[:, 2] @ n_s) >= params.steep_cos:
            continue
        sigma2 = max(float(patches.eigenvalues[patch, 2]), params.min_sigma2)
        g, sigma_g = grasp_uncertainty(n_s, patches.eigenvalues[patch], eigenvectors,
                                       int(patches.count[patch]), sigma2)
        candidates.append((g, sigma_g, patch))
    if not candidates:
        candidates = [(g, s, -1) for g, s in _outline_candidates(obj.points, plane, spacing)]
    # A patch fixes both box axes: the fingers may close onto it (along its normal) or,
    # turned 90 degrees, across it. Width feasibility first, then the least uncertainty.
    scored = []
    for g, sigma_g, patch in candidates:
        for turned, direction in enumerate((g, cross3(n_s, g))):
            low, high = _extent(obj.points @ cross3(n_s, direction), params.trim_fraction)
            feasible = params.min_width <= high - low <= params.max_width
            scored.append((not feasible, sigma_g, turned, patch, direction, feasible))
    _, sigma_g, _, patch, g, feasible = min(scored, key=lambda item: item[:3])
    box = box_along(obj.points, plane, g, params)
    cylinder = _cylinder_footprint(obj, patches, plane, params)
    if cylinder is not None:
        # The back of a cylinder is never seen: its circle gives the true width and centre.
        basis, center, radius = cylinder
        height_center = box.center @ n_s
        box = Box(basis @ center + height_center * n_s,
                  np.array([2 * radius, 2 * radius, box.size[2]]), box.rotation)
        feasible = params.min_width <= 2 * radius <= params.max_width
    width = float(box.size[1])
    return box, Grasp(box.center.copy(), g, width, sigma_g, feasible, patch)

