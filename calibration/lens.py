"""Lens calibration: intrinsics and distortion from views of a ChArUco board or a chessboard.

Pure functions on images (numpy arrays) and OpenCV:

- :func:`parse_grid` reads a board's ``COLSxROWS`` (squares), :class:`BoardSpec` holds
  the board (squares, sizes in metres, the ArUco dictionary of a ChArUco board).
- :func:`detect_views` finds the board's inner corners in each image
  (``cv2.aruco.CharucoDetector``; ``cv2.findChessboardCornersSB`` for a chessboard).
- :func:`calibrate_lens` fits the pinhole model and OpenCV's five distortion
  coefficients ``k1 k2 p1 p2 k3`` (``cv2.calibrateCameraExtended``), drops views whose
  re-projection error stands out (robustly: beyond the median plus 3 scaled MADs,
  one at a time, refitting after each) and warns when the views do not cover the image
  or do not tilt enough to determine the focal length.

Imports nothing of ``pointgrasp`` or ``drivers``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from calibration.scara import CalibrationError

MIN_CORNERS = 6              # per view: fewer barely fix a pose, let alone the lens
MIN_VIEWS = 4                # views kept: Zhang's method needs 3; one more to check them
MAX_GRID_SIDE = 100          # squares per side of a board
OUTLIER_SIGMAS = 3.0         # a view is outlying beyond median + 3 scaled MADs ...
OUTLIER_FLOOR_PX = 0.25      # ... and at least this much above the median (px)
MAD_TO_SIGMA = 1.4826        # MAD of a normal distribution times this is its sigma
COVERAGE_GRID = 4            # the image is cut into 4 x 4 cells for the coverage check
MIN_COVERAGE = 0.75          # fraction of the cells that some corner must reach
MIN_TILT_SPREAD_DEG = 20.0   # largest angle between two views' board normals
MAX_RELATIVE_STD = 0.01      # fx or fy uncertain beyond 1 % of itself
STD_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
_GRID = re.compile(r"\s*([0-9]{1,6})\s*[xX]\s*([0-9]{1,6})\s*")


class LensCalibrationError(CalibrationError):
    """The images cannot give a lens calibration; the message says what to change."""


class BoardSpecError(LensCalibrationError):
    """A board's description is malformed (its grid, sizes or dictionary)."""


class TooFewViewsError(LensCalibrationError):
    """Too few images show enough of the board to calibrate."""


def parse_grid(text: str) -> tuple[int, int]:
    """A board's squares ``COLSxROWS`` (e.g. ``"5x7"``) as ``(cols, rows)``.

    Raises
    ------
    BoardSpecError
        Unless the text is two whole numbers from 2 to 100 joined by ``x``.
    """
    match = _GRID.fullmatch(text)
    if match is None:
        raise BoardSpecError(f"expected COLSxROWS such as 5x7 (squares), got {text!r}")
    cols, rows = int(match[1]), int(match[2])
    if not (2 <= cols <= MAX_GRID_SIDE and 2 <= rows <= MAX_GRID_SIDE):
        raise BoardSpecError(f"a board has 2 to {MAX_GRID_SIDE} squares per side, got "
                             f"{cols}x{rows}")
    return cols, rows


def aruco_dictionary(name: str):
    """OpenCV's predefined ArUco dictionary ``name`` (e.g. ``"DICT_6X6_250"``)."""
    value = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(value, int):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and n == n.upper())
        raise BoardSpecError(f"unknown ArUco dictionary {name!r} (one of {', '.join(known)})")
    return cv2.aruco.getPredefinedDictionary(value)


@dataclass(frozen=True)
class BoardSpec:
    """A calibration board.

    Parameters
    ----------
    cols, rows : int
        Squares across and down (the inner corners are one fewer each way).
    square : float
        Side of a square (m).
    marker : float, optional
        Side of a ChArUco board's ArUco markers (m); None for a chessboard.
    dictionary : str, optional
        A ChArUco board's OpenCV dictionary name; None for a chessboard.
    """

    cols: int
    rows: int
    square: float
    marker: float | None = None
    dictionary: str | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.square) and self.square > 0):
            raise BoardSpecError(f"the square side must be positive, got {self.square}")
        if (self.marker is None) != (self.dictionary is None):
            raise BoardSpecError("a ChArUco board needs both a marker size and a dictionary")
        if self.is_charuco:
            if not (math.isfinite(self.marker) and 0 < self.marker < self.square):
                raise BoardSpecError(f"the marker side must be positive and smaller than the "
                                     f"square ({self.square} m), got {self.marker}")
            aruco_dictionary(self.dictionary)

    @property
    def is_charuco(self) -> bool:
        return self.dictionary is not None

    @property
    def inner_corners(self) -> int:
        return (self.cols - 1) * (self.rows - 1)

    def charuco_board(self, legacy: bool = False):
        """The ``cv2.aruco.CharucoBoard``; ``legacy`` for boards made by OpenCV < 4.6."""
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker,
                                       aruco_dictionary(self.dictionary))
        board.setLegacyPattern(legacy)
        return board

    def describe(self) -> str:
        """One line: the parameters a printed board is made from."""
        text = f"{self.cols}x{self.rows} squares of {1000 * self.square:g} mm"
        if self.is_charuco:
            text = f"ChArUco {text}, markers {1000 * self.marker:g} mm, {self.dictionary}"
        return text


