"""The depth sensor's scale, measured on the rig and applied with the rest of a calibration.

``pointgrasp calibrate`` measures the scale from depth-only marker centres
(:func:`depth_point`) at the arm's commanded positions (:func:`measure_depth_scale`), or,
where it has views of a board, from the board's depth
(:meth:`pointgrasp.tasks.lens.BoardViews.depth_scale`).

``pointgrasp marker|perceive|batch --calibration FILE`` share :func:`load_correction`: the
depth bend and scale ``pointgrasp calibrate`` measured (depth divided by
``s (1 + k r^2)``), the lens it measured (``result.lens``) or the one a calibrate-camera
camera.json holds, and the fusion's noise with the measured depth-scale uncertainty in
place of the prior; :class:`CorrectedCamera` applies the same to a live camera.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from calibration.sensor import (
    DepthScale,
    SensorCalibrationError,
    fit_depth_scale,
    radius2_image,
)
from calibration.store import CalibrationFileError, CalibrationRecord, read_calibration
from drivers.frames import Intrinsics, RGBDFrame
from pointgrasp.errors import PerceptionError
from pointgrasp.markers.detection import MarkerMeasurement, MarkerNoise, center_px
from pointgrasp.tasks.lens import lens_intrinsics, read_lens


# --- measuring the depth scale (pointgrasp calibrate) -------------------------------------
def depth_point(measurement: MarkerMeasurement, intrinsics) -> np.ndarray | None:
    """The marker centre from depth alone (3,) m: the ray through its centre pixel (lens
    undone) times the depth there, or None without depth. A depth scale scales these
    points about the camera centre; ArUco plays no part but to find the pixel."""
    if measurement.depth_z is None:
        return None
    ray = intrinsics.undistort(center_px(measurement.corners)[None])[0]
    return np.array([ray[0], ray[1], 1.0]) * measurement.depth_z


def measure_depth_scale(depth_points: np.ndarray, commanded: np.ndarray) -> DepthScale:
    """The depth scale from depth-only centres at commanded positions (1-D track or 3-D),
    points without depth left out; PerceptionError when too few remain."""
    depth_points = np.asarray(depth_points, float)
    valid = np.all(np.isfinite(depth_points), axis=1)
    try:
        return fit_depth_scale(depth_points[valid], np.asarray(commanded, float)[valid])
    except SensorCalibrationError as exc:
        raise PerceptionError(f"the depth scale cannot be measured: {exc}") from None


# --- applying a calibration -----------------------------------------------------------------
def _finite(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def record_depth_correction(record: CalibrationRecord) -> tuple[float, float, float | None]:
    """The depth bend ``k``, scale ``s`` and the scale's standard error a calibration holds
    (0, 1 and None where it holds none). A depth scale counts only with its
    ``depth_scale_std``: older Dobot files stored the hand-eye fit's scale under that name."""
    bend = record.result.get("depth_bend")
    scale, std = record.result.get("depth_scale"), record.result.get("depth_scale_std")
    measured = _finite(scale) and scale > 0 and _finite(std) and std >= 0
    return (float(bend) if _finite(bend) else 0.0, float(scale) if measured else 1.0,
            float(std) if measured else None)


