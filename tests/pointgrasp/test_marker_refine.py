"""Edge refinement of marker corners: synthetic renders with known truth, real photos."""

from __future__ import annotations

import statistics

import cv2
import numpy as np
import pytest

from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.markers.refine import EdgeRefiner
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


# Blur over a fifth of a cell brings the white bits into the band's inner end (see the
# module docstring): the tolerance grows with sigma / cell.
@pytest.mark.parametrize(("sigma", "corners", "tolerance"), [
    (1.2, CORNERS, 0.1), (1.8, CORNERS, 0.2), (0.7, CORNERS, 0.05),
    (1.0, CORNERS * 0.6 + [20, 10], 0.15),                        # about 40 px across
    (1.3, np.array([[60.3, 40.7], [95.2, 50.1], [90.6, 82.4], [52.8, 70.9]]), 0.25)])
def test_refined_corners_are_exact_on_synthetic_renders(sigma, corners, tolerance):
    image = render(corners, sigma=sigma, gamma=1.0)
    marker_id, start = plain_corners(image)
    result = EdgeRefiner(DICTIONARY).refine(image, marker_id, start)
    assert result.accepted, result.reason
    assert np.abs(result.corners - corners).max() < tolerance
    assert np.all(np.abs(result.sigma_px - sigma) < 0.3)      # plus the pixel's own width
    # the bias the fit removes: ArUco's contour corners sit 0.6-1 px inside
    assert np.abs(result.corners - corners).max() < 0.4 * np.abs(start - corners).max()


def test_clipped_whites_are_censored_not_fitted():
    """White at 1.3x the clip level: ArUco's corners move a pixel inward, the fit's not."""
    corners = CORNERS
    image = render(corners, sigma=0.9, gamma=1.0, black=0.05, white=1.3)
    assert (image == 255).mean() > 0.3
    marker_id, start = plain_corners(image)
    result = EdgeRefiner(DICTIONARY).refine(image, marker_id, start)
    assert result.accepted, result.reason
    assert np.abs(start - corners).max() > 0.7
    assert np.abs(result.corners - corners).max() < 0.15


def test_a_gamma_encoded_image_is_still_far_better_than_the_contour():
    """A 2.2 gamma is not modelled (the measured camera is linear); it costs half a pixel."""
    image = render(CORNERS, sigma=1.2, gamma=2.2)
    marker_id, start = plain_corners(image)
    result = EdgeRefiner(DICTIONARY).refine(image, marker_id, start)
    assert np.abs(result.corners - CORNERS).max() < 0.5 * np.abs(start - CORNERS).max()


def test_implausible_fits_keep_the_detector_corners():
    image = render(CORNERS, gamma=1.0)
    marker_id, start = plain_corners(image)
    refiner = EdgeRefiner(DICTIONARY)
    far = start + [9.0, 0.0]                                  # a start two cells off
    kept = refiner.refine(image, marker_id, far)
    assert not kept.accepted and np.array_equal(kept.corners, far)
    blank = np.full_like(image, 128)                          # nothing there: no contrast
    flat = refiner.refine(blank, marker_id, start)
    assert not flat.accepted and np.array_equal(flat.corners, start)
    assert refiner.stats == {"refined": 0, "kept": 2}


def test_a_marker_that_diverges_does_not_spoil_the_others():
    image = render(CORNERS, gamma=1.0)
    marker_id, start = plain_corners(image)
    nowhere = np.full((4, 2), np.nan)
    results = EdgeRefiner(DICTIONARY).refine_all(image, [marker_id, 3], [start, nowhere])
    assert results[0].accepted and np.abs(results[0].corners - CORNERS).max() < 0.1
    assert not results[1].accepted and results[1].reason == "fit diverged"


def test_markers_near_the_image_border_are_fitted_on_what_is_inside():
    image = render(CORNERS - [52.0, 0.0], gamma=1.0)         # the quiet zone cut on the left
    marker_id, start = plain_corners(image)
    result = EdgeRefiner(DICTIONARY).refine(image, marker_id, start)
    assert result.accepted, result.reason
    assert np.abs(result.corners - (CORNERS - [52.0, 0.0])).max() < 0.15


def test_every_marker_of_a_frame_is_refined_in_one_batch():
    left = render(CORNERS, gamma=1.0, marker_id=7, shape=(160, 400))
    right = render(CORNERS + [200, 0], gamma=1.0, marker_id=11, shape=(160, 400), seed=1)
    image = np.where(np.arange(400) < 200, left, right).astype(np.uint8)
    found = cv2.aruco.ArucoDetector(DICTIONARY, cv2.aruco.DetectorParameters()).detectMarkers(
        image)
    ids = [int(i) for i in found[1].ravel()]
    results = EdgeRefiner(DICTIONARY).refine_all(image, ids, [c.reshape(4, 2) for c in found[0]])
    truth = {7: CORNERS, 11: CORNERS + [200, 0]}
    assert sorted(ids) == [7, 11]
    for marker_id, result in zip(ids, results, strict=True):
        assert result.accepted and np.abs(result.corners - truth[marker_id]).max() < 0.1


def test_detector_refines_edges_by_default():
    image = render(CORNERS, gamma=1.0)
    detector = MarkerDetector("DICT_6X6_250", 0.02)
    ids, corners = detector.detect_corners(image)
    assert ids == [7] and np.abs(corners[0] - CORNERS).max() < 0.1
    assert detector.refiner.stats == {"refined": 1, "kept": 0}
    assert MarkerDetector("DICT_6X6_250", 0.02, refine="subpix").refiner is None


# --- real photos -------------------------------------------------------------------------------
def test_single_marker_position_against_the_board_pose():
    from pointgrasp.apps.marker_accuracy import CHARUCO, charuco_errors

    folder = realdata("charuco-eye-to-hand")
    detector = MarkerDetector(CHARUCO["dictionary"], CHARUCO["marker"])
    result = charuco_errors(folder, {"edges": detector})
    medians = {n: statistics.median(e) for n, e in result["common"].items()}
    # Measured 0.24x (4.7 mm against 19.5 mm, 164 markers); OpenCV's subpix: 0.96x.
    assert medians["edges"] < 0.35 * medians["opencv"], medians
    assert len(result["errors"]["edges"]) >= 0.95 * len(result["errors"]["opencv"])


def test_corners_stay_near_the_gold_corners():
    from pointgrasp.apps.marker_accuracy import gold_corner_errors

    result = gold_corner_errors(realdata("aruco-photos"),
                                MarkerDetector("DICT_6X6_250", 0.02))
    for image, figures in result.items():
        assert figures["found"] == figures["markers"], image
        # Gold corners are OpenCV's own integer corners, with its inward bias: the
        # refinement moves them outward by about a pixel, never far.
        assert statistics.median(figures["errors"]) < 1.5 and max(figures["errors"]) < 3.0
