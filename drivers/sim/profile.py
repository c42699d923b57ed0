"""Error profiles of the simulated rig: which error sources are on, and how large.

``realistic`` (the default for runs and experiments) has every source the papers
met; ``ideal`` turns each off. To measure what one source costs, start from one
and switch a field with :func:`dataclasses.replace`.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class ErrorProfile:
    """Magnitudes of the simulated error sources; 0 or False turns a source off.

    Systematic errors are drawn once per rig (seeded) with the magnitude given
    here and a random sign or direction.

    Attributes
    ----------
    depth_noise : bool
        Random depth noise growing with distance (Nguyen et al. 2012), disparity
        quantisation, holes at depth edges and dropouts.
    depth_scale_error : tuple of float
        Range of ``|scale - 1|`` of the depth readings (fraction).
    depth_radial_distortion : float
        Depth bend at the image corners as a fraction of depth (a flat table seen
        by a structured-light sensor curves toward the corners).
    misregistration_px : int
        Largest shift of depth against colour (px), each axis.
    focal_error : float
        Largest relative error of the nominal focal length against the true one.
    principal_point_error_px : int
        Largest offset of the true principal point from the image centre (px), each axis.
    marker_size_error : tuple of float
        Range of the printed marker's relative size error ``|true / nominal - 1|``.
    table_tilt_deg : tuple of float
        Range of the table's tilt against the robot's z axis (degrees).
    color_noise : float
        Standard deviation of colour noise (8-bit levels).
    blur_sigma : float
        Gaussian blur of the colour image (px).
    backlash : bool
        Play in the joints as the rig file gives it.
    lost_steps : bool
        Steps lost when a move is too fast or a joint is overloaded.
    unknown_start : bool
        The arm starts away from where the firmware believes it is.
    """

    depth_noise: bool = True
    depth_scale_error: tuple[float, float] = (0.01, 0.02)
    depth_radial_distortion: float = 0.003
    misregistration_px: int = 2
    focal_error: float = 0.01
    principal_point_error_px: int = 3
    marker_size_error: tuple[float, float] = (0.01, 0.03)
    table_tilt_deg: tuple[float, float] = (0.3, 0.6)
    color_noise: float = 2.5
    blur_sigma: float = 0.6
    backlash: bool = True
    lost_steps: bool = True
    unknown_start: bool = True

    @classmethod
    def realistic(cls) -> ErrorProfile:
        return cls()

    @classmethod
    def ideal(cls) -> ErrorProfile:
        off = {f.name: (0.0, 0.0) if isinstance(f.default, tuple) else type(f.default)(0)
               for f in fields(cls)}
        return cls(**off)

    @classmethod
    def named(cls, name: str) -> ErrorProfile:
        """``"realistic"`` or ``"ideal"``."""
        if name == "realistic":
            return cls.realistic()
        if name == "ideal":
            return cls.ideal()
        raise ValueError(f"unknown error profile {name!r} (use realistic or ideal)")


@dataclass(frozen=True)
class RigErrors:
    """The systematic errors drawn for one simulated rig (what a calibration must absorb).

    Attributes
    ----------
    depth_scale : float
        Measured depth = true depth x this (before distortion and noise).
    depth_radial : float
        Relative depth bend at the image corners.
    misregistration_px : tuple of int
        Shift (dx, dy) of depth against colour (px).
    focal_scale : float
        True focal length = nominal x this.
    principal_offset_px : tuple of int
        True principal point = nominal - this (px).
    marker_scale : float
        Printed marker size = nominal x this.
    table_tilt : float
        Table tilt against the robot's z axis (rad).
    table_tilt_axis : float
        Direction in the robot's x-y plane of the tilt axis (rad).
    """

    depth_scale: float = 1.0
    depth_radial: float = 0.0
    misregistration_px: tuple[int, int] = (0, 0)
    focal_scale: float = 1.0
    principal_offset_px: tuple[int, int] = (0, 0)
    marker_scale: float = 1.0
    table_tilt: float = 0.0
    table_tilt_axis: float = 0.0

    @classmethod
    def draw(cls, profile: ErrorProfile, rng: np.random.Generator) -> RigErrors:
        def signed(bounds: tuple[float, float]) -> float:
            return float(rng.choice([-1.0, 1.0]) * rng.uniform(*bounds))

        def pixels(largest: int) -> tuple[int, int]:
            return tuple(int(v) for v in rng.integers(-largest, largest + 1, 2))

        return cls(
            depth_scale=1.0 + signed(profile.depth_scale_error),
            depth_radial=profile.depth_radial_distortion,
            misregistration_px=pixels(profile.misregistration_px),
            focal_scale=1.0 + float(rng.uniform(-1, 1)) * profile.focal_error,
            principal_offset_px=pixels(profile.principal_point_error_px),
            marker_scale=1.0 + signed(profile.marker_size_error),
            table_tilt=float(np.radians(rng.uniform(*profile.table_tilt_deg))),
            table_tilt_axis=float(rng.uniform(0.0, 2 * np.pi)))