@dataclass(frozen=True)
class View:
    """One image's detected board corners.

    ``object_points`` (N, 3) are in the board frame (m, z = 0), ``image_points`` (N, 2)
    their pixels (origin at the centre of the top-left pixel).
    """

    name: str
    object_points: np.ndarray
    image_points: np.ndarray


@dataclass(frozen=True)
class Detection:
    """What :func:`detect_views` found: the views, the images without enough of the
    board (``(name, reason)``), the image size ``(width, height)`` in px and whether the
    ChArUco board is of OpenCV's legacy pattern."""

    views: tuple[View, ...]
    skipped: tuple[tuple[str, str], ...]
    image_size: tuple[int, int]
    legacy: bool = False


def detect_views(images: Sequence[tuple[str, np.ndarray]], spec: BoardSpec,
                 min_corners: int = MIN_CORNERS) -> Detection:
    """The board's inner corners in each image (grey or BGR, all of one size).

    A ChArUco board with an even number of rows is tried in both OpenCV's current and
    legacy (before 4.6) patterns, which differ silently; the one that finds more corners
    in the set is kept. An image with fewer than ``min_corners`` corners, or corners on
    one line, is skipped with its reason.

    Raises
    ------
    LensCalibrationError
        When there are no images or they differ in size.
    """
    if not images:
        raise LensCalibrationError("no images")
    grey = [(name, _grey(image)) for name, image in images]
    height, width = grey[0][1].shape
    for name, image in grey:
        if image.shape != (height, width):
            raise LensCalibrationError(f"{name}: {image.shape[1]}x{image.shape[0]} px, the "
                                       f"others are {width}x{height}")
    if not spec.is_charuco:
        found = [_chessboard_corners(image, spec) for _, image in grey]
        legacy = False
    else:
        found, legacy = _charuco_set(grey, spec)
    views, skipped = [], []
    for (name, _), points in zip(grey, found, strict=True):
        reason = _unusable(points, min_corners)
        if reason is None:
            views.append(View(name, points[0], points[1]))
        else:
            skipped.append((name, reason))
    return Detection(tuple(views), tuple(skipped), (width, height), legacy)


def _grey(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY if image.shape[2] == 3
                             else cv2.COLOR_BGRA2GRAY)
    if image.dtype != np.uint8:
        raise LensCalibrationError(f"images must be 8-bit, got {image.dtype}")
    return image


def _unusable(points, min_corners: int) -> str | None:
    """Why the detected ``(object, image)`` points cannot be a view, or None."""
    if points is None or len(points[0]) == 0:
        return "no board found"
    if len(points[0]) < min_corners:
        return f"{len(points[0])} corners, at least {min_corners} needed"
    spread = np.linalg.svd(points[0][:, :2] - points[0][:, :2].mean(axis=0),
                           compute_uv=False)
    if spread[1] < 1e-6 * max(spread[0], 1e-12):
        return "the corners lie on one line"
    return None


def _charuco_set(grey: Sequence[tuple[str, np.ndarray]], spec: BoardSpec):
    """Each image's ``(object, image)`` points and whether the legacy pattern won."""
    patterns = (False, True) if spec.rows % 2 == 0 else (False,)
    detectors = [cv2.aruco.CharucoDetector(spec.charuco_board(legacy)) for legacy in patterns]
    results = {legacy: [] for legacy in patterns}
    for _, image in grey:
        corners, ids, marker_corners, marker_ids = detectors[0].detectBoard(image)
        results[False].append(_charuco_points(detectors[0], corners, ids))
        if len(patterns) == 2:
            # The markers are the same in both patterns: only the corners are redone.
            corners, ids, _, _ = detectors[1].detectBoard(
                image, markerCorners=marker_corners, markerIds=marker_ids)
            results[True].append(_charuco_points(detectors[1], corners, ids))
    totals = {legacy: sum(len(p[0]) for p in found if p is not None)
              for legacy, found in results.items()}
    legacy = max(patterns, key=lambda p: (totals[p], not p))
    return results[legacy], legacy


