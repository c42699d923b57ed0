"""Error profiles of the simulated rig: which error sources are on, and how large.

``realistic`` (the default for runs and experiments) has every source the papers
met; ``ideal`` turns each off. To measure what one source costs, start from one
and switch a field with :func:`dataclasses.replace` (lens distortion, off in both:
``replace(ErrorProfile.realistic(), lens_distortion=LENS_DISTORTION)``).

A rig's systematic errors (:class:`RigErrors`) are a function of its seed alone
(:meth:`RigErrors.for_seed`), drawn from a stream of their own: whatever else a
command draws from the seed (a scene, the arm's start, per-frame noise), the same
seed is the same camera and table.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

ERRORS_STREAM = 1
"""Spawn key, under the rig's seed, of the stream the systematic errors are drawn from
(child 1 of ``SeedSequence(seed).spawn(4)``, as :class:`~drivers.sim.rig.SimRig` has
always drawn them; its other children seed the scene, the arm's start and the noise)."""
LENS_DISTORTION = (0.05, 0.15)
"""A range of ``|k1|`` that a cheap wide lens shows (to turn ``lens_distortion`` on)."""
LENS_K2_FRACTION = 0.5       # |k2| up to this fraction of |k1|
LENS_TANGENTIAL = 1e-3       # |p1|, |p2| up to this (a lens slightly off the sensor's axis)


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
        Range of the printer's relative scale error ``|true / nominal - 1|``: every
        marker of the rig, the arm's and the table's, is printed with it (one printer,
        one sheet), so ArUco's z errs by as much.
    table_tilt_deg : tuple of float
        Range of the table's tilt against the robot's z axis (degrees).
    lens_distortion : tuple of float
        Range of ``|k1|``, the colour lens's radial distortion (OpenCV's model; barrel
        or pincushion at random); ``k2`` is drawn up to half of ``k1`` and the
        tangential ``p1``, ``p2`` up to 1e-3 each. Off (``(0, 0)``) in ``realistic``,
        which takes the Astra S's colour lens as near-pinhole at 640x480 (a narrow
        60 degree field of view): its camera errs in focal length and principal point.
        :data:`LENS_DISTORTION` turns it on (a wide, cheap lens such as a webcam's).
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
    lens_distortion: tuple[float, float] = (0.0, 0.0)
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
        Printed marker size = nominal x this, for every marker of the rig.
    table_tilt : float
        Table tilt against the robot's z axis (rad).
    table_tilt_axis : float
        Direction in the robot's x-y plane of the tilt axis (rad).
    distortion : tuple of float
        The colour lens's true distortion ``(k1, k2, p1, p2, k3)`` (OpenCV's model, on
        the true intrinsics), or ``()`` for a pinhole lens.
    """

    depth_scale: float = 1.0
    depth_radial: float = 0.0
    misregistration_px: tuple[int, int] = (0, 0)
    focal_scale: float = 1.0
    principal_offset_px: tuple[int, int] = (0, 0)
    marker_scale: float = 1.0
    table_tilt: float = 0.0
    table_tilt_axis: float = 0.0
    distortion: tuple[float, ...] = ()

    @classmethod
    def for_seed(cls, profile: ErrorProfile, seed: int) -> RigErrors:
        """The errors of the rig of ``seed``: the same for every command and scene."""
        stream = np.random.SeedSequence(seed, spawn_key=(ERRORS_STREAM,))
        return cls.draw(profile, np.random.default_rng(stream))

    @classmethod
    def draw(cls, profile: ErrorProfile, rng: np.random.Generator) -> RigErrors:
        """Draw each error of ``profile`` from ``rng`` (the lens last, so that turning it
        on leaves the other errors of a seed as they were)."""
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
            table_tilt_axis=float(rng.uniform(0.0, 2 * np.pi)),
            distortion=_lens(profile.lens_distortion, rng))

    def to_dict(self) -> dict:
        """The errors as JSON types (``truth.json``'s ``errors``)."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
                for f in fields(self)}


def _lens(k1_range: tuple[float, float], rng: np.random.Generator) -> tuple[float, ...]:
    """``(k1, k2, p1, p2, k3)`` with ``|k1|`` in ``k1_range``, or ``()`` when it is off."""
    if max(k1_range) <= 0:
        return ()
    k1 = float(rng.choice([-1.0, 1.0]) * rng.uniform(*k1_range))
    k2 = float(rng.uniform(-1.0, 1.0) * LENS_K2_FRACTION * abs(k1))
    p1, p2 = (float(v) for v in rng.uniform(-LENS_TANGENTIAL, LENS_TANGENTIAL, 2))
    return (k1, k2, p1, p2, 0.0)
