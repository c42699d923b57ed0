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

from pointgrasp.perception.geometry import cross3, unit
from pointgrasp.perception.objects import SegmentedObject
from pointgrasp.perception.patches import Patches
from pointgrasp.perception.plane import Plane


@dataclass(frozen=True)
class GraspParams:
    """Grasp planning parameters (m)."""

    max_width: float = 0.15          # the gripper's largest opening
    min_width: float = 0.0
    clearance: float = 0.01          # opening beyond the width needed to pass over the object
    steep_cos: float = 0.5           # |n_i . n_s| below this: the patch is a side face
    base_snap: float = 0.025         # a lowest point this close to the plane: box reaches it
    trim_fraction: float = 0.005
    min_sigma2: float = 1e-6         # floor on a patch's residual variance (m^2)
    circle_rms: float = 0.002        # side points this close to a circle: a cylinder
    circle_max_radius: float = 0.15
    circle_min_arc_deg: float = 30.0
    circle_max_step_deg: float = 45.0

    def fits(self, width: float) -> bool:
        """Whether an object ``width`` (m) across can be grasped: the gripper must open
        to the width plus the clearance."""
        return self.min_width <= width and width + self.clearance <= self.max_width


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
        Grasp vector g (unit).
    closing : ndarray, shape (3,)
        ``n_s x g``: the fingers close along it, one ``width / 2`` each side.
    width : float
        Distance between the box faces parallel to g (m).
    sigma_g : float
        Orientation uncertainty of g, eq 13 (rad^2).
    feasible : bool
        Whether the gripper opens to ``width`` plus the clearance.
    patch_id : int
        The patch whose normal fixed the box axes (the fingers close onto it, or
        across it when turned 90 degrees to fit); -1 when the footprint outline did.
    """

    position: np.ndarray
    direction: np.ndarray
    closing: np.ndarray
    width: float
    sigma_g: float
    feasible: bool
    patch_id: int


def grasp_uncertainty(n_s: np.ndarray, eigenvalues: np.ndarray, eigenvectors: np.ndarray,
                      count: np.ndarray, sigma2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Grasp vectors of patches and their orientation uncertainty (eqs 10-13).

    Parameters
    ----------
    n_s : ndarray, shape (3,)
        Supporting-plane normal.
    eigenvalues : ndarray, shape (P, 3)
        Each patch's point-covariance eigenvalues, descending (m^2).
    eigenvectors : ndarray, shape (P, 3, 3)
        Matching columns; column 2 is the patch normal.
    count : ndarray, shape (P,)
        Points per patch.
    sigma2 : ndarray, shape (P,)
        Residual variance of the points about each patch plane (m^2).

    Returns
    -------
    g : ndarray, shape (P, 3)
        ``n_s x n_i / |n_s x n_i|`` (eq 10).
    sigma_g : ndarray, shape (P,)
        ``u^T Sigma_g u`` with ``u = n_s x g`` (eq 13, rad^2).
    """
    n_i = eigenvectors[:, :, 2]
    cross = np.cross(n_s, n_i)
    length = np.linalg.norm(cross, axis=1)
    g = cross / length[:, None]
    # n_i = n_hat + M s (eq 11) with M = [e1 e2] and Sigma_s = diag(sigma2 / (N lambda_k));
    # dg/ds = (I - g g^T) [n_s]x M / |n_s x n_hat|, and u is orthogonal to g, so
    # u^T dg/ds = u^T [n_s]x M / |n_s x n_hat| = g^T M / |n_s x n_hat|, since
    # u^T (n_s x v) = v . (u x n_s) = v . g  (eq 12 projected as eq 13 needs it).
    u_jacobian = np.einsum("pc,pck->pk", g, eigenvectors[:, :, :2]) / length[:, None]
    sigma_s = sigma2[:, None] / (count[:, None] * np.maximum(eigenvalues[:, :2], 1e-12))
    return g, np.einsum("pk,pk->p", u_jacobian**2, sigma_s)               # eq 13