def _charuco_points(detector, corners, ids):
    if ids is None or len(ids) == 0:
        return None
    obj, img = detector.getBoard().matchImagePoints(corners, ids)
    return obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)


def _chessboard_corners(image: np.ndarray, spec: BoardSpec):
    pattern = (spec.cols - 1, spec.rows - 1)
    flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    found, corners = cv2.findChessboardCornersSB(image, pattern, flags=flags)
    if not found:
        return None
    u, v = np.meshgrid(np.arange(pattern[0]), np.arange(pattern[1]))
    obj = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1) * spec.square
    return obj.astype(np.float64), corners.reshape(-1, 2).astype(np.float64)


@dataclass(frozen=True)
class ViewReport:
    """One view's part in a calibration: its corners, its RMS re-projection error (px),
    its board's tilt from the image plane (degrees), and why it was dropped (None when
    used)."""

    name: str
    corners: int
    rms_px: float
    tilt_deg: float
    rejected: str | None = None

    def to_dict(self) -> dict:
        return {"image": self.name, "corners": self.corners, "rms_px": self.rms_px,
                "tilt_deg": self.tilt_deg, "used": self.rejected is None,
                "reason": self.rejected}


@dataclass(frozen=True)
class LensCalibration:
    """A calibrated camera.

    ``fx fy cx cy`` (px), ``width height`` (px), ``distortion`` OpenCV's
    ``(k1, k2, p1, p2, k3)``, ``rms_px`` the RMS re-projection error over the views used,
    ``std`` the standard deviations of ``fx fy cx cy k1 k2 p1 p2 k3``, ``views`` a
    report per view (used and dropped), ``coverage`` the fraction of a 4 x 4 grid over
    the image that the used views' corners reach, ``tilt_spread_deg`` the largest angle
    between two used views' board normals, and ``warnings`` what makes it doubtful.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    distortion: tuple[float, ...]
    rms_px: float
    std: dict[str, float]
    views: tuple[ViewReport, ...]
    coverage: float
    tilt_spread_deg: float
    warnings: tuple[str, ...] = field(default=())

    @property
    def views_used(self) -> int:
        return sum(v.rejected is None for v in self.views)

    @property
    def views_rejected(self) -> int:
        return sum(v.rejected is not None for v in self.views)

    @property
    def K(self) -> np.ndarray:
        """The 3 x 3 camera matrix (px)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict:
        """The figures as JSON types (the ``calibrate-camera --json`` document)."""
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height,
                "distortion": list(self.distortion), "rms_px": self.rms_px,
                "views_used": self.views_used, "views_rejected": self.views_rejected,
                "std": dict(self.std), "coverage": self.coverage,
                "tilt_spread_deg": self.tilt_spread_deg, "warnings": list(self.warnings),
                "views": [v.to_dict() for v in self.views]}


@dataclass(frozen=True)
class _Fit:
    rms: float
    K: np.ndarray
    D: np.ndarray
    rvecs: tuple
    std: np.ndarray
    per_view: np.ndarray


def _fit(views: Sequence[View], image_size: tuple[int, int]) -> _Fit:
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, K, D, rvecs, _, std, _, per_view = cv2.calibrateCameraExtended(
        [v.object_points.astype(np.float32) for v in views],
        [v.image_points.astype(np.float32) for v in views],
        image_size, None, None, criteria=criteria)
    return _Fit(float(rms), K, D.ravel()[:5], tuple(rvecs), std.ravel(), per_view.ravel())


def outlying(errors: np.ndarray, sigmas: float = OUTLIER_SIGMAS,
             floor_px: float = OUTLIER_FLOOR_PX) -> float:
    """The error (px) beyond which a view stands out: the median plus ``sigmas`` scaled
    median absolute deviations, and at least ``floor_px`` above the median (so that
    equally good views are never dropped for tiny differences)."""
    median = float(np.median(errors))
    mad = float(np.median(np.abs(errors - median)))
    return median + max(sigmas * MAD_TO_SIGMA * mad, floor_px)


