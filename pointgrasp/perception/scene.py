"""``perceive``: one RGB-D frame to the supporting plane, objects, boxes and grasps."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from drivers.frames import RGBDFrame
from pointgrasp.errors import ParameterError
from pointgrasp.perception.cloud import OrganizedCloud, organized_cloud, to_open3d
from pointgrasp.perception.grasp import Box, Grasp, GraspParams, patch_grasps, plan_grasp
from pointgrasp.perception.objects import ObjectParams, SegmentedObject, segment_objects
from pointgrasp.perception.patches import Patches, PatchParams, segment_patches
from pointgrasp.perception.plane import Plane, segment_supporting_plane


@dataclass(frozen=True)
class PerceptionParams:
    """Every knob of :func:`perceive` (lengths in m).

    Attributes
    ----------
    stride : int
        Grid step (px) of the organised cloud.
    z_range : (float, float)
        Working range along the optical axis (m).
    plane_threshold : float
        RANSAC inlier distance (m).
    plane_iterations : int
        RANSAC hypotheses.
    patches : PatchParams
        Normals, patch segmentation and growth.
    objects : ObjectParams
        Convex aggregation.
    grasp : GraspParams
        Gripper range and box fitting.
    """

    stride: int = 2
    z_range: tuple[float, float] = (0.3, 2.0)
    plane_threshold: float = 0.01
    plane_iterations: int = 200
    patches: PatchParams = field(default_factory=PatchParams)
    objects: ObjectParams = field(default_factory=ObjectParams)
    grasp: GraspParams = field(default_factory=GraspParams)

    def validate(self) -> None:
        """Raise :class:`ParameterError` naming the first parameter out of range."""
        near, far = self.z_range
        if not (isinstance(self.stride, int) and self.stride >= 1):
            raise ParameterError(f"stride must be a positive integer, got {self.stride}")
        if not (np.isfinite(near) and np.isfinite(far) and 0 < near < far):
            raise ParameterError(f"z_range must satisfy 0 < near < far, got {self.z_range}")
        if not (self.plane_threshold > 0 and self.plane_iterations >= 1):
            raise ParameterError("plane_threshold and plane_iterations must be positive")
        if not (0 <= self.grasp.min_width < self.grasp.max_width):
            raise ParameterError(f"gripper widths must satisfy 0 <= min < max, got "
                                 f"{self.grasp.min_width} and {self.grasp.max_width}")


@dataclass(frozen=True)
class DetectedObject:
    """One object on the supporting plane.

    Attributes
    ----------
    segment : SegmentedObject
        Its points and patches.
    box : Box
        Plane-aligned bounding box (camera frame, m).
    grasp : Grasp
        The planned top grasp (camera frame, m).
    """

    segment: SegmentedObject
    box: Box
    grasp: Grasp

    @property
    def points(self) -> np.ndarray:
        return self.segment.points


@dataclass(frozen=True)
class Scene:
    """What :func:`perceive` found in one frame (camera frame, metres).

    Attributes
    ----------
    frame_id : str
    plane : Plane
        The supporting plane, normal toward the camera.
    objects : list of DetectedObject
        Largest first.
    patches : Patches
        All planar patches above the plane.
    cloud : OrganizedCloud
        The organised cloud the results index into.
    timing_ms : dict of str to float
        Wall time per stage and ``total`` (ms).
    """

    frame_id: str
    plane: Plane
    objects: list[DetectedObject]
    patches: Patches
    cloud: OrganizedCloud
    timing_ms: dict[str, float]

    def object_labels(self) -> np.ndarray:
        """Object index of each grid pixel, shape (h, w), -1 for none."""
        labels = np.full(self.cloud.shape, -1, np.int32)
        for index, obj in enumerate(self.objects):
            labels[obj.segment.pixels[:, 0], obj.segment.pixels[:, 1]] = index
        return labels

    def plane_mask(self) -> np.ndarray:
        """Grid pixels that are inliers of the supporting plane, shape (h, w)."""
        mask = np.zeros(self.cloud.shape, bool)
        mask[self.cloud.valid] = self.plane.inliers
        return mask

    def to_open3d(self):
        """The cropped cloud as an Open3D tensor point cloud with colours and an
        ``object`` attribute (object index, -1 for none)."""
        import open3d as o3d

        cloud = to_open3d(self.cloud.valid_points(), self.cloud.colors[self.cloud.valid])
        labels = self.object_labels()[self.cloud.valid].astype(np.int32)[:, None]
        cloud.point.object = o3d.core.Tensor(labels)
        return cloud

    def to_dict(self) -> dict:
        """The frame object of ``pointgrasp perceive --json`` (ARCHITECTURE.md)."""
        return {
            "id": self.frame_id,
            "plane": {"normal": _floats(self.plane.normal), "offset": float(self.plane.offset),
                      "inlier_ratio": float(self.plane.inlier_ratio)},
            "objects": [{
                "center": _floats(obj.box.center),
                "size": _floats(obj.box.size),
                "rotation": [_floats(row) for row in obj.box.rotation],
                "grasp": {"position": _floats(obj.grasp.position),
                          "direction": _floats(obj.grasp.direction),
                          "width": float(obj.grasp.width),
                          "sigma_g": float(obj.grasp.sigma_g),
                          "feasible": bool(obj.grasp.feasible)},
            } for obj in self.objects],
            "timing_ms": {k: round(v, 3) for k, v in self.timing_ms.items()},
        }


def _floats(array) -> list[float]:
    return [float(x) for x in np.asarray(array).ravel()]


def perceive(frame: RGBDFrame, params: PerceptionParams | None = None,
             seed: int = 0) -> Scene:
    """Find the supporting plane and the convex objects on it, with boxes and grasps.

    Parameters
    ----------
    frame : RGBDFrame
        Colour and registered depth.
    params : PerceptionParams, optional
    seed : int
        Seeds RANSAC and every other random choice: equal seeds, equal scenes.

    Returns
    -------
    Scene

    Raises
    ------
    ParameterError
        When a parameter is out of range.
    NoDepthError
        When the frame has no valid depth in the working range.
    NoPlaneError
        When no supporting plane is found.
    """
    params = params or PerceptionParams()
    params.validate()
    rng = np.random.default_rng(seed)
    timing: dict[str, float] = {}
    start = clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timing[name] = (now - clock) * 1e3
        clock = now

    cloud = organized_cloud(frame, params.stride, params.z_range)
    valid_points = cloud.valid_points()
    lap("cloud")
    plane = segment_supporting_plane(valid_points, params.plane_threshold,
                                     params.plane_iterations, rng)
    lap("plane")
    focal = 0.5 * (frame.intrinsics.fx + frame.intrinsics.fy)
    patches = segment_patches(cloud, plane, focal, params.patches)
    lap("patches")
    segments = segment_objects(cloud.points, plane, patches, params.objects, params.stride)
    lap("objects")
    grasps = patch_grasps(patches, plane, params.grasp)
    objects = []
    for segment in segments:
        depth = float(segment.points[:, 2].mean())
        box, grasp = plan_grasp(segment, patches, grasps, plane, depth * params.stride / focal,
                                params.grasp)
        objects.append(DetectedObject(segment, box, grasp))
    lap("grasps")
    timing["total"] = (time.perf_counter() - start) * 1e3
    return Scene(frame.id, plane, objects, patches, cloud, timing)
