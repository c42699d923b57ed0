"""The simulated RGB-D camera (an Orbbec Astra S by default) behind the ``Camera`` protocol.

A frame is the MuJoCo render seen through the sensor model of the rig's error
profile: the true intrinsics differ from the nominal ones the frame carries; depth
has a scale error and a radial bend, then noise growing with distance,
quantisation, holes at edges and a shift against colour; colour is blurred and
noisy.
"""

from __future__ import annotations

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
    padding: int
    """Pixels rendered beyond the image on each side, room for the principal point offset."""

    def true_intrinsics(self) -> Intrinsics:
        """The camera's true intrinsics."""

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free colour (H', W', 3) uint8 and depth (H', W') float32 m, padded."""

    def close(self) -> None:
        """Free the renderer."""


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
        cam = sim.rig.camera
        with sim.lock:
            rgb, depth = sim.render()
            timestamp = sim.time_s
            frame_id = f"{self._count:06d}"
            self._count += 1
            # The noise draws too: frames stay reproducible whichever thread reads them.
            seed = int(sim.noise_rng.integers(2**63))
        # Cropping the padded render off-centre puts the true principal point off-centre.
        dx, dy = sim.errors.principal_offset_px
        x0, y0 = sim.padding + dx, sim.padding + dy
        rgb = rgb[y0:y0 + cam.height, x0:x0 + cam.width]
        depth = depth[y0:y0 + cam.height, x0:x0 + cam.width] * self._depth_gain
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
