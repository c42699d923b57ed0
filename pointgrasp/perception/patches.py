"""Planar patches of the points above the supporting plane.

The cloud stays organised (image-shaped), so every step is an image
operation on a 320x240 grid rather than a nearest-neighbour search:

1. normals from a box-filtered point image (average 3-D gradient), never
   across a depth jump;
2. greedy normal clustering: the most common remaining normal direction
   claims the normals within ``cone_deg`` of it, repeated; then connected
   regions of each cluster;
3. growing of the remaining pixels (creases, jump borders) into the
   nearest patch whose plane they fit;
4. per-patch statistics: centroid, point covariance, eigen-decomposition.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from pointgrasp.perception.cloud import OrganizedCloud
from pointgrasp.perception.plane import Plane


def scale_to_stride(value: int, stride: int, power: int = 1, least: int = 1) -> int:
    """A size in grid pixels tuned at stride 2, for the grid of ``stride``: lengths
    (``power`` 1) scale with ``2 / stride``, areas (``power`` 2) with its square."""
    return max(least, round(value * (2.0 / stride) ** power))


@dataclass(frozen=True)
class PatchParams:
    """Segmentation parameters (lengths in m, angles in degrees).

    Sizes in grid pixels (``smoothing_radius``, ``min_patch_pixels``,
    ``grow_reach``) are for a stride of 2 and are scaled to the cloud's stride.
    """

    min_height: float = 0.01
    table_margin: float = 0.01
    max_height: float = 0.5
    smoothing_radius: int = 2
    cone_deg: float = 12.0
    min_patch_pixels: int = 25
    fit_tolerance: float = 0.006
    grow_reach: int = 6
    max_clusters: int = 16


@dataclass(frozen=True)
class Patches:
    """Planar patches of one frame.

    The image-shaped attributes cover ``window``, a sub-rectangle of the
    organised cloud's grid: ``cloud.points[window]`` are their points.

    Attributes
    ----------
    window : tuple of slice
        Rows and columns of the grid that the images below cover.
    labels : ndarray, shape (h, w), int32
        Patch index of each window pixel, -1 for none.
    above : ndarray, shape (h, w), bool
        Window pixels between ``min_height`` and ``max_height`` above the plane
        and over its extent (within ``table_margin``).
    height : ndarray, shape (h, w), float32
        Signed distance of every window point from the supporting plane (m).
    jump_tolerance : ndarray, shape (h, w), float32
        Largest depth step (m) between neighbouring grid pixels on one surface.
    count : ndarray, shape (P,), int
        Points per patch.
    centroid : ndarray, shape (P, 3)
        Patch centroids, camera frame (m).
    normal : ndarray, shape (P, 3)
        Unit normals, toward the camera.
    offset : ndarray, shape (P,)
        Plane offsets: ``normal . p + offset = 0`` (m).
    eigenvalues : ndarray, shape (P, 3)
        Point-covariance eigenvalues, descending (m^2).
    eigenvectors : ndarray, shape (P, 3, 3)
        Matching eigenvectors as columns; column 2 is the (unoriented) normal.
    """

    window: tuple[slice, slice]
    labels: np.ndarray
    above: np.ndarray
    height: np.ndarray
    jump_tolerance: np.ndarray
    count: np.ndarray
    centroid: np.ndarray
    normal: np.ndarray
    offset: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray

    def __len__(self) -> int:
        return len(self.count)


def shifted(image: np.ndarray, dy: int, dx: int, fill) -> np.ndarray:
    """``image`` moved so that out[y, x] = image[y + dy, x + dx] (``fill`` outside)."""
    out = np.full_like(image, fill)
    h, w = image.shape[:2]
    ys, yd = (slice(dy, h), slice(0, h - dy)) if dy >= 0 else (slice(0, h + dy), slice(-dy, h))
    xs, xd = (slice(dx, w), slice(0, w - dx)) if dx >= 0 else (slice(0, w + dx), slice(-dx, w))
    out[yd, xd] = image[ys, xs]
    return out


def nearest_labelled(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For every pixel, the nearest pixel with ``labels >= 0`` and the distance to it.

    Returns
    -------
    near_y, near_x : ndarray, shape (h, w), int
    distance : ndarray, shape (h, w), float32
        Euclidean distance (px, OpenCV's 5x5 approximation); 0 on labelled pixels.
    """
    unlabelled = (labels < 0).astype(np.uint8)
    distance, index = cv2.distanceTransformWithLabels(unlabelled, cv2.DIST_L2, 5,
                                                      labelType=cv2.DIST_LABEL_PIXEL)
    # DIST_LABEL_PIXEL numbers the zero (labelled) pixels from 1 in raster order.
    zy, zx = np.nonzero(unlabelled == 0)
    return zy[index - 1], zx[index - 1], distance