def calibrate_lens(views: Sequence[View], image_size: tuple[int, int], *,
                   min_views: int = MIN_VIEWS, sigmas: float = OUTLIER_SIGMAS,
                   floor_px: float = OUTLIER_FLOOR_PX) -> LensCalibration:
    """Calibrate the lens from the views, dropping outlying ones.

    Parameters
    ----------
    views : sequence of View
        Detected boards, at least ``min_views``.
    image_size : (int, int)
        ``(width, height)`` of the images (px).
    min_views : int
        Fewest views to calibrate from; views are never dropped below it.
    sigmas, floor_px : float
        The outlier rule (:func:`outlying`), applied to the worst view, one at a time,
        refitting after each drop.

    Raises
    ------
    TooFewViewsError
        With fewer than ``min_views`` views.
    """
    if len(views) < min_views:
        raise TooFewViewsError(f"{len(views)} view{'s' * (len(views) != 1)} with the board "
                               f"found, at least {min_views} needed: add images showing "
                               f"at least {MIN_CORNERS} of its corners")
    used, dropped = list(views), []
    fit = _fit(used, image_size)
    while len(used) > min_views:
        worst = int(np.argmax(fit.per_view))
        limit = outlying(fit.per_view, sigmas, floor_px)
        if fit.per_view[worst] <= limit:
            break
        view = used.pop(worst)
        dropped.append(ViewReport(view.name, len(view.object_points),
                                  float(fit.per_view[worst]), _tilt_deg(fit.rvecs[worst]),
                                  f"outlying error {fit.per_view[worst]:.2f} px > "
                                  f"{limit:.2f} px"))
        fit = _fit(used, image_size)
    reports = [ViewReport(v.name, len(v.object_points), float(e), _tilt_deg(r))
               for v, e, r in zip(used, fit.per_view, fit.rvecs, strict=True)]
    return _result(fit, image_size, used, reports + dropped)


def _result(fit: _Fit, image_size, used: Sequence[View],
            reports: list[ViewReport]) -> LensCalibration:
    width, height = image_size
    fx, fy, cx, cy = float(fit.K[0, 0]), float(fit.K[1, 1]), float(fit.K[0, 2]), \
        float(fit.K[1, 2])
    std = {name: float(s) for name, s in zip(STD_NAMES, fit.std, strict=False)}
    cover = coverage(np.concatenate([v.image_points for v in used]), image_size)
    spread = tilt_spread_deg(fit.rvecs)
    warnings = []
    if cover < MIN_COVERAGE:
        warnings.append(f"the views cover {100 * cover:.0f} % of the image ({COVERAGE_GRID}x"
                        f"{COVERAGE_GRID} cells), less than {100 * MIN_COVERAGE:.0f} %: "
                        "the distortion is uncertain; add views with the board near the "
                        "edges and corners")
    if spread < MIN_TILT_SPREAD_DEG:
        warnings.append(f"the boards tilt at most {spread:.0f} degrees from one another, "
                        f"less than {MIN_TILT_SPREAD_DEG:.0f}: the focal length is "
                        "uncertain; add views with the board tilted (about 30-45 degrees)")
    for name, value in (("fx", fx), ("fy", fy)):
        if std[name] > MAX_RELATIVE_STD * value:
            warnings.append(f"{name} is uncertain: +-{std[name]:.1f} px, over "
                            f"{100 * MAX_RELATIVE_STD:.0f} % of it")
    return LensCalibration(fx, fy, cx, cy, int(width), int(height),
                           tuple(float(d) for d in fit.D), fit.rms, std, tuple(reports),
                           cover, spread, tuple(warnings))


def coverage(points: np.ndarray, image_size: tuple[int, int],
             grid: int = COVERAGE_GRID) -> float:
    """Fraction of the ``grid`` x ``grid`` cells of the image that hold a point (N, 2) px."""
    width, height = image_size
    col = np.clip((points[:, 0] + 0.5) * grid // width, 0, grid - 1).astype(int)
    row = np.clip((points[:, 1] + 0.5) * grid // height, 0, grid - 1).astype(int)
    return len(set(zip(col.tolist(), row.tolist(), strict=True))) / grid ** 2


def _normal(rvec) -> np.ndarray:
    """The board's normal (its z axis) in the camera frame."""
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0][:, 2]


def _tilt_deg(rvec) -> float:
    """Angle between the board and the image plane (degrees)."""
    return float(np.degrees(np.arccos(min(1.0, abs(_normal(rvec)[2])))))


def tilt_spread_deg(rvecs: Iterable) -> float:
    """The largest angle between two boards' normals (degrees), from their rotations."""
    normals = np.array([_normal(r) for r in rvecs])
    cosines = np.clip(np.abs(normals @ normals.T), 0.0, 1.0)
    return float(np.degrees(np.arccos(cosines.min())))


def render_board(spec: BoardSpec, square_px: int) -> np.ndarray:
    """The ChArUco board as a grey image (uint8), ``square_px`` pixels per square, no
    margin (OpenCV's current pattern)."""
    if not spec.is_charuco:
        raise BoardSpecError("only a ChArUco board can be rendered")
    size = (spec.cols * square_px, spec.rows * square_px)
    return spec.charuco_board().generateImage(size, marginSize=0, borderBits=1)
