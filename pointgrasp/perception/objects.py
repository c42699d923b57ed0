"""Aggregation of planar patches into convex objects (paper 002, section 4).

Two patches may belong to one object only if neither has points more than
``convex_tolerance`` in front of the other's plane; a patch joins an object
only if that holds against every patch already in it. Since the normals point
toward the camera, "in front" is the outside of a convex body: two touching
objects whose union is not convex come out separate.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from pointgrasp.perception.patches import Patches, grow_labels, scale_to_stride, shifted
from pointgrasp.perception.plane import Plane


@dataclass(frozen=True)
class ObjectParams:
    """Aggregation parameters (m).

    Sizes in grid pixels (``adjacency_radius``, ``attach_reach``,
    ``min_object_points``) are for a stride of 2 and are scaled to the stride.
    """

    convex_tolerance: float = 0.008
    max_front_fraction: float = 0.03
    adjacency_radius: int = 1
    attach_reach: int = 8
    min_object_points: int = 60
    min_extent: float = 0.015


def adjacent_pairs(points: np.ndarray, patches: Patches, radius: int) -> set[tuple[int, int]]:
    """Pairs (i, j), i < j, of patches that touch in the image and in depth.

    Patches touch when pixels of both lie within ``radius`` grid pixels along
    a row, column or diagonal with a depth difference below the jump
    tolerance times the pixel distance.
    """
    labels, z = patches.labels, points[..., 2]
    count = len(patches)
    keys = []
    for k in range(1, radius + 1):
        for dy, dx in ((0, k), (k, 0), (k, k), (k, -k)):
            other = shifted(labels, dy, dx, -1)
            touch = (labels >= 0) & (other >= 0) & (labels != other)
            touch &= np.abs(shifted(z, dy, dx, 0) - z) < patches.jump_tolerance * k
            a, b = labels[touch].astype(np.int64), other[touch].astype(np.int64)
            keys.append(np.minimum(a, b) * count + np.maximum(a, b))
    unique = np.unique(np.concatenate(keys)) if keys else np.empty(0, np.int64)
    return {(int(key // count), int(key % count)) for key in unique}


def _components(count: int, pairs: set[tuple[int, int]]) -> np.ndarray:
    """Connected-component index of each of ``count`` nodes joined by ``pairs`` (union-find)."""
    parent = list(range(count))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in pairs:
        parent[root(i)] = root(j)
    return np.array([root(i) for i in range(count)])


def convex_compatibility(points: np.ndarray, patches: Patches, pairs: set[tuple[int, int]],
                         tolerance: float, max_fraction: float) -> np.ndarray:
    """Pairwise convexity test of patches that may end up in one object.

    Patches i and j are compatible when at most ``max_fraction`` of j's
    points lie more than ``tolerance`` in front of (on the camera side of)
    i's plane, and vice versa. Only patches connected through ``pairs`` can
    meet in an object, so only those are tested.

    Parameters
    ----------
    points : ndarray, shape (h, w, 3)
        Points of the patches' window.
    patches : Patches
    pairs : set of (int, int)
        Adjacent patches.

    Returns
    -------
    ndarray, shape (P, P), bool
        Symmetric; False for pairs in different adjacency components.
    """
    count = len(patches)
    compatible = np.zeros((count, count), bool)
    if not pairs:
        return compatible
    component = _components(count, pairs)
    labels = patches.labels
    ys, xs = np.nonzero(labels >= 0)
    lab = labels[ys, xs]
    order = np.argsort(lab, kind="stable")
    lab, p = lab[order], points[ys[order], xs[order]]
    starts = np.searchsorted(lab, np.arange(count + 1))
    sizes = np.bincount(component, minlength=count)
    for c in np.nonzero(sizes >= 2)[0]:
        members = np.nonzero(component == c)[0]
        rows = np.concatenate([np.arange(starts[m], starts[m + 1]) for m in members])
        distances = p[rows] @ patches.normal[members].T.astype(np.float32) + \
            patches.offset[members].astype(np.float32)
        segment_starts = np.searchsorted(rows, starts[members])
        # in_front[j, i]: points of member j in front of member i's plane.
        in_front = np.add.reduceat((distances > tolerance).view(np.uint8), segment_starts,
                                   axis=0, dtype=np.int32)
        ok = in_front <= max_fraction * patches.count[members][:, None]
        compatible[np.ix_(members, members)] = ok & ok.T
    return compatible


def aggregate(pairs: set[tuple[int, int]], compatible: np.ndarray,
              order: np.ndarray) -> list[list[int]]:
    """Greedy convex aggregation.

    Parameters
    ----------
    pairs : set of (int, int)
        Adjacent patches.
    compatible : ndarray, shape (P, P), bool
        Symmetric pairwise convexity test.
    order : ndarray, shape (P,)
        Patch indices, most important (largest) first; each unassigned one seeds an object.

    Returns
    -------
    list of list of int
        Patch indices of each object.
    """
    neighbours: dict[int, set[int]] = {}
    for i, j in pairs:
        neighbours.setdefault(i, set()).add(j)
        neighbours.setdefault(j, set()).add(i)
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    rank = rank.tolist()
    compatible = compatible.tolist()          # Python lists: fast scalar look-ups
    assigned = [False] * len(order)
    objects = []
    for seed in np.asarray(order).tolist():
        if assigned[seed]:
            continue
        members = [seed]
        assigned[seed] = True
        frontier = sorted(neighbours.get(seed, ()), key=rank.__getitem__)
        while frontier:
            candidate = frontier.pop(0)
            if assigned[candidate] or not all(compatible[candidate][m] for m in members):
                continue
            members.append(candidate)
            assigned[candidate] = True
            frontier.extend(k for k in neighbours.get(candidate, ()) if not assigned[k])
        objects.append(members)
    return objects


@dataclass(frozen=True)
class SegmentedObject:
    """Points of one convex object.

    Attributes
    ----------
    patch_ids : list of int
        Its planar patches (indices into :class:`~pointgrasp.perception.patches.Patches`).
    pixels : ndarray, shape (N, 2), int
        Grid (row, column) of each point in the organised cloud.
    points : ndarray, shape (N, 3), float32
        Camera-frame points (m), patch points and attached edge points.
    patch_labels : ndarray, shape (N,), int
        Patch of each point; -1 for attached points.
    """

    patch_ids: list[int]
    pixels: np.ndarray
    points: np.ndarray
    patch_labels: np.ndarray


def segment_objects(points: np.ndarray, plane: Plane, patches: Patches,
                    params: ObjectParams = ObjectParams(),
                    stride: int = 2) -> list[SegmentedObject]:
    """Convex objects standing on (or above) the supporting plane.

    Parameters
    ----------
    points : ndarray, shape (H, W, 3)
        The whole organised cloud, camera frame (m).
    plane : Plane
        Supporting plane.
    patches : Patches
        Patches of the points over the table (see :func:`segment_patches`).
    params : ObjectParams
    stride : int
        Grid step of the organised cloud (px).

    Returns
    -------
    list of SegmentedObject
        Largest first.
    """
    if len(patches) == 0:
        return []
    params = replace(
        params, adjacency_radius=scale_to_stride(params.adjacency_radius, stride),
        attach_reach=scale_to_stride(params.attach_reach, stride),
        min_object_points=scale_to_stride(params.min_object_points, stride, 2, 8))
    points = points[patches.window]
    pairs = adjacent_pairs(points, patches, params.adjacency_radius)
    compatible = convex_compatibility(points, patches, pairs, params.convex_tolerance,
                                      params.max_front_fraction)
    order = np.argsort(-patches.count, kind="stable")
    groups = [g for g in aggregate(pairs, compatible, order)
              if patches.count[g].sum() >= params.min_object_points // 2]

    object_of_patch = np.full(len(patches), -1, np.int32)
    for index, group in enumerate(groups):
        object_of_patch[group] = index
    labels = np.where(patches.labels >= 0, object_of_patch[np.maximum(patches.labels, 0)], -1)
    labels = grow_labels(labels, patches.above, points[..., 2], patches.jump_tolerance,
                         params.attach_reach)

    ys, xs = np.nonzero(labels >= 0)
    lab = labels[ys, xs]
    sort = np.argsort(lab, kind="stable")
    ys, xs, lab = ys[sort], xs[sort], lab[sort]
    object_points = points[ys, xs]
    starts = np.searchsorted(lab, np.arange(len(groups) + 1))
    sizes = np.diff(starts)
    keep = np.nonzero(sizes >= params.min_object_points)[0]
    if len(keep) == 0:
        return []
    # Footprint extents in plane coordinates, of every object at once.
    footprint = plane.basis.T @ object_points.T                 # (2, N): reduces fast
    footprint = np.concatenate([footprint, footprint[:, :1]], axis=1)  # room for the last end
    bounds = np.stack([starts[keep], starts[keep + 1]], axis=1).ravel()
    # reduceat over [start, end) pairs; every other result spans the gap between objects.
    extent = np.maximum.reduceat(footprint, bounds, axis=1)[:, ::2] - \
        np.minimum.reduceat(footprint, bounds, axis=1)[:, ::2]
    keep_mask = np.all(extent >= params.min_extent, axis=0)
    pixels = np.stack([ys + patches.window[0].start, xs + patches.window[1].start], axis=1)
    patch_labels = patches.labels[ys, xs]
    # Points attached from patches of dropped groups belong to no patch of their object.
    patch_labels[object_of_patch[np.maximum(patch_labels, 0)] != lab] = -1
    objects = []
    for index in keep[keep_mask]:
        rows = slice(starts[index], starts[index + 1])
        objects.append(SegmentedObject(sorted(groups[index]), pixels[rows], object_points[rows],
                                       patch_labels[rows]))
    objects.sort(key=lambda o: -len(o.points))
    return objects
