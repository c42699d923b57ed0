"""Marker measurement: ArUco pose, depth at the centre, and their fusion (paper 002, 3.1).

For each marker seen in a registered RGB-D frame:

1. ArUco corners (``cv2.aruco.ArucoDetector``, edges refined by :mod:`.refine`), the pose by
   IPPE_SQUARE, whose two-fold ambiguity is resolved by the marker normal the depth
   shows (or a normal the caller expects, or the previous pose of a track);
2. ``z_d``, a robust average of the valid depth in a square around the centre;
3. eq 1, ``z = (sigma_d^2 z_RGB + sigma_RGB^2 z_d) / (sigma_RGB^2 + sigma_d^2)``, and
   eq 2, the centre scaled by ``s = z / z_RGB``.

ArUco's z comes from the marker's apparent size, so it is 10-30 times noisier than
x and y, and any error of the printed size biases it; depth measures z directly, but
as wrong as its scale. For absolute positions each sigma holds its source's systematic
term too (:meth:`MarkerNoise.with_priors`): the printed size's uncertainty for ArUco, the
depth scale's for depth (measured by ``pointgrasp calibrate``, else a prior), so that a
calibrated depth carries the fused z and an uncalibrated one shares it with ArUco.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from drivers.frames import RGBDFrame
from pointgrasp.errors import ParameterError
from pointgrasp.markers.refine import EdgeRefiner

FUSED, RGB_ONLY = "fused", "rgb_only"
DEPTH_SCALE_PRIOR = 0.02
"""Relative depth-scale uncertainty of an uncalibrated structured-light sensor: their
scale errs by 1-2 % (the Astra S's and Kinect v1's datasheets give about 1-3 % of range),
so 2 % is a prior, not a measurement; ``pointgrasp calibrate`` measures it."""
MARKER_SIZE_PRIOR = 0.015
"""Relative uncertainty of a marker's printed size, unmeasured: printers and paper
scale a print by 1-2 %; measuring the print with a ruler replaces it."""
BORDER_MARGIN_PX = 2          # a marker this close to the image edge may be cut by it
R_BOARD_MARKER = np.diag([1.0, -1.0, -1.0])
"""Marker axes in the frame of an OpenCV board it is printed on (``R_cam_marker =
R_cam_board @ R_BOARD_MARKER``): boards run y down their rows with z into the board,
a single marker's pose has y up and z out of it, a 180 degree turn about x."""


@dataclass(frozen=True)
class MarkerNoise:
    """The measurement noise model (paper 002's sigma_RGB and sigma_d, as functions of z).

    Attributes
    ----------
    corner_sigma_px : float
        Effective corner noise (px). ArUco's z error is then
        ``sigma_RGB(z) = corner_sigma_px * z^2 / (f * size)``, from ``z = f size / side``.
    depth_sigma_0, depth_sigma_quadratic, depth_z_ref : float
        Per-pixel depth noise ``sigma_d(z) = sigma_0 + sigma_quadratic (z - z_ref)^2`` (m),
        Nguyen et al. 2012's model for structured-light sensors.
    depth_floor : float
        Noise (m) that averaging over the neighbourhood does not remove (quantisation,
        correlated noise).
    depth_scale_std : float
        Relative standard error of the depth scale: ``depth_scale_std`` of a calibration
        file, else :data:`DEPTH_SCALE_PRIOR` (:meth:`with_priors`). Adds
        ``z depth_scale_std`` to sigma_d.
    size_std : float
        Relative uncertainty of the marker's printed size (:data:`MARKER_SIZE_PRIOR`
        unless measured); ArUco's z scales with the size, so it adds ``z size_std``
        to sigma_RGB.

    Both systematic terms are 0 by default (the paper's weights, by noise alone): right
    where positions are compared within one session, as the servo loop and the
    calibrations do, since a depth scale is common to the marker and its target while
    the arm marker's printed-size error is not. Absolute positions want them
    (:meth:`with_priors`, or a calibration's measured scale).
    """

    corner_sigma_px: float = 0.3
    depth_sigma_0: float = 0.0012
    depth_sigma_quadratic: float = 0.0019
    depth_z_ref: float = 0.4
    depth_floor: float = 0.001
    depth_scale_std: float = 0.0
    size_std: float = 0.0

    def with_priors(self, depth_scale_std: float | None = None) -> MarkerNoise:
        """This model with the systematic terms: the measured ``depth_scale_std`` or the
        uncalibrated sensor's prior, and the printed size's prior."""
        return replace(self, depth_scale_std=DEPTH_SCALE_PRIOR if depth_scale_std is None
                       else float(depth_scale_std), size_std=MARKER_SIZE_PRIOR)

    def sigma_rgb(self, z: float, focal_px: float, size: float) -> float:
        """sigma_RGB (m) of ArUco's z at depth ``z`` (m) for a marker of ``size`` (m): the
        corners' noise and the printed size's uncertainty."""
        return math.hypot(self.corner_sigma_px * z * z / (focal_px * size), self.size_std * z)

    def sigma_depth_pixel(self, z: float) -> float:
        """sigma_d (m) of one depth pixel at ``z`` (m)."""
        return self.depth_sigma_0 + self.depth_sigma_quadratic * (z - self.depth_z_ref) ** 2

    def sigma_depth(self, z: float, pixels: int) -> float:
        """sigma_d (m) of the average of ``pixels`` depth readings at ``z`` (m): noise,
        what averaging leaves, and the depth scale's uncertainty."""
        return math.hypot(self.sigma_depth_pixel(z) / math.sqrt(max(pixels, 1)),
                          self.depth_floor, self.depth_scale_std * z)

    @classmethod
    def calibrated(cls, sigma_rgb: float, marker_z: float, sigma_d: float, depth_z: float,
                   focal_px: float, size: float) -> MarkerNoise:
        """The model through sigma_RGB measured at ``marker_z`` and per-pixel sigma_d
        measured at ``depth_z`` (all m), for a marker of ``size`` (m)."""
        base = cls()
        scale = sigma_d / base.sigma_depth_pixel(depth_z)
        return cls(corner_sigma_px=sigma_rgb * focal_px * size / (marker_z * marker_z),
                   depth_sigma_0=base.depth_sigma_0 * scale,
                   depth_sigma_quadratic=base.depth_sigma_quadratic * scale)


