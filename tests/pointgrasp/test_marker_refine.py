"""Pattern refinement of marker corners: synthetic renders with known truth, real photos."""

from __future__ import annotations

import statistics
import time

import cv2
import numpy as np
import pytest

from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.markers.refine import PatternRefiner
from tests.conftest import realdata

DICTIONARY = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
CORNERS = np.array([[60.3, 40.7], [131.2, 45.1], [126.6, 112.4], [55.8, 106.9]])


def render(corners, sigma=1.2, gamma=2.2, *, black=0.04, white=0.85, noise=1.0, seed=0,
           marker_id=7, shape=(160, 200)):
    """A marker with a white quiet zone seen through a homography, blurred (px), with the
    response ``255 * reflectance^(1/gamma)``; 8x8 samples per pixel."""
    cells, per, pad, ss = 8, 64, 4, 8
    bits = cv2.aruco.generateImageMarker(DICTIONARY, marker_id, cells).astype(np.float32) / 255
    template = np.kron(np.pad(bits, pad, constant_values=1.0), np.ones((per, per), np.float32))
    canonical = np.float32([[0, 0], [cells, 0], [cells, cells], [0, cells]])
    H = cv2.getPerspectiveTransform(canonical, np.float32(corners))
    from_template = np.array([[1 / per, 0, 0.5 / per - pad], [0, 1 / per, 0.5 / per - pad],
                              [0, 0, 1]])
    to_super = np.array([[ss, 0, 0.5 * ss - 0.5], [0, ss, 0.5 * ss - 0.5], [0, 0, 1]])
    h, w = shape
    sharp = cv2.warpPerspective(template, to_super @ H @ from_template, (w * ss, h * ss),
                                flags=cv2.INTER_LINEAR, borderValue=0.5)
    linear = cv2.resize(cv2.GaussianBlur(sharp, (0, 0), sigma * ss), (w, h),
                        interpolation=cv2.INTER_AREA)
    image = 255 * (black + (white - black) * linear) ** (1 / gamma)
    image += np.random.default_rng(seed).normal(0, noise, image.shape)
    return np.clip(np.round(image), 0, 255).astype(np.uint8)


def plain_corners(image):
    corners, ids, _ = cv2.aruco.ArucoDetector(
        DICTIONARY, cv2.aruco.DetectorParameters()).detectMarkers(image)
    assert ids is not None and len(ids) == 1
    return int(ids.ravel()[0]), corners[0].reshape(4, 2).astype(np.float64)


@pytest.mark.parametrize(("gamma", "sigma", "corners"), [
    (2.2, 1.2, CORNERS), (2.2, 1.6, CORNERS), (1.0, 1.0, CORNERS),
    (2.2, 1.0, CORNERS * 0.6 + [20, 10]),                         # about 40 px across
    (1.5, 1.3, np.array([[60.3, 40.7], [95.2, 50.1], [90.6, 82.4], [52.8, 70.9]]))])
def test_refined_corners_are_exact_on_synthetic_renders(gamma, sigma, corners):
    image = render(corners, sigma=sigma, gamma=gamma)
    marker_id, start = plain_corners(image)
    result = PatternRefiner(DICTIONARY).refine(image, marker_id, start)
    assert result.accepted, result.reason
    assert np.abs(result.corners - corners).max() < 0.1
    assert abs(result.gamma - gamma) < 0.15 and abs(result.sigma_px - sigma) < 0.15
    if gamma > 2:
        assert np.abs(start - corners).max() > 0.7       # the bias the refinement removes


def test_implausible_fits_keep_the_detector_corners():
    image = render(CORNERS)
    marker_id, start = plain_corners(image)
    refiner = PatternRefiner(DICTIONARY)
    wrong = refiner.refine(image, (marker_id + 1) % 250, start)    # another id's pattern
    assert not wrong.accepted and np.array_equal(wrong.corners, start)
    far = start + [6.0, 0.0]                                       # a bad start
    assert np.array_equal(refiner.refine(image, marker_id, far).corners, far)
    assert refiner.stats["kept"] == 2 and refiner.stats["refined"] == 0


def test_detector_uses_pattern_refinement_when_asked():
    image = render(CORNERS)
    detector = MarkerDetector("DICT_6X6_250", 0.02, refine="pattern")
    ids, corners = detector.detect_corners(image)
    assert ids == [7] and np.abs(corners[0] - CORNERS).max() < 0.1
    assert detector.refiner.stats == {"refined": 1, "kept": 0}
    assert MarkerDetector("DICT_6X6_250", 0.02).refiner is None       # subpix by default


def test_refinement_cost_against_the_detector():
    """Same run, as a ratio: pattern refinement costs a few times the detection."""
    image = cv2.cvtColor(render(CORNERS * 0.5 + [100, 100], shape=(480, 640)),
                         cv2.COLOR_GRAY2RGB)
    ours, plain = MarkerDetector("DICT_6X6_250", 0.02), \
        MarkerDetector("DICT_6X6_250", 0.02, refine="subpix")
    times = {"ours": [], "plain": []}
    for _ in range(5):
        for name, detector in (("ours", ours), ("plain", plain)):
            start = time.perf_counter()
            detector.detect_corners(image)
            times[name].append(time.perf_counter() - start)
    ratio = statistics.median(times["ours"]) / statistics.median(times["plain"])
    assert ratio < 40, ratio            # a regression bound, not a budget


# --- real photos -------------------------------------------------------------------------------
def test_single_marker_position_against_the_board_pose():
    from pointgrasp.apps.marker_accuracy import CHARUCO, charuco_errors

    folder = realdata("charuco-eye-to-hand")
    detector = MarkerDetector(CHARUCO["dictionary"], CHARUCO["marker"], refine="pattern")
    result = charuco_errors(folder, {"pattern": detector})
    medians = {n: statistics.median(e) for n, e in result["common"].items()}
    # Measured 0.61x (11.9 mm against 19.5 mm, 164 markers); today's subpix: 0.96x.
    assert medians["pattern"] < 0.75 * medians["opencv"], medians
    assert len(result["errors"]["pattern"]) >= 0.95 * len(result["errors"]["opencv"])


def test_corners_stay_near_the_gold_corners():
    from pointgrasp.apps.marker_accuracy import gold_corner_errors

    result = gold_corner_errors(realdata("aruco-photos"),
                                MarkerDetector("DICT_6X6_250", 0.02, refine="pattern"))
    for image, figures in result.items():
        assert figures["found"] == figures["markers"], image
        # Gold corners are OpenCV's own integer corners, with its inward bias: the
        # refinement moves them outward by about a pixel, never far.
        assert statistics.median(figures["errors"]) < 1.5 and max(figures["errors"]) < 3.0