def _extents(values: np.ndarray, trim: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-row (low, high) of ``values`` (K, N), ignoring a fraction ``trim`` at each end."""
    n = values.shape[1]
    k = int(trim * n)
    part = np.partition(values, (k, n - 1 - k), axis=1)
    return part[:, k].astype(float), part[:, n - 1 - k].astype(float)


def _box(rotation: np.ndarray, low: np.ndarray, high: np.ndarray, plane: Plane,
         params: GraspParams) -> Box:
    """The box with axes ``rotation``'s columns and extents ``low``..``high`` along them
    (the third axis is n_s), reaching down to the plane when it comes near it."""
    low, high = low.copy(), high.copy()
    low[2] += plane.offset                # heights above the plane
    high[2] += plane.offset
    if low[2] < params.base_snap:
        low[2] = 0.0
    middle = (low + high) / 2
    middle[2] -= plane.offset
    return Box(rotation @ middle, high - low, rotation)


def _solve3(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve a 3x3 system by Cramer's rule (numpy's solver costs ~50 us per call)."""
    c0, c1, c2 = A[:, 0], A[:, 1], A[:, 2]
    det = c0 @ cross3(c1, c2)
    # Hadamard's bound |det| <= |c0||c1||c2| makes the singularity test scale-free.
    if abs(det) <= 1e-15 * np.sqrt((c0 @ c0) * (c1 @ c1) * (c2 @ c2)):
        return np.zeros(3)
    return np.array([b @ cross3(c1, c2), c0 @ cross3(b, c2), c0 @ cross3(c1, b)]) / det


def fit_circle(xy: np.ndarray, iterations: int = 4,
               give_up_rms: float = np.inf) -> tuple[np.ndarray, float, float]:
    """Geometric least-squares circle through 2-D points.

    An algebraic (Kasa) fit starts Gauss-Newton on the radial residuals
    ``|p - c| - r``; the algebraic fit alone shrinks circles seen over a
    partial arc with noise.

    Parameters
    ----------
    xy : ndarray, shape (N, 2)
        Points (m), N >= 3.
    iterations : int
        Gauss-Newton steps at most (it converges in two or three).
    give_up_rms : float
        Return the algebraic fit when its residual exceeds this (m): no circle.

    Returns
    -------
    center : ndarray, shape (2,)
    radius : float
    rms : float
        Root-mean-square radial residual (m).
    """
    origin = np.ones(len(xy)) @ np.asarray(xy, dtype=float) / len(xy)
    xy = np.asarray(xy, dtype=float) - origin       # centred: well-conditioned equations
    design = np.column_stack([xy, np.ones(len(xy))])
    a, b, c = _solve3(design.T @ design, design.T @ -(xy**2).sum(axis=1))
    center = np.array([-a / 2, -b / 2])
    radius = float(np.sqrt(max(center @ center - c, 0.0)))
    kasa_rms = float(np.sqrt(np.mean((np.hypot(*(xy - center).T) - radius) ** 2)))
    if kasa_rms > give_up_rms:
        return center + origin, radius, kasa_rms
    for _ in range(iterations):
        offset = xy - center
        distance = np.maximum(np.hypot(offset[:, 0], offset[:, 1]), 1e-12)
        residual = distance - radius
        jacobian = np.column_stack([-offset / distance[:, None], -np.ones(len(xy))])
        step = _solve3(jacobian.T @ jacobian, -jacobian.T @ residual)
        center, radius = center + step[:2], radius + step[2]
        if np.abs(step).max() < 1e-7:
            break
    residual = np.hypot(*(xy - center).T) - radius
    return center + origin, float(radius), float(np.sqrt(np.mean(residual**2)))


def _cylinder_footprint(obj: SegmentedObject, steep: np.ndarray, patches: Patches,
                        grasps: PatchGrasps, plane: Plane, params: GraspParams):
    """Circle of an upright cylinder, in plane coordinates, or None.

    An object is taken for a cylinder when its side faces (steep patches)
    turn through at least ``circle_min_arc_deg`` about the vertical and a
    circle fits its non-top points within ``circle_rms``; or, with too few side
    facets to tell, when a circle fits its footprint's convex outline all round.

    Parameters
    ----------
    steep : ndarray, shape (S,), int
        The object's steep patches.

    Returns
    -------
    (center, radius) or None
        ``center`` (2,) in :attr:`Plane.basis` coordinates, ``radius`` (m).
    """
    basis = plane.basis
    if len(steep) >= 2:
        # Side facets of a cylinder turn in small steps; a box's faces jump by 90 degrees.
        gaps = np.degrees(_angular_gaps(patches.normal[steep] @ basis))
        if 360 - gaps.max() >= params.circle_min_arc_deg and \
                np.sort(gaps)[:-1].max() <= params.circle_max_step_deg:
            labels = obj.patch_labels
            on_top = (labels >= 0) & ~grasps.steep[np.maximum(labels, 0)]
            sides = obj.points[~on_top]
            sides = sides[::max(1, len(sides) // 200)]
            center, radius, rms = fit_circle(sides @ basis, give_up_rms=3 * params.circle_rms)
            if radius <= params.circle_max_radius and rms <= params.circle_rms:
                return center, radius
            return None
    # Too few side facets to tell (seen from above, or far away): the footprint's outline
    # may still be a circle, which needs isotropic footprint moments first (cheap; rules
    # out most boxes).
    footprint = obj.points[::max(1, len(obj.points) // 800)] @ basis
    centered = footprint - np.ones(len(footprint)) @ footprint / len(footprint)
    sxx, syy = centered[:, 0] @ centered[:, 0], centered[:, 1] @ centered[:, 1]
    sxy = centered[:, 0] @ centered[:, 1]
    spread = np.hypot(sxx - syy, 2 * sxy)           # difference of the two eigenvalues
    if sxx + syy - spread < 0.6 * (sxx + syy + spread):
        return None
    outline = cv2.convexHull(footprint.astype(np.float32)).reshape(-1, 2).astype(float)
    if len(outline) < 8:
        return None
    center, radius, rms = fit_circle(outline, give_up_rms=3 * params.circle_rms)
    if radius <= params.circle_max_radius and rms <= params.circle_rms and \
            _angular_gaps(outline - center).max() < np.radians(90):
        return center, radius
    return None


def _angular_gaps(xy: np.ndarray) -> np.ndarray:
    """Gaps (rad) between the sorted directions of 2-D vectors, the wrap-around included."""
    angles = np.sort(np.arctan2(xy[:, 1], xy[:, 0]))
    return np.diff(np.append(angles, angles[0] + 2 * np.pi))


def _outline_candidates(points: np.ndarray, plane: Plane, spacing: float):
    """Grasp vectors along the edges of the footprint's minimum-area rectangle.

    Used when no side face is visible (seen from straight above). The yaw of an
    outline edge of length L traced by points ``spacing`` apart is uncertain by
    about ``spacing / L`` rad, so ``sigma_g = (spacing / L)^2``.
    """
    basis = plane.basis
    uv = (points @ basis).astype(np.float32)
    (_, _), (w, h), angle = cv2.minAreaRect(uv)
    theta = np.radians(angle)
    for direction_2d, length in (((np.cos(theta), np.sin(theta)), w),
                                 ((-np.sin(theta), np.cos(theta)), h)):
        yield unit(basis @ np.asarray(direction_2d)), (spacing / max(length, 1e-6)) ** 2


@dataclass(frozen=True)
class PatchGrasps:
    """Grasp vector and uncertainty of every patch of a frame (eqs 10-13).

    Attributes
    ----------
    steep : ndarray, shape (P,), bool
        Side faces: ``|n_i . n_s|`` below ``steep_cos``; only they give grasps.
    g : ndarray, shape (P, 3)
    closing : ndarray, shape (P, 3)
        ``u = n_s x g``, the direction the fingers close along.
    sigma_g : ndarray, shape (P,)
        rad^2; meaningful where ``steep``.
    """

    steep: np.ndarray
    g: np.ndarray
    closing: np.ndarray
    sigma_g: np.ndarray


def patch_grasps(patches: Patches, plane: Plane, params: GraspParams = GraspParams()
                 ) -> PatchGrasps:
    """Eqs 10-13 for all patches at once."""
    steep = np.abs(patches.normal @ plane.normal) < params.steep_cos
    g = np.zeros((len(steep), 3))
    sigma_g = np.full(len(steep), np.inf)
    if np.any(steep):
        sigma2 = np.maximum(patches.eigenvalues[steep, 2], params.min_sigma2)
        g[steep], sigma_g[steep] = grasp_uncertainty(
            plane.normal, patches.eigenvalues[steep], patches.eigenvectors[steep],
            patches.count[steep], sigma2)
    return PatchGrasps(steep, g, np.cross(plane.normal, g), sigma_g)


def plan_grasp(obj: SegmentedObject, patches: Patches, grasps: PatchGrasps, plane: Plane,
               spacing: float, params: GraspParams = GraspParams()) -> tuple[Box, Grasp]:
    """The box and grasp of one object.

    Parameters
    ----------
    obj : SegmentedObject
    patches : Patches
    grasps : PatchGrasps
        From :func:`patch_grasps` of the same patches.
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
    patch_ids = np.asarray(obj.patch_ids, dtype=np.int64)
    steep = patch_ids[grasps.steep[patch_ids]]
    if len(steep):
        directions, closing = grasps.g[steep], grasps.closing[steep]
        sigmas, sources = grasps.sigma_g[steep], steep
    else:
        outline = list(_outline_candidates(obj.points, plane, spacing))
        directions = np.array([g for g, _ in outline])
        closing = np.array([cross3(n_s, d) for d in directions])
        sigmas = np.array([s for _, s in outline])
        sources = np.full(len(outline), -1)
    # A patch fixes both box axes: the fingers may close onto it (along u = n_s x g) or,
    # turned 90 degrees, across it (along g). Width feasibility first, then the least
    # uncertainty, then the unturned grasp. One pass gives the extents along every
    # closing direction, every grasp vector and n_s.
    low, high = _extents(np.concatenate([closing, directions, n_s[None]]) @ obj.points.T,
                         params.trim_fraction)
    count = len(directions)
    widths = (high[:2 * count] - low[:2 * count]).tolist()
    options = []
    for index, width in enumerate(widths):
        feasible = params.fits(width)
        options.append((not feasible, float(sigmas[index % count]), index >= count, index))
    infeasible, sigma_g, turned, index = min(options)
    i = index % count
    patch, feasible = int(sources[i]), not infeasible
    rotation = np.empty((3, 3))
    if turned:      # g = u_i, and its closing direction n_s x u_i = -g_i
        g = closing[i]
        rotation[:, 0], rotation[:, 1], rotation[:, 2] = g, -directions[i], n_s
        box_low = np.array([low[i], -high[count + i], low[-1]])
        box_high = np.array([high[i], -low[count + i], high[-1]])
    else:
        g = directions[i]
        rotation[:, 0], rotation[:, 1], rotation[:, 2] = g, closing[i], n_s
        box_low = np.array([low[count + i], low[i], low[-1]])
        box_high = np.array([high[count + i], high[i], high[-1]])
    box = _box(rotation, box_low, box_high, plane, params)
    cylinder = _cylinder_footprint(obj, steep, patches, grasps, plane, params)
    if cylinder is not None:
        # The back of a cylinder is never seen: its circle gives the true width and centre.
        center, radius = cylinder
        height_center = box.center @ n_s
        box = Box(plane.basis @ center + height_center * n_s,
                  np.array([2 * radius, 2 * radius, box.size[2]]), box.rotation)
        feasible = params.fits(2 * radius)
    width = float(box.size[1])
    return box, Grasp(box.center.copy(), g, box.rotation[:, 1].copy(), width, sigma_g, feasible,
                      patch)

