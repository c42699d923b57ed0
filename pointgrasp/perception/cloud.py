"""RGB-D frames to point clouds: organised (image-shaped) for speed, Open3D for users."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.frames import RGBDFrame
from pointgrasp.errors import NoDepthError


@dataclass(frozen=True)
class OrganizedCloud:
    """Points on a sub-sampled pixel grid of a frame, in the camera frame.

    Keeping the image layout gives every point its pixel neighbours for free,
    which the normal estimation and patch segmentation rely on.

    Attributes
    ----------
    points : ndarray, shape (h, w, 3), float32
        Camera-frame points (m); rows/columns are every ``stride``-th pixel.
    valid : ndarray, shape (h, w), bool
        Pixels with depth inside the working range.
    colors : ndarray, shape (h, w, 3), uint8
        RGB of each grid pixel.
    stride : int
        Sub-sampling step (px) of the grid in the full image.
    """

    points: np.ndarray
    valid: np.ndarray
    colors: np.ndarray
    stride: int

    @property
    def shape(self) -> tuple[int, int]:
        return self.valid.shape

    def valid_points(self) -> np.ndarray:
        """The valid points, shape (N, 3), in row-major grid order."""
        return np.take(self.points.reshape(-1, 3), np.flatnonzero(self.valid), axis=0)


def organized_cloud(frame: RGBDFrame, stride: int = 2,
                    z_range: tuple[float, float] = (0.3, 2.0)) -> OrganizedCloud:
    """Back-project every ``stride``-th pixel of ``frame`` and crop to a depth range.

    Parameters
    ----------
    frame : RGBDFrame
    stride : int
        Grid step (px); 2 keeps a quarter of a 640x480 frame (76 800 points).
    z_range : (float, float)
        Working range along the optical axis (m); other points are invalid.

    Raises
    ------
    NoDepthError
        When fewer than 100 grid points have depth inside ``z_range``.
    """
    k = frame.intrinsics
    z = frame.depth[::stride, ::stride]
    valid = np.isfinite(z) & (z > 0) & (z >= z_range[0]) & (z <= z_range[1])
    if np.count_nonzero(valid) < 100:
        raise NoDepthError(f"frame {frame.id}: no valid depth between {z_range[0]:g} and "
                           f"{z_range[1]:g} m")
    x_over_z, y_over_z = k.pixel_rays(stride)        # undistorted rays, cached per camera
    z = np.where(valid, z, 0).astype(np.float32)
    points = np.empty(z.shape + (3,), np.float32)
    points[..., 0] = z * x_over_z
    points[..., 1] = z * y_over_z
    points[..., 2] = z
    return OrganizedCloud(points, valid, frame.color[::stride, ::stride], stride)


def to_open3d(points: np.ndarray, colors: np.ndarray | None = None):
    """An Open3D tensor point cloud of ``points``.

    Parameters
    ----------
    points : ndarray, shape (N, 3)
        Points (m).
    colors : ndarray, shape (N, 3), uint8, optional
        RGB colours.

    Returns
    -------
    open3d.t.geometry.PointCloud
    """
    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud(
        o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32)))
    if colors is not None:
        cloud.point.colors = o3d.core.Tensor(
            np.ascontiguousarray(colors, dtype=np.float32) / 255.0)
    return cloud