@dataclass(frozen=True)
class MarkerMeasurement:
    """One marker in one frame (camera frame, m).

    Attributes
    ----------
    id : int
    status : {"fused", "rgb_only"}
        ``rgb_only`` when there was no valid depth at the marker: ``position`` is then
        ArUco's, with its larger sigma.
    position : ndarray, shape (3,)
        Best estimate of the marker centre (fused when depth was there).
    position_rgb : ndarray, shape (3,)
        ArUco's centre alone.
    depth_z : float or None
        Robust average of depth around the centre (m).
    covariance : ndarray, shape (3, 3)
        Of ``position`` (m^2): small across the optical ray, large along it.
    rotation : ndarray, shape (3, 3)
        ``R_cam_marker``: marker x right, y up (ArUco's convention), z out of the marker.
    corners : ndarray, shape (4, 2)
        Detected corners (px), ArUco order (top-left, top-right, bottom-right, bottom-left).
    reprojection_error : float
        RMS reprojection error of the chosen pose (px).
    depth_pixels : int
        Valid depth readings averaged.
    """

    id: int
    status: str
    position: np.ndarray
    position_rgb: np.ndarray
    depth_z: float | None
    covariance: np.ndarray
    rotation: np.ndarray
    corners: np.ndarray
    reprojection_error: float
    depth_pixels: int = 0

    @property
    def sigma(self) -> np.ndarray:
        """Standard deviations (m) of ``position`` along camera x, y, z, shape (3,)."""
        return np.sqrt(np.diag(self.covariance))

    def to_dict(self) -> dict:
        return {"id": self.id, "position": [float(v) for v in self.position],
                "position_rgb": [float(v) for v in self.position_rgb],
                "depth_z": None if self.depth_z is None else float(self.depth_z),
                "sigma": [float(v) for v in self.sigma], "status": self.status,
                "reprojection_error_px": round(float(self.reprojection_error), 3)}


@dataclass
class MarkerFrame:
    """What one frame showed: measured markers by id, and markers left out with a reason."""

    markers: dict[int, MarkerMeasurement] = field(default_factory=dict)
    rejected: list[tuple[int, str]] = field(default_factory=list)


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """A predefined ArUco dictionary by its OpenCV name, e.g. ``DICT_4X4_50``."""
    if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise ParameterError(f"unknown ArUco dictionary {name!r} (e.g. DICT_4X4_50, "
                             f"DICT_6X6_250)")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


