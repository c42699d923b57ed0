"""Frame types shared by every camera: intrinsics and registered RGB-D frames."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Protocol, runtime_checkable

import numpy as np

from drivers.errors import FrameError

DISTORTION_LENGTHS = (0, 4, 5, 8)     # OpenCV's: k1 k2 p1 p2 [k3 [k4 k5 k6]]
UNDISTORT_ITERATIONS = 20


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the colour camera, in pixels.

    Parameters
    ----------
    fx, fy : float
        Focal lengths (px).
    cx, cy : float
        Principal point (px), measured from the centre of the top-left pixel.
    width, height : int
        Image size (px).
    distortion : tuple of float
        OpenCV's lens distortion ``(k1, k2, p1, p2[, k3[, k4, k5, k6]])``, 4, 5 or 8
        numbers, or ``()`` for none. Pixels are distorted: :meth:`project` distorts,
        :meth:`undistort` and :meth:`pixel_rays` undo it.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if not np.isfinite(value):
                raise FrameError(f"intrinsics {name} is not a finite number: {value!r}")
        if self.fx <= 0 or self.fy <= 0:
            raise FrameError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) != self.width or int(self.height) != self.height:
            raise FrameError("image width and height must be integers")
        if self.width <= 0 or self.height <= 0:
            raise FrameError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "distortion", tuple(float(c) for c in self.distortion))
        if len(self.distortion) not in DISTORTION_LENGTHS:
            raise FrameError(f"distortion has 4, 5 or 8 coefficients (k1 k2 p1 p2 [k3 [k4 k5 "
                             f"k6]]), got {len(self.distortion)}")
        if not all(np.isfinite(self.distortion)):
            raise FrameError(f"distortion coefficients must be finite, got {self.distortion}")
        if not any(self.distortion):
            object.__setattr__(self, "distortion", ())     # all zeros: the pinhole model

    @property
    def K(self) -> np.ndarray:
        """Camera matrix, shape (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def horizontal_fov_deg(self) -> float:
        """Horizontal field of view (degrees)."""
        return float(np.degrees(2.0 * np.arctan2(self.width / 2.0, self.fx)))

    @property
    def D(self) -> np.ndarray | None:
        """Distortion coefficients as OpenCV takes them, shape (n,), or None for none."""
        return np.array(self.distortion) if self.distortion else None

    @property
    def undistorted(self) -> Intrinsics:
        """The same camera without lens distortion."""
        return replace(self, distortion=())

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project camera-frame points to (distorted) pixels.

        Parameters
        ----------
        points_cam : ndarray, shape (N, 3)
            Points in the camera frame (m), z > 0.

        Returns
        -------
        ndarray, shape (N, 2)
            Pixel coordinates (u, v).
        """
        p = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        xy = self.distort(p[:, :2] / p[:, 2:3])
        return np.stack([self.fx * xy[:, 0] + self.cx, self.fy * xy[:, 1] + self.cy], axis=1)

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Ideal normalised image coordinates, shape (N, 2), to distorted ones (OpenCV's model)."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        if not self.distortion:
            return xy
        k1, k2, p1, p2, k3, k4, k5, k6 = (self.distortion + (0.0,) * 8)[:8]
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = ((1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6))))
        return np.stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                         y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], axis=1)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Pixels, shape (N, 2), to ideal normalised coordinates ``(x/z, y/z)``, shape (N, 2).

        Gauss-Newton on :meth:`distort` (numerical Jacobian): exact to 1e-9 over the
        image for the distortions real lenses have.
        """
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        target = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], 1)
        if not self.distortion:
            return target
        xy, eps = target.copy(), 1e-7
        for _ in range(UNDISTORT_ITERATIONS):
            residual = self.distort(xy) - target
            if np.max(np.abs(residual)) < 1e-12:
                break
            jx = (self.distort(xy + [eps, 0.0]) - self.distort(xy)) / eps
            jy = (self.distort(xy + [0.0, eps]) - self.distort(xy)) / eps
            det = jx[:, 0] * jy[:, 1] - jy[:, 0] * jx[:, 1]
            xy[:, 0] -= (jy[:, 1] * residual[:, 0] - jy[:, 0] * residual[:, 1]) / det
            xy[:, 1] -= (jx[:, 0] * residual[:, 1] - jx[:, 1] * residual[:, 0]) / det
        return xy

    def pixel_rays(self, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """``x/z`` and ``y/z`` of every ``stride``-th pixel's ray, each float32 of shape
        (rows, cols) (or broadcastable to it: (1, cols) and (rows, 1) without distortion).

        Computed once per camera and stride (an undistortion map), so back-projecting a
        frame costs no more with distortion than without.
        """
        return _pixel_rays(self, int(stride))

    @classmethod
    def from_fov(cls, width: int, height: int, horizontal_fov_deg: float) -> Intrinsics:
        """Square-pixel intrinsics with the principal point at the image centre."""
        f = (width / 2.0) / np.tan(np.radians(horizontal_fov_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


@lru_cache(maxsize=16)
def _pixel_rays(k: Intrinsics, stride: int) -> tuple[np.ndarray, np.ndarray]:
    cols = np.arange(0, k.width, stride, dtype=float)
    rows = np.arange(0, k.height, stride, dtype=float)
    if not k.distortion:
        return (((cols - k.cx) / k.fx).astype(np.float32)[None, :],
                ((rows - k.cy) / k.fy).astype(np.float32)[:, None])
    uu, vv = np.meshgrid(cols, rows)
    xy = k.undistort(np.stack([uu.ravel(), vv.ravel()], 1))
    return (xy[:, 0].reshape(uu.shape).astype(np.float32),
            xy[:, 1].reshape(uu.shape).astype(np.float32))


@dataclass(frozen=True)
class RGBDFrame:
    """A colour image with depth registered to it.

    Parameters
    ----------
    color : ndarray, shape (H, W, 3), uint8
        RGB image (not BGR).
    depth : ndarray, shape (H, W), float32
        Depth along the optical axis (m) of each colour pixel; 0 or NaN = no reading.
    intrinsics : Intrinsics
        Intrinsics of the colour camera (which the depth is registered to).
    timestamp : float
        Capture time (s); 0 when unknown.
    id : str
        Frame identifier, unique within its source.
    """

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    timestamp: float = 0.0
    id: str = field(default="0")

    def __post_init__(self) -> None:
        color, depth = self.color, self.depth
        if not isinstance(color, np.ndarray) or color.ndim != 3 or color.shape[2] != 3:
            raise FrameError(f"frame {self.id}: colour must be an HxWx3 array, got "
                             f"{getattr(color, 'shape', type(color).__name__)}")
        if color.dtype != np.uint8:
            raise FrameError(f"frame {self.id}: colour must be uint8, got {color.dtype}")
        if not isinstance(depth, np.ndarray) or depth.ndim != 2:
            raise FrameError(f"frame {self.id}: depth must be an HxW array, got "
                             f"{getattr(depth, 'shape', type(depth).__name__)}")
        if depth.dtype != np.float32:
            raise FrameError(f"frame {self.id}: depth must be float32 metres, got {depth.dtype}")
        if depth.shape != color.shape[:2]:
            raise FrameError(f"frame {self.id}: depth {depth.shape[1]}x{depth.shape[0]} and "
                             f"colour {color.shape[1]}x{color.shape[0]} differ in size")
        k = self.intrinsics
        if (k.height, k.width) != depth.shape:
            raise FrameError(f"frame {self.id}: image is {depth.shape[1]}x{depth.shape[0]} "
                             f"but the intrinsics say {k.width}x{k.height}")
        if np.any(depth < 0):
            raise FrameError(f"frame {self.id}: depth has negative values")

    @property
    def valid_depth(self) -> np.ndarray:
        """Mask of pixels with a depth reading, shape (H, W), bool."""
        return np.isfinite(self.depth) & (self.depth > 0)


@runtime_checkable
class Camera(Protocol):
    """Anything that delivers registered RGB-D frames."""

    @property
    def intrinsics(self) -> Intrinsics:
        """Intrinsics of the colour stream."""

    def read(self) -> RGBDFrame:
        """Capture (or read) the next frame."""

    def close(self) -> None:
        """Release the device."""

