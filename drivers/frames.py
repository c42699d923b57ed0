"""Frame types shared by every camera: intrinsics and registered RGB-D frames."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from drivers.errors import FrameError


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
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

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

    @property
    def K(self) -> np.ndarray:
        """Camera matrix, shape (3, 3)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def horizontal_fov_deg(self) -> float:
        """Horizontal field of view (degrees)."""
        return float(np.degrees(2.0 * np.arctan2(self.width / 2.0, self.fx)))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project camera-frame points to pixels.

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
        z = p[:, 2]
        return np.stack([self.fx * p[:, 0] / z + self.cx, self.fy * p[:, 1] / z + self.cy], axis=1)

    @classmethod
    def from_fov(cls, width: int, height: int, horizontal_fov_deg: float) -> Intrinsics:
        """Square-pixel intrinsics with the principal point at the image centre."""
        f = (width / 2.0) / np.tan(np.radians(horizontal_fov_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, width, height)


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

