"""The simulated RGB-D camera (an Orbbec Astra S by default) behind the ``Camera`` protocol.

A frame is the MuJoCo render seen through the sensor model of the rig's error
profile: the true intrinsics differ from the nominal ones the frame carries, and a
distorting lens (:class:`LensWarp`) bends the pinhole render; depth has a scale
error and a radial bend, then noise growing with distance, quantisation, holes at
edges and a shift against colour; colour is blurred and noisy.
"""

from __future__ import annotations

import math
from contextlib import AbstractContextManager
from dataclasses import replace
from typing import Protocol

import cv2
import numpy as np

from drivers.frames import Intrinsics, RGBDFrame
from drivers.rigs import RigSpec
from drivers.sim.profile import ErrorProfile, RigErrors
from drivers.synthetic import NOISELESS, DepthNoise, apply_depth_noise


class CameraSource(Protocol):
    """What :class:`SimCamera` looks through: the rendered world of a simulated rig."""

    rig: RigSpec
    profile: ErrorProfile
    errors: RigErrors
    lock: AbstractContextManager
    """Held while a frame is rendered; re-entrant."""
    time_s: float
    """Simulated time (s), the frames' timestamp."""
    noise_rng: np.random.Generator
    """Seeds each frame's sensor noise."""
    warp: LensWarp
    """Where each image pixel looks in the padded render."""

    def true_intrinsics(self) -> Intrinsics:
        """The camera's true intrinsics."""

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free colour (H', W', 3) uint8 and depth (H', W') float32 m, padded."""

    def close(self) -> None:
        """Free the renderer."""


def true_intrinsics(rig: RigSpec, errors: RigErrors) -> Intrinsics:
    """The true intrinsics (with the lens's distortion) of ``rig``'s camera under
    ``errors``; the software is given the nominal, pinhole ones."""
    cam = rig.camera
    f = cam.focal_px * errors.focal_scale
    dx, dy = errors.principal_offset_px
    return Intrinsics(f, f, (cam.width - 1) / 2 - dx, (cam.height - 1) / 2 - dy,
                      cam.width, cam.height, errors.distortion)


class LensWarp:
    """The image of the true camera from a padded, centred pinhole render.

    The renderer draws a pinhole camera of the true focal length, ``padding`` pixels
    wider on each side than the image, its principal point at the centre. Cropping it
    off-centre by the principal offset gives the true principal point; a distorting
    lens then moves every pixel: image pixel ``(u, v)`` sees along the ray
    :meth:`~drivers.frames.Intrinsics.pixel_rays` gives it, which meets the render at
    its ideal (pinhole) pixel. The padding grows to hold the rays of a barrel lens.

    Parameters
    ----------
    k : Intrinsics
        The true intrinsics, distortion included.
    offset_px : tuple of int
        The principal offset ``(dx, dy)`` (px): the true principal point is the image
        centre minus it.
    min_padding : int
        Padding for the offset alone (px): the largest offset the profile draws.
    """

    def __init__(self, k: Intrinsics, offset_px: tuple[int, int], min_padding: int):
        self.k = k
        self.width, self.height = k.width, k.height
        dx, dy = offset_px
        self.maps = None
        self.padding = int(min_padding)
        if k.distortion:
            x, y = k.pixel_rays()
            u, v = k.fx * x + k.cx, k.fy * y + k.cy    # ideal pixels, image frame
            beyond = max(0.0, -float(u.min()), float(u.max()) - (k.width - 1),
                         -float(v.min()), float(v.max()) - (k.height - 1))
            # One pixel more for the bilinear neighbours of the outermost rays.
            self.padding += math.ceil(beyond) + 1
            self.maps = ((u + self.padding + dx).astype(np.float32),
                         (v + self.padding + dy).astype(np.float32))
        self.origin = (self.padding + dx, self.padding + dy)

    @property
    def render_size(self) -> tuple[int, int]:
        """(width, height) of the padded render (px)."""
        return self.width + 2 * self.padding, self.height + 2 * self.padding

    def apply(self, image: np.ndarray, nearest: bool = False, fill: float = 0) -> np.ndarray:
        """The image-sized view of a padded render ``image`` (H', W'[, C]).

        ``nearest`` for depth and labels (no value that is not in the render), else
        bilinear; ``fill`` where a ray leaves the render (never, by the padding).
        """
        if self.maps is None:
            x0, y0 = self.origin
            return image[y0:y0 + self.height, x0:x0 + self.width]
        flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(image, *self.maps, flags, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=fill)


class SimCamera:
    """Frames of the simulated camera, with the nominal intrinsics a user would be given.

    Parameters
    ----------
    sim : CameraSource
        The world it sees (the :class:`~drivers.sim.rig.SimRig`).
    """

    def __init__(self, sim: CameraSource):
        self._sim = sim
        cam = sim.rig.camera
        self._intrinsics = Intrinsics(cam.focal_px, cam.focal_px, (cam.width - 1) / 2,
                                      (cam.height - 1) / 2, cam.width, cam.height)
        profile, errors = sim.profile, sim.errors
        noise = DepthNoise() if profile.depth_noise else NOISELESS
        self.noise = replace(noise, z_range=cam.range, misregistration_px=errors.misregistration_px)
        self._count = 0
        # Depth bend: 0 at the principal point, depth_radial at the image corners.
        k = sim.true_intrinsics()
        v, u = np.mgrid[0:cam.height, 0:cam.width].astype(np.float32)
        r2 = ((u - k.cx) ** 2 + (v - k.cy) ** 2) / (((cam.width - 1) / 2) ** 2
                                                   + ((cam.height - 1) / 2) ** 2)
        self._depth_gain = (errors.depth_scale * (1.0 + errors.depth_radial * r2)).astype(
            np.float32)

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intrinsics

    def read(self) -> RGBDFrame:
        """Render the scene as it is now and apply the sensor model."""
        sim = self._sim
        with sim.lock:
            rgb, depth = sim.render()
            timestamp = sim.time_s
            frame_id = f"{self._count:06d}"
            self._count += 1
            # The noise draws too: frames stay reproducible whichever thread reads them.
            seed = int(sim.noise_rng.integers(2**63))
        # The pinhole render through the true principal point and lens. Depth is along
        # the optical axis, so a pixel that sees along a ray keeps that ray's depth.
        rgb = sim.warp.apply(rgb)
        depth = sim.warp.apply(depth, nearest=True) * self._depth_gain
        rng = np.random.default_rng(seed)
        depth = apply_depth_noise(depth, self.noise, self._intrinsics, rng)
        profile = sim.profile
        if profile.blur_sigma > 0:
            rgb = cv2.GaussianBlur(rgb, (0, 0), profile.blur_sigma)
        if profile.color_noise > 0:
            # OpenCV's generator is several times faster than numpy's here; seeding it
            # from the rig's generator keeps frames reproducible.
            noise = np.empty(rgb.shape, np.float32)
            cv2.setRNGSeed(int(rng.integers(2**31)))
            cv2.randn(noise, 0.0, profile.color_noise)
            rgb = cv2.add(rgb, noise, dtype=cv2.CV_8U)
        rgb = np.ascontiguousarray(rgb)
        return RGBDFrame(rgb, depth, self._intrinsics, timestamp, frame_id)

    def close(self) -> None:
        self._sim.close()
