"""Single-marker accuracy on real photos: pointgrasp's marker detector against plain OpenCV.

Two sets of ``../shared/realdata`` (read their README files):

* ``charuco-eye-to-hand/`` (1600x1200, board 5x7, square 0.036195 m, marker 0.018256 m,
  DICT_6X6_250, intrinsics in ``cal_data.yaml``, no distortion): the truth for every
  marker is its centre on the board, put in the camera frame by the board pose that
  ``CharucoDetector`` and ``solvePnP`` find from all the board's chessboard corners.
  Saddle corners carry no threshold or blur bias and 12-24 of them span the board, so
  this pose is several times better than one marker's (see :func:`truth_quality`).
* ``aruco-photos/``: OpenCV's gold corners (integers, 1 px tolerance).

Plain OpenCV is what a user would write: ``ArucoDetector`` with default
``DetectorParameters`` and ``solvePnP(..., SOLVEPNP_IPPE_SQUARE)`` on its raw corners.
Run ``python -m pointgrasp.apps.marker_accuracy [REALDATA]`` for the figures as JSON.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from drivers.frames import Intrinsics, RGBDFrame
from pointgrasp.markers.detection import MarkerDetector

CHARUCO = {"squares": (5, 7), "square": 0.036195, "marker": 0.018256,
           "dictionary": "DICT_6X6_250"}
CHARUCO_K = np.array([[1352.02747, 0, 789.67065], [0, 1356.14287, 627.2995], [0, 0, 1]])


def plain_opencv(grey: np.ndarray, dictionary: str, size: float, K: np.ndarray,
                 ) -> dict[int, np.ndarray]:
    """Marker centres (m, camera frame) by default ``ArucoDetector`` + IPPE_SQUARE."""
    detector = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)),
        cv2.aruco.DetectorParameters())
    corners, ids, _ = detector.detectMarkers(grey)
    half = size / 2
    square = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    found = {}
    for marker_id, quad in zip([] if ids is None else ids.ravel(), corners, strict=True):
        ok, _, tvec = cv2.solvePnP(square, quad.reshape(4, 2).astype(np.float64), K, None,
                                   flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if ok:
            found[int(marker_id)] = tvec.ravel()
    return found


def _frame(color: np.ndarray, K: np.ndarray, frame_id: str = "") -> RGBDFrame:
    """A colour frame with no depth (every marker comes out ``rgb_only``)."""
    h, w = color.shape[:2]
    k = Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h)
    return RGBDFrame(color, np.zeros((h, w), np.float32), k, id=frame_id)


def charuco_truth(grey: np.ndarray, K: np.ndarray) -> tuple[dict[int, np.ndarray], dict]:
    """True marker centres (m, camera frame) from the ChArUco board pose, and its fit.

    Returns
    -------
    centres : dict of int to ndarray (3,)
    fit : dict
        ``corners`` used and their ``rms_px`` reprojection error; empty centres when
        fewer than 8 corners were found.
    """
    board = cv2.aruco.CharucoBoard(CHARUCO["squares"], CHARUCO["square"], CHARUCO["marker"],
                                   cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250))
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(grey)
    if ids is None or len(ids) < 8:
        return {}, {"corners": 0 if ids is None else len(ids)}
    object_points, image_points = board.matchImagePoints(corners, ids)
    _, rvec, tvec = cv2.solvePnP(object_points, image_points, K, None)
    projected = cv2.projectPoints(object_points, rvec, tvec, K, None)[0].reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum((projected - image_points.reshape(-1, 2)) ** 2, 1))))
    R = cv2.Rodrigues(rvec)[0]
    centres = {int(i): R @ np.asarray(p).reshape(4, 3).mean(axis=0) + tvec.ravel()
               for i, p in zip(board.getIds().ravel(), board.getObjPoints(), strict=True)}
    return centres, {"corners": len(ids), "rms_px": rms}


def charuco_errors(folder: Path, detectors: dict[str, MarkerDetector]) -> dict:
    """Position errors (m) per method on every marker of every image that has a truth.

    ``detectors`` are pointgrasp's (by name); ``opencv`` is added. Each method's errors
    cover the markers it found; ``common`` lists the errors on markers all methods found.
    """
    size = CHARUCO["marker"]
    errors = {name: [] for name in ("opencv", *detectors)}
    common = {name: [] for name in errors}
    fits = []
    for path in sorted((folder / "images").glob("*.png"), key=lambda p: int(p.stem)):
        color = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
        grey = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
        truth, fit = charuco_truth(grey, CHARUCO_K)
        fits.append(fit)
        if not truth:
            continue
        found = {"opencv": plain_opencv(grey, CHARUCO["dictionary"], size, CHARUCO_K)}
        for name, detector in detectors.items():
            measured = detector.measure(_frame(color, CHARUCO_K, path.stem)).markers
            found[name] = {i: m.position_rgb for i, m in measured.items()}
        for name, positions in found.items():
            errors[name] += [float(np.linalg.norm(p - truth[i]))
                             for i, p in positions.items() if i in truth]
        for i in set.intersection(*(set(f) for f in found.values())) & set(truth):
            for name, positions in found.items():
                common[name].append(float(np.linalg.norm(positions[i] - truth[i])))
    return {"errors": errors, "common": common, "truth": fits}


def gold_corner_errors(folder: Path, detector: MarkerDetector) -> dict:
    """Per-coordinate corner errors (px) against ``gold_corners.json``, per image."""
    gold = json.loads((folder / "gold_corners.json").read_text())["images"]
    result = {}
    for image, entry in gold.items():
        if entry.get("dictionary") != "DICT_6X6_250":
            continue                  # gboriginal uses a custom dictionary
        color = cv2.cvtColor(cv2.imread(str(folder / image)), cv2.COLOR_BGR2RGB)
        ids, corners = detector.detect_corners(color)
        found = dict(zip(ids, corners, strict=True))
        result[image] = {"markers": len(entry["corners"]),
                         "found": sum(int(i) in found for i in entry["corners"]),
                         "errors": [float(e) for i, c in entry["corners"].items()
                                    if int(i) in found
                                    for e in np.abs(found[int(i)] - np.array(c)).ravel()]}
    return result


def time_per_frame(detector: MarkerDetector, colors: list[np.ndarray], K: np.ndarray,
                   repeat: int = 3) -> float:
    """Median time (ms) of ``measure`` per frame over ``colors``."""
    times = []
    for color in colors:
        frame = _frame(color, K)
        for _ in range(repeat):
            start = time.perf_counter()
            detector.measure(frame)
            times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def report(realdata: Path) -> dict:
    """Every figure of the module docstring, as one JSON-ready dict."""
    detectors = {"edges": MarkerDetector("DICT_6X6_250", CHARUCO["marker"]),
                 "subpix": MarkerDetector("DICT_6X6_250", CHARUCO["marker"], refine="subpix")}
    result = charuco_errors(realdata / "charuco-eye-to-hand", detectors)
    medians = {name: statistics.median(e) for name, e in result["common"].items()}
    summary = {"median_error_mm": {n: 1e3 * m for n, m in medians.items()},
               "ratio_to_opencv": {n: m / medians["opencv"] for n, m in medians.items()},
               "found": {n: len(e) for n, e in result["errors"].items()},
               "truth_rms_px": [f.get("rms_px") for f in result["truth"]]}
    gold = gold_corner_errors(realdata / "aruco-photos", detectors["edges"])
    summary["gold_corner_error_px"] = {
        image: {"median": statistics.median(g["errors"]), "max": max(g["errors"]),
                "found": f"{g['found']}/{g['markers']}"} for image, g in gold.items()}
    colors = [cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB)
              for p in sorted((realdata / "charuco-eye-to-hand" / "images").glob("*.png"))]
    small = [cv2.resize(c, (640, 480), interpolation=cv2.INTER_AREA) for c in colors]
    summary["ms_per_frame"] = {
        f"{name}@{w}": time_per_frame(detectors[name], images, CHARUCO_K * scale)
        for name in detectors for w, images, scale in
        ((640, small, np.diag([0.4, 0.4, 1])), (1600, colors, np.eye(3)))}
    return summary


if __name__ == "__main__":
    root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parents[3] \
        / "shared" / "realdata"
    print(json.dumps(report(root), indent=1))