def depth_jumps(z: np.ndarray, mask: np.ndarray, tolerance: np.ndarray) -> np.ndarray:
    """Pixels of ``mask`` with a 4-neighbour in ``mask`` more than ``tolerance`` away in depth."""
    jump = np.zeros(z.shape, bool)
    for axis in (0, 1):
        step = np.abs(np.diff(z, axis=axis)) > (tolerance[:-1] if axis == 0 else tolerance[:, :-1])
        both = (mask[1:] & mask[:-1]) if axis == 0 else (mask[:, 1:] & mask[:, :-1])
        step &= both
        if axis == 0:
            jump[1:] |= step
            jump[:-1] |= step
        else:
            jump[:, 1:] |= step
            jump[:, :-1] |= step
    return jump


def estimate_normals(points: np.ndarray, mask: np.ndarray, jump: np.ndarray,
                     radius: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normals of an organised cloud from box-filtered 3-D gradients.

    Parameters
    ----------
    points : ndarray, shape (h, w, 3)
    mask : ndarray, shape (h, w), bool
        Points that take part.
    jump : ndarray, shape (h, w), bool
        Depth-jump pixels; no normal is estimated within ``radius`` of one.
    radius : int
        Half-size of the smoothing window and of the difference step (px).

    Returns
    -------
    ys, xs : ndarray, shape (N,), int
        Pixels that have a normal: their windows are at least half full, hold
        no depth jump, and so do those of the four pixels ``radius`` away.
    normals : ndarray, shape (N, 3), float32
        Unit normals there, toward the camera.
    """
    size = 2 * radius + 1
    weight = (mask & ~jump).astype(np.float32)
    total = cv2.boxFilter(weight, -1, (size, size), normalize=False,
                          borderType=cv2.BORDER_CONSTANT)
    sums = cv2.boxFilter(points * weight[..., None], -1, (size, size), normalize=False,
                         borderType=cv2.BORDER_CONSTANT)
    full = total >= 0.5 * size * size
    r = radius
    ok = full & mask
    for dy, dx in ((0, r), (0, -r), (r, 0), (-r, 0)):
        ok &= shifted(full, dy, dx, False)
    ok &= ~cv2.dilate(jump.astype(np.uint8), np.ones((size, size), np.uint8)).astype(bool)
    # Only the pixels that get a normal from here on; their +-r neighbours are inside.
    ys, xs = np.nonzero(ok)
    smooth = sums / np.maximum(total, 1.0)[..., None]
    du = smooth[ys, xs + r] - smooth[ys, xs - r]
    dv = smooth[ys + r, xs] - smooth[ys - r, xs]
    normals = np.cross(du, dv)
    length = np.sqrt(np.einsum("nc,nc->n", normals, normals))
    good = length > 0
    ys, xs, normals, length = ys[good], xs[good], normals[good], length[good]
    # Orient toward the camera at the origin: n . p < 0.
    toward = np.where(np.einsum("nc,nc->n", normals, points[ys, xs]) > 0, -1.0, 1.0)
    return ys, xs, (normals * (toward / length)[:, None]).astype(np.float32)


def _cluster_normals(ys: np.ndarray, xs: np.ndarray, n: np.ndarray, shape: tuple[int, int],
                     params: PatchParams) -> np.ndarray:
    """Greedy clustering of normal directions, then connected regions of each cluster.

    Each round takes the most populated cell of a coarse histogram of the
    unclaimed normals, refines its direction by two mean-shift steps and
    claims every unclaimed normal within ``cone_deg`` of it (on a subsample,
    then on all normals in the same order). One connected-components pass then
    splits the clusters into regions: a pixel whose right or lower neighbour
    belongs to another cluster is left out, so no region spans two clusters.

    Returns
    -------
    ndarray, shape ``shape``, int32
        Region (patch) index of every pixel, -1 for none.
    """
    bins = 12
    cells = np.clip(((n + 1.0) * (bins / 2)).astype(np.int32), 0, bins - 1)
    keys = (cells[:, 0] * bins + cells[:, 1]) * bins + cells[:, 2]
    cluster = np.full(len(n), -1, np.int32)
    cos_cone = np.cos(np.radians(params.cone_deg))
    cos_seed = np.cos(np.radians(params.cone_deg * 0.75))
    # Directions are sought greedily on an even subsample; then every normal goes to the
    # first direction (in the greedy order) within the cone, as if it had been claimed.
    step = max(1, len(n) // 2000)
    sample_n, sample_keys = n[::step], keys[::step]
    sample_free = np.ones(len(sample_n), np.float32)
    counts = np.bincount(sample_keys, minlength=bins**3)   # unclaimed normals per cell
    unclaimed = len(sample_n)
    directions = []
    for _ in range(params.max_clusters):
        if unclaimed * step < params.min_patch_pixels:
            break
        direction = ((sample_keys == int(np.argmax(counts))) * sample_free) @ sample_n
        for _ in range(2):
            direction /= np.sqrt(direction @ direction)
            shifted_mean = ((sample_n @ direction > cos_seed) * sample_free) @ sample_n
            if shifted_mean @ shifted_mean == 0:       # nothing near the mean: keep it
                break
            direction = shifted_mean
        direction /= np.sqrt(direction @ direction)
        directions.append(direction)
        claimed = np.flatnonzero((sample_n @ direction > cos_cone) & (sample_free > 0))
        if len(claimed) * step < params.min_patch_pixels:
            break                  # the densest direction left is too rare to make a patch
        sample_free[claimed] = 0
        np.subtract.at(counts, sample_keys[claimed], 1)
        unclaimed -= len(claimed)
    if directions:
        within = np.array(directions, dtype=np.float32) @ n.T > cos_cone     # (K, N)
        cluster = np.where(within.any(axis=0), within.argmax(axis=0), -1).astype(np.int32)
    image = np.full(shape, -1, np.int32)
    image[ys, xs] = cluster
    clustered = image >= 0
    border = np.zeros(shape, bool)
    border[:, :-1] |= clustered[:, 1:] & (image[:, 1:] != image[:, :-1])
    border[:-1, :] |= clustered[1:, :] & (image[1:, :] != image[:-1, :])
    inner = (clustered & ~border).astype(np.uint8)
    count, components, stats, _ = cv2.connectedComponentsWithStats(inner, connectivity=4)
    big = stats[:, cv2.CC_STAT_AREA] >= params.min_patch_pixels
    big[0] = False
    relabel = np.full(count, -1, np.int32)
    relabel[big] = np.arange(np.count_nonzero(big), dtype=np.int32)
    return relabel[components]


def _plane_of_labels(points: np.ndarray, labels: np.ndarray, count: int):
    """Least-squares planes of labelled points: (count, centroid, normal, offset, evals, evecs)."""
    flat = labels >= 0
    lab = labels[flat]
    p = points[flat]
    reference = p[len(p) // 2] if len(p) else np.zeros(3, np.float32)
    p = p - reference                          # keeps the moments well conditioned
    counts = np.bincount(lab, minlength=count).astype(np.float64)
    safe = np.maximum(counts, 1.0)
    mean = np.stack([np.bincount(lab, p[:, i], count) for i in range(3)], axis=1) / safe[:, None]
    second = np.empty((count, 3, 3))
    for i in range(3):
        for j in range(i, 3):
            second[:, i, j] = second[:, j, i] = np.bincount(lab, p[:, i] * p[:, j], count) / safe
    covariance = second - mean[:, :, None] * mean[:, None, :]
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    eigenvalues, eigenvectors = eigenvalues[:, ::-1], eigenvectors[:, :, ::-1]
    centroid = mean + reference
    normal = eigenvectors[:, :, 2].copy()
    flip = np.einsum("pc,pc->p", normal, centroid) > 0
    normal[flip] *= -1
    offset = -np.einsum("pc,pc->p", normal, centroid)
    return counts.astype(np.int64), centroid, normal, offset, np.maximum(eigenvalues, 0), \
        eigenvectors


def grow_labels(labels: np.ndarray, candidates: np.ndarray, z: np.ndarray,
                jump_tolerance: np.ndarray, passes: int) -> np.ndarray:
    """Grow labels into free ``candidates``, one pixel per pass, for ``passes`` passes.

    A free pixel takes the label of a 4-neighbour on the same surface (depth
    step below the jump tolerance), so labels never cross a gap. Works on the
    free pixels alone, through flat indices into one-pixel padded arrays.

    Parameters
    ----------
    labels : ndarray, shape (h, w), int
        -1 for none.
    candidates : ndarray, shape (h, w), bool
    z, jump_tolerance : ndarray, shape (h, w)
        Depth and the largest depth step between neighbours on one surface (m).
    passes : int
        Pixels farther than this from a label stay free.
    """
    h, w = labels.shape
    padded = np.full((h + 2, w + 2), -1, np.int32)
    padded[1:-1, 1:-1] = labels
    depth = np.zeros((h + 2, w + 2), np.float32)
    depth[1:-1, 1:-1] = z
    flat_labels, flat_depth = padded.ravel(), depth.ravel()
    ys, xs = np.nonzero(candidates & (labels < 0))
    free = (ys + 1) * (w + 2) + xs + 1
    limit = jump_tolerance[ys, xs]
    for _ in range(passes):
        if len(free) == 0:
            break
        taken = np.full(len(free), -1, np.int32)
        for step in (1, -1, w + 2, -(w + 2)):
            neighbour = flat_labels[free + step]
            ok = (taken < 0) & (neighbour >= 0) & \
                (np.abs(flat_depth[free + step] - flat_depth[free]) < limit)
            taken[ok] = neighbour[ok]
        grown = taken >= 0
        if not np.any(grown):
            break
        flat_labels[free[grown]] = taken[grown]
        free, limit = free[~grown], limit[~grown]
    return padded[1:-1, 1:-1].copy()


def _grow(points, labels, candidates, normal, offset, tolerance, jump_tolerance, reach):
    """Give unlabelled ``candidates`` the label of the nearest patch pixel, if they fit its plane.

    A candidate joins when the nearest labelled pixel is at most ``reach``
    pixels away, the depth step to it is below the jump tolerance times that
    distance, and the candidate lies within ``tolerance`` of the patch plane.
    """
    free = candidates & (labels < 0)
    if not np.any(free) or not np.any(labels >= 0):
        return labels
    near_y, near_x, distance = nearest_labelled(labels)
    ys, xs = np.nonzero(free & (distance <= reach))
    ny, nx = near_y[ys, xs], near_x[ys, xs]
    lab = labels[ny, nx]
    p = points[ys, xs]
    fits = np.abs(np.einsum("nc,nc->n", p, normal[lab]) + offset[lab]) < tolerance
    fits &= np.abs(points[ny, nx, 2] - p[:, 2]) < jump_tolerance[ys, xs] * distance[ys, xs]
    grown = labels.copy()
    grown[ys[fits], xs[fits]] = lab[fits]
    return grown


def segment_patches(cloud: OrganizedCloud, plane: Plane, focal_px: float,
                    params: PatchParams = PatchParams()) -> Patches:
    """Segment the points above ``plane``, and over its extent, into planar patches.

    The work is done on the smallest grid window holding every point above
    the plane (plus a margin), which is usually a fraction of the frame.

    Parameters
    ----------
    cloud : OrganizedCloud
    plane : Plane
        The supporting plane, camera frame.
    focal_px : float
        Focal length of the full-resolution image (px), for the grid spacing.
    params : PatchParams
    """
    height_full = plane.signed_distance(cloud.points).astype(np.float32)
    above_full = cloud.valid & (height_full > params.min_height) & \
        (height_full < params.max_height)
    # Only what stands over the table: walls and people beyond its edge are not objects.
    above_full[above_full] = plane.over(cloud.points[above_full], params.table_margin)
    params = replace(
        params, smoothing_radius=scale_to_stride(params.smoothing_radius, cloud.stride),
        min_patch_pixels=scale_to_stride(params.min_patch_pixels, cloud.stride, 2, 4),
        grow_reach=scale_to_stride(params.grow_reach, cloud.stride))
    window = _window(above_full, params.smoothing_radius + 1)
    points = cloud.points[window]
    if points.size == 0:                       # nothing above the plane
        empty = np.zeros((0, 0), np.float32)
        return Patches(window, empty.astype(np.int32), empty.astype(bool), empty, empty,
                       *_plane_of_labels(np.zeros((0, 0, 3), np.float32),
                                         empty.astype(np.int32), 0))
    height, above = height_full[window], above_full[window]
    z = points[..., 2]
    # A surface inclined 75 degrees to the view ray steps ~4 grid spacings in depth.
    jump_tolerance = (0.005 + 4.0 * z * cloud.stride / focal_px).astype(np.float32)
    jump = depth_jumps(z, above, jump_tolerance)
    ys, xs, normals = estimate_normals(points, above, jump, params.smoothing_radius)
    labels = _cluster_normals(ys, xs, normals, above.shape, params)
    count = int(labels.max()) + 1
    if count:
        _, _, normal, offset, _, _ = _plane_of_labels(points, labels, count)
        labels = _grow(points, labels, above, normal, offset, params.fit_tolerance,
                       jump_tolerance, params.grow_reach)
    stats = _plane_of_labels(points, labels, count)
    return Patches(window, labels, above, height, jump_tolerance, *stats)


def _window(mask: np.ndarray, margin: int) -> tuple[slice, slice]:
    """Rows and columns of the bounding box of ``mask``, grown by ``margin``."""
    rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    if len(rows) == 0:
        return slice(0, 0), slice(0, 0)
    h, w = mask.shape
    return (slice(max(rows[0] - margin, 0), min(rows[-1] + margin + 1, h)),
            slice(max(cols[0] - margin, 0), min(cols[-1] + margin + 1, w)))