@dataclass(frozen=True)
class FrameCorrection:
    """A calibration's corrections for frames of one camera.

    Attributes
    ----------
    bend, depth_scale : float
        The depth bend ``k`` and scale ``s`` taken out (0 and 1: none).
    depth_scale_std : float or None
        The scale's standard error, None when the file did not measure it.
    intrinsics : Intrinsics or None
        The file's intrinsics (with distortion) replacing the frames', or None.
    """

    bend: float = 0.0
    depth_scale: float = 1.0
    depth_scale_std: float | None = None
    intrinsics: Intrinsics | None = None

    def apply(self, frame: RGBDFrame) -> RGBDFrame:
        """``frame`` with its depth divided by ``s (1 + k r^2)`` (``r`` about the principal
        point ``calibrate`` measured the bend about: the file's lens when it holds one, else
        the frame's own) and the file's intrinsics."""
        if self.bend != 0 or self.depth_scale != 1.0:
            k = self.intrinsics or frame.intrinsics   # the principal point it was measured about
            gain = self.depth_scale * (1.0 + self.bend * _radius2(k.height, k.width, k.cx,
                                                                  k.cy))
            frame = replace(frame, depth=(frame.depth / gain).astype(frame.depth.dtype))
        if self.intrinsics is not None:
            frame = replace(frame, intrinsics=self.intrinsics)
        return frame

    def noise(self, base: MarkerNoise | None = None) -> MarkerNoise:
        """``base`` (default :class:`MarkerNoise`) with the systematic terms of absolute
        measurement: the measured depth-scale uncertainty, else the uncalibrated prior,
        and the printed size's prior."""
        return (base or MarkerNoise()).with_priors(self.depth_scale_std)

    def to_dict(self) -> dict:
        return {"depth_bend": self.bend, "depth_scale": self.depth_scale,
                "depth_scale_std": self.depth_scale_std,
                "intrinsics": self.intrinsics is not None}


def correction_from_record(record: CalibrationRecord, intrinsics: Intrinsics,
                           source: str = "calibration") -> FrameCorrection:
    """The corrections ``record`` holds for frames with ``intrinsics``.

    Raises
    ------
    CalibrationFileError
        The file's camera has another image size than the frames.
    """
    bend, scale, std = record_depth_correction(record)
    camera = record.camera
    if (camera.get("width"), camera.get("height")) != (intrinsics.width, intrinsics.height):
        raise CalibrationFileError(f"{source}: calibrated for {camera.get('width')}x"
                                   f"{camera.get('height')} images, these are "
                                   f"{intrinsics.width}x{intrinsics.height}")
    # calibrate keeps the lens it measured under result.lens (camera stays the nominal
    # one, which says which camera the file is for); a lens-only file has it in camera
    entry = record.result.get("lens")
    if not isinstance(entry, dict) and isinstance(camera.get("distortion"), list):
        entry = camera
    lens = None
    if isinstance(entry, dict):
        try:
            lens = lens_intrinsics(entry, intrinsics.width, intrinsics.height)
        except (KeyError, TypeError, ValueError) as exc:
            raise CalibrationFileError(f"{source}: malformed lens ({exc})") from None
    return FrameCorrection(bend, scale, std, lens)


@lru_cache(maxsize=8)
def _radius2(height: int, width: int, cx: float, cy: float) -> np.ndarray:
    """:func:`calibration.sensor.radius2_image`, once per camera (a frame's worth of work)."""
    return radius2_image((height, width), cx, cy)


class CorrectedCamera:
    """A camera whose frames come out through a :class:`FrameCorrection`."""

    def __init__(self, camera, correction: FrameCorrection):
        self.camera, self.correction = camera, correction

    @property
    def intrinsics(self) -> Intrinsics:
        return self.correction.intrinsics or self.camera.intrinsics

    def read(self) -> RGBDFrame:
        return self.correction.apply(self.camera.read())

    def close(self) -> None:
        self.camera.close()


def load_correction(path: str | None, intrinsics: Intrinsics) -> FrameCorrection:
    """The corrections the calibration file at ``path`` holds for frames with ``intrinsics``
    (none when ``path`` is None): a ``pointgrasp calibrate`` file, or the camera.json that
    ``calibrate-camera`` wrote (its lens alone)."""
    if path is None:
        return FrameCorrection()
    if _is_camera_json(path):
        lens = read_lens(path, "--calibration")
        try:
            return FrameCorrection(intrinsics=lens_intrinsics(lens, intrinsics.width,
                                                              intrinsics.height))
        except ValueError as exc:
            raise CalibrationFileError(f"{path}: {exc}") from None
    return correction_from_record(read_calibration(path), intrinsics, str(path))


def _is_camera_json(path: str) -> bool:
    """Whether ``path`` holds a camera.json (intrinsics, no rig) rather than a calibration."""
    try:
        document = json.loads(Path(path).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False              # read_calibration says what is wrong with it
    return isinstance(document, dict) and "fx" in document and "rig" not in document