class MarkerDetector:
    """Detects ArUco markers and measures their centres in RGB-D frames.

    Parameters
    ----------
    dictionary : str or cv2.aruco.Dictionary
        Predefined dictionary name or a dictionary.
    size : float
        Side of the black square (m), for every marker unless ``sizes`` says otherwise.
    sizes : dict of int to float, optional
        Per-id sizes (m).
    noise : MarkerNoise
        sigma_RGB and sigma_d for the fusion; calibrate it (``calibration.sensor``).
    refine : {"edges", "subpix", "none", "contour", "apriltag"}
        Corner refinement. ``edges`` (:mod:`pointgrasp.markers.refine`) fits the black
        square's four edges with their own blur and levels, censoring clipped whites, and
        removes the threshold bias that makes ArUco's black squares look smaller; the
        others are OpenCV's.
    distortion : array_like, optional
        OpenCV distortion coefficients of the colour camera; by default each frame's
        intrinsics' (``camera.json``'s ``distortion``, none when absent).
    """

    REFINE = {"edges": cv2.aruco.CORNER_REFINE_NONE,
              "none": cv2.aruco.CORNER_REFINE_NONE, "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
              "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
              "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG}

    def __init__(self, dictionary: str | cv2.aruco.Dictionary = "DICT_4X4_50",
                 size: float = 0.04, sizes: dict[int, float] | None = None,
                 noise: MarkerNoise | None = None, refine: str = "edges",
                 distortion=None):
        if not (isinstance(size, int | float) and math.isfinite(size) and size > 0):
            raise ParameterError(f"marker size must be a positive length in metres, got {size}")
        for marker_id, marker_size in (sizes or {}).items():
            if not marker_size > 0:
                raise ParameterError(f"marker {marker_id}: size must be positive")
        if refine not in self.REFINE:
            raise ParameterError(f"refine must be one of {', '.join(self.REFINE)}")
        self.dictionary = (aruco_dictionary(dictionary) if isinstance(dictionary, str)
                           else dictionary)
        self.size, self.sizes = float(size), dict(sizes or {})
        self.noise = noise or MarkerNoise()
        self.distortion = None if distortion is None else np.asarray(distortion, float)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = self.REFINE[refine]
        # Bits read from 8x8 px per cell (OpenCV: 4) with a wider margin: a 40 mm marker seen
        # obliquely at 1.2 m (about 40 px across) was found but its bits misread.
        params.perspectiveRemovePixelPerCell = 8
        params.perspectiveRemoveIgnoredMarginPerCell = 0.2
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, params)
        self.refiner = EdgeRefiner(self.dictionary) if refine == "edges" else None

    def detect_corners(self, image: np.ndarray) -> tuple[list[int], list[np.ndarray]]:
        """ArUco ids and corners (4, 2) px in an RGB (H, W, 3) or grey (H, W) uint8 image."""
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        corners, ids, _ = self._detector.detectMarkers(grey)
        if ids is None:
            return [], []
        ids = [int(i) for i in ids.ravel()]
        corners = [c.reshape(4, 2).astype(np.float64) for c in corners]
        if self.refiner is not None:
            corners = [r.corners for r in self.refiner.refine_all(grey, ids, corners)]
        return ids, corners

    def measure(self, frame: RGBDFrame, expected_normal: np.ndarray | None = None,
                previous: dict[int, np.ndarray] | None = None) -> MarkerFrame:
        """Measure every marker in ``frame``.

        Parameters
        ----------
        frame : RGBDFrame
        expected_normal : ndarray, shape (3,), optional
            Unit vector (camera frame) the markers are expected to face, e.g. the table's
            normal for markers lying on it; decides IPPE's two-fold ambiguity first.
        previous : dict of int to ndarray (3, 3), optional
            Last rotations of tracked markers, the next tie-breaker after depth.

        Returns
        -------
        MarkerFrame
            Markers seen twice, or touching the image border, are rejected with a reason.
        """
        result = MarkerFrame()
        ids, corners = self.detect_corners(frame.color)
        k = frame.intrinsics
        for marker_id in sorted(set(ids)):
            found = [c for i, c in zip(ids, corners, strict=True) if i == marker_id]
            if len(found) > 1:
                result.rejected.append((marker_id, f"{len(found)} markers with id {marker_id} "
                                                   f"in view"))
                continue
            quad = found[0]
            limit = np.array([k.width, k.height]) - 1 - BORDER_MARGIN_PX
            if quad.min() < BORDER_MARGIN_PX or np.any(quad > limit):
                result.rejected.append((marker_id, "touches the image border"))
                continue
            prior = (previous or {}).get(marker_id)
            measurement = self._measure_one(frame, marker_id, quad, expected_normal, prior)
            if isinstance(measurement, str):
                result.rejected.append((marker_id, measurement))
            else:
                result.markers[marker_id] = measurement
        return result

    def _measure_one(self, frame: RGBDFrame, marker_id: int, quad: np.ndarray,
                     expected_normal, previous_rotation) -> MarkerMeasurement | str:
        k = frame.intrinsics
        size = self.sizes.get(marker_id, self.size)
        half = size / 2
        object_points = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0],
                                  [-half, -half, 0]], np.float64)
        count, rvecs, tvecs, errors = cv2.solvePnPGeneric(
            object_points, quad, k.K, self.distortion if self.distortion is not None else k.D,
            flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if count == 0:
            return "no pose"
        poses = [(cv2.Rodrigues(r)[0], t.ravel(), float(e))
                 for r, t, e in zip(rvecs, tvecs, np.ravel(errors), strict=True)]
        poses = [p for p in poses if p[1][2] > 0 and np.all(np.isfinite(p[1]))]
        if not poses:
            return "pose behind the camera"
        depth_z, depth_pixels, depth_normal = self._depth_near(frame, center_px(quad), quad)
        rotation, position_rgb, error = _choose_pose(poses, expected_normal, depth_normal,
                                                     previous_rotation)
        z_rgb = position_rgb[2]
        sigma_rgb = self.noise.sigma_rgb(z_rgb, k.fx, size)
        if depth_z is None:
            status, z, sigma_z = RGB_ONLY, z_rgb, sigma_rgb
        else:
            sigma_d = self.noise.sigma_depth(depth_z, depth_pixels)
            weight = sigma_rgb ** 2 / (sigma_rgb ** 2 + sigma_d ** 2)
            z = z_rgb + weight * (depth_z - z_rgb)                            # eq 1
            sigma_z = sigma_rgb * sigma_d / math.hypot(sigma_rgb, sigma_d)
            status = FUSED
        position = position_rgb * (z / z_rgb)                                 # eq 2
        covariance = _ray_covariance(position, sigma_z,
                                     self.noise.corner_sigma_px * z / k.fx / 2)
        return MarkerMeasurement(marker_id, status, position, position_rgb, depth_z, covariance,
                                 rotation, quad, error, depth_pixels)

    def _depth_near(self, frame: RGBDFrame, center_px: np.ndarray, quad: np.ndarray,
                    ) -> tuple[float | None, int, np.ndarray | None]:
        """Robust depth (m) around the centre, the pixel count, and the normal depth shows.

        The square spans a quarter of the marker's side either way, so it stays on the
        marker when depth is misregistered by a few pixels; holes are common at the
        marker's black-white edges.
        """
        side = np.mean(np.linalg.norm(quad - np.roll(quad, 1, axis=0), axis=1))
        half = max(2, int(round(side / 4)))
        u, v = int(round(center_px[0])), int(round(center_px[1]))
        k = frame.intrinsics
        u0, u1 = max(0, u - half), min(k.width, u + half + 1)
        v0, v1 = max(0, v - half), min(k.height, v + half + 1)
        window = frame.depth[v0:v1, u0:u1].astype(np.float64)
        valid = np.isfinite(window) & (window > 0)
        if valid.sum() < max(4, 0.25 * valid.size):
            return None, int(valid.sum()), None
        values = window[valid]
        median = float(np.median(values))
        spread = 3 * self.noise.sigma_depth_pixel(median) + 0.002
        close = np.abs(values - median) <= spread
        depth_z = float(np.mean(values[close]))
        vv, uu = np.nonzero(valid)
        zz = values
        rays = k.undistort(np.stack([uu + u0, vv + v0], 1).astype(float))  # lens undone
        points = np.column_stack([rays * zz[:, None], zz])
        normal = None
        if close.sum() >= 12:
            centered = points[close] - points[close].mean(axis=0)
            normal = np.linalg.svd(centered, full_matrices=False)[2][2]
            if normal[2] > 0:
                normal = -normal                       # toward the camera
        return depth_z, int(close.sum()), normal


def center_px(quad: np.ndarray) -> np.ndarray:
    """Marker centre in the image (px): where its diagonals cross (exact under perspective)."""
    p0, p1, p2, p3 = quad
    d1, d2 = p2 - p0, p3 - p1
    matrix = np.array([d1, -d2]).T
    if abs(np.linalg.det(matrix)) < 1e-9:
        return quad.mean(axis=0)
    t = np.linalg.solve(matrix, p1 - p0)[0]
    return p0 + t * d1


def _choose_pose(poses, expected_normal, depth_normal, previous_rotation):
    """Pick IPPE's solution: facing the expected normal, else the depth's, else the track's,
    else the lower reprojection error. Returns (R_cam_marker, t (3,), rms error px)."""
    if len(poses) == 1:
        return poses[0]
    for reference in (expected_normal, depth_normal):
        if reference is not None:
            return max(poses, key=lambda p: float(p[0][:, 2] @ reference))
    if previous_rotation is not None:
        return max(poses, key=lambda p: float(np.trace(previous_rotation.T @ p[0])))
    return min(poses, key=lambda p: p[2])


def _ray_covariance(position: np.ndarray, sigma_z: float, sigma_lateral: float) -> np.ndarray:
    """Covariance (3, 3) of a point known to ``sigma_z`` in depth and ``sigma_lateral`` across.

    The depth error moves the point along its optical ray (eq 2 scales all three
    coordinates), so the covariance is elongated along the ray.
    """
    ray = position / np.linalg.norm(position)
    sigma_along = sigma_z / ray[2]
    along = np.outer(ray, ray)
    return sigma_along ** 2 * along + sigma_lateral ** 2 * (np.eye(3) - along)
