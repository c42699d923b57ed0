"""Registration of a depth image to the colour camera.

Sources that deliver depth in the depth camera's own pixel grid (OpenNI2
without hardware registration, raw Kinect-class sensors) need their depth
re-projected into the colour image before the two can be used together.
"""

from __future__ import annotations

import numpy as np

from drivers.errors import FrameError
from drivers.frames import Intrinsics


def register_depth_to_color(depth: np.ndarray, depth_intrinsics: Intrinsics,
                            color_intrinsics: Intrinsics,
                            T_color_depth: np.ndarray) -> np.ndarray:
    """Re-project a depth image into the colour camera's pixel grid.

    Each valid depth pixel is back-projected to a 3-D point in the depth
    camera frame, moved into the colour camera frame and projected into the
    colour image; where several land on one colour pixel the nearest wins
    (a z-buffer), so background never shows through foreground.

    Parameters
    ----------
    depth : ndarray, shape (Hd, Wd), float
        Depth along the depth camera's optical axis (m); 0 or NaN = no reading.
    depth_intrinsics, color_intrinsics : Intrinsics
        Intrinsics of the two cameras.
    T_color_depth : ndarray, shape (4, 4)
        Maps depth-camera points into the colour-camera frame (m).

    Returns
    -------
    ndarray, shape (Hc, Wc), float32
        Depth along the colour camera's optical axis (m); 0 = no reading.
    """
    depth = np.asarray(depth)
    if depth.shape != (depth_intrinsics.height, depth_intrinsics.width):
        raise FrameError(f"depth image has shape {depth.shape}, the depth intrinsics say "
                         f"{depth_intrinsics.width}x{depth_intrinsics.height}")
    T = np.asarray(T_color_depth, dtype=float)
    if T.shape != (4, 4) or not np.allclose(T[3], [0, 0, 0, 1]) or \
            not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6) or \
            np.linalg.det(T[:3, :3]) < 0:
        raise FrameError("T_color_depth must be a 4x4 rigid transform")
    v, u = np.nonzero(np.isfinite(depth) & (depth > 0))
    z = depth[v, u].astype(float)
    k = depth_intrinsics
    points_depth = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)
    points_color = points_depth @ T[:3, :3].T + T[:3, 3]
    in_front = points_color[:, 2] > 0
    points_color = points_color[in_front]
    c = color_intrinsics
    zc = points_color[:, 2]
    uc = np.rint(c.fx * points_color[:, 0] / zc + c.cx).astype(np.int64)
    vc = np.rint(c.fy * points_color[:, 1] / zc + c.cy).astype(np.int64)
    inside = (uc >= 0) & (uc < c.width) & (vc >= 0) & (vc < c.height)
    registered = np.full(c.height * c.width, np.inf)
    np.minimum.at(registered, vc[inside] * c.width + uc[inside], zc[inside])
    registered[np.isinf(registered)] = 0.0
    return registered.reshape(c.height, c.width).astype(np.float32)
