"""Lens calibration against known intrinsics and distortion: rendered board photos and
projected corners."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from calibration.lens import (
    MIN_VIEWS,
    BoardSpec,
    BoardSpecError,
    LensCalibrationError,
    TooFewViewsError,
    View,
    calibrate_lens,
    detect_views,
    outlying,
    parse_grid,
    render_board,
)

SIZE = (800, 600)                                   # width, height (px)
K_TRUE = np.array([[700.0, 0.0, 403.0], [0.0, 706.0, 296.0], [0.0, 0.0, 1.0]])
D_TRUE = np.array([-0.22, 0.09, 0.0008, -0.0006, 0.0])
SPEC = BoardSpec(5, 7, 0.03, 0.015, "DICT_6X6_250")
TEXTURE_PX = 80                                     # px per square of the rendered board


def board_pose(index: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``index``-th of 12 poses: tilted up to 35 degrees about varied axes, the board
    (0.15 x 0.21 m) 0.36-0.42 m away, its centre swept over the image."""
    angle = np.radians(35.0 if index % 3 else 12.0)
    axis_angle = 2 * np.pi * index / 12
    rvec = angle * np.array([np.cos(axis_angle), np.sin(axis_angle), 0.0])
    R = cv2.Rodrigues(rvec)[0]
    centre_board = np.array([2.5, 3.5, 0.0]) * SPEC.square
    offset = np.array([0.09 * np.cos(3 * axis_angle), 0.06 * np.sin(2 * axis_angle), 0.0])
    t = offset + np.array([0.0, 0.0, 0.36 + 0.005 * index]) - R @ centre_board
    return R, t


def render_view(index: int, blur: float = 0.6) -> np.ndarray:
    """A photo of the board at :func:`board_pose` through the distorted lens (grey)."""
    # Blurred against aliasing: the texture is shrunk about 1.4 times into the photo.
    texture = cv2.GaussianBlur(render_board(SPEC, TEXTURE_PX), (0, 0), 1.2)
    R, t = board_pose(index)
    width, height = SIZE
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    pixels = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    rays = cv2.undistortPoints(pixels, K_TRUE, D_TRUE,
                               criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS,
                                         50, 1e-10)).reshape(-1, 2)
    # Board point (X, Y, 0) -> normalised ray: H = [r1 r2 t]; its inverse maps back.
    H_inv = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))
    board = np.column_stack([rays, np.ones(len(rays))]) @ H_inv.T
    board = board[:, :2] / board[:, 2:]
    # Texture pixel centres sit at (i + 0.5) / px_per_metre on the board.
    texture_xy = (board * TEXTURE_PX / SPEC.square - 0.5).astype(np.float32)
    map_x = texture_xy[:, 0].reshape(height, width)
    map_y = texture_xy[:, 1].reshape(height, width)
    image = cv2.remap(texture, map_x, map_y, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=255)
    image = 40 + (image.astype(np.float64) * (200 / 255))     # paper is not pure white
    return cv2.GaussianBlur(image, (0, 0), blur).round().astype(np.uint8)


@pytest.fixture(scope="module")
def rendered():
    return [(f"view{i}", render_view(i)) for i in range(12)]


def test_rendered_views_recover_the_lens(rendered):
    detection = detect_views(rendered, SPEC)
    assert detection.image_size == SIZE and not detection.legacy
    assert len(detection.views) == 12 and not detection.skipped
    result = calibrate_lens(detection.views, detection.image_size)
    assert result.views_used == 12 and result.views_rejected == 0
    assert result.fx == pytest.approx(700.0, rel=2e-3)
    assert result.fy == pytest.approx(706.0, rel=2e-3)
    assert result.cx == pytest.approx(403.0, abs=1.5)
    assert result.cy == pytest.approx(296.0, abs=1.5)
    assert result.distortion[0] == pytest.approx(-0.22, abs=0.01)
    assert result.rms_px < 0.1
    assert result.std["fx"] < 2.0 and result.std["k1"] < 0.01
    assert not result.warnings


def projected_views(count: int, noise_px: float = 0.02, seed: int = 0) -> list[View]:
    """Every inner corner projected at :func:`board_pose` with seeded pixel noise."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(1, SPEC.cols), np.arange(1, SPEC.rows))
    obj = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1) * SPEC.square
    views = []
    for index in range(count):
        R, t = board_pose(index)
        img = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, K_TRUE, D_TRUE)[0].reshape(-1, 2)
        views.append(View(f"view{index}", obj, img + rng.normal(0, noise_px, img.shape)))
    return views


def test_projected_corners_recover_the_lens():
    result = calibrate_lens(projected_views(12), SIZE)
    assert result.fx == pytest.approx(700.0, rel=1e-3)
    assert result.fy == pytest.approx(706.0, rel=1e-3)
    assert result.distortion[0] == pytest.approx(-0.22, abs=5e-3)
    # Each corner's 2-D error: sqrt(2) times the noise per axis.
    assert result.rms_px == pytest.approx(np.sqrt(2) * 0.02, rel=0.2)
    assert result.views_rejected == 0


def test_an_outlying_view_is_dropped_and_reported():
    views = projected_views(10)
    rng = np.random.default_rng(7)
    bad = views[4]
    views[4] = View(bad.name, bad.object_points,
                    bad.image_points + rng.normal(0, 2.0, bad.image_points.shape))
    result = calibrate_lens(views, SIZE)
    assert result.views_used == 9 and result.views_rejected == 1
    (rejected,) = [v for v in result.views if v.rejected]
    assert rejected.name == "view4" and "outlying" in rejected.rejected
    assert rejected.to_dict()["used"] is False
    assert result.fx == pytest.approx(700.0, rel=1e-3)
    assert result.distortion[0] == pytest.approx(-0.22, abs=5e-3)


def test_equally_good_views_are_kept():
    errors = np.array([0.10, 0.11, 0.10, 0.12, 0.10])
    assert errors.max() < outlying(errors)          # the floor: no drop for tiny spreads
    assert outlying(np.array([1.0, 1.0, 1.0, 1.0, 1.0])) == pytest.approx(1.25)


def test_too_few_views_is_a_typed_error():
    with pytest.raises(TooFewViewsError, match="3 views"):
        calibrate_lens(projected_views(3), SIZE)
    assert issubclass(TooFewViewsError, LensCalibrationError)
    # Views are never dropped below the minimum, however bad.
    views = projected_views(MIN_VIEWS)
    views[0] = View("bad", views[0].object_points, views[0].image_points + 5.0)
    assert calibrate_lens(views, SIZE).views_used == MIN_VIEWS


def test_views_in_one_corner_warn_of_coverage():
    views = [View(v.name, v.object_points, 0.3 * v.image_points)
             for v in projected_views(8)]
    result = calibrate_lens(views, SIZE)
    assert result.coverage < 0.5
    assert any("cover" in w for w in result.warnings)


def test_parallel_boards_warn_of_tilt():
    u, v = np.meshgrid(np.arange(1, SPEC.cols), np.arange(1, SPEC.rows))
    obj = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1) * SPEC.square
    rng = np.random.default_rng(3)
    views = []
    for index in range(6):
        rvec = np.radians([3.0 * (index % 2), 2.0 * (index % 3), 0.0])
        t = np.array([0.1 * (index % 3) - 0.12, 0.06 * (index % 2) - 0.1, 0.3 + 0.05 * index])
        img = cv2.projectPoints(obj, rvec, t, K_TRUE, D_TRUE)[0].reshape(-1, 2)
        views.append(View(str(index), obj, img + rng.normal(0, 0.05, img.shape)))
    result = calibrate_lens(views, SIZE)
    assert result.tilt_spread_deg < 10
    assert any("tilt" in w for w in result.warnings)


def test_images_without_the_board_are_skipped(rendered):
    blank = np.full(SIZE[::-1], 200, np.uint8)
    detection = detect_views([rendered[0], ("blank", blank)], SPEC)
    assert [v.name for v in detection.views] == ["view0"]
    assert detection.skipped == (("blank", "no board found"),)
    with pytest.raises(LensCalibrationError, match="others are 800x600"):
        detect_views([rendered[0], ("small", blank[:100])], SPEC)
    with pytest.raises(LensCalibrationError, match="no images"):
        detect_views([], SPEC)


def test_legacy_pattern_board_is_found():
    """An even number of rows: OpenCV < 4.6 drew it differently, silently undetectable."""
    spec = BoardSpec(5, 6, 0.03, 0.015, "DICT_5X5_100")
    image = spec.charuco_board(legacy=True).generateImage((500, 600), marginSize=40)
    detection = detect_views([("legacy", image)], spec)
    assert detection.legacy
    assert len(detection.views[0].object_points) == spec.inner_corners


def test_chessboard_corners():
    spec = BoardSpec(8, 6, 0.025)
    cells = (np.indices((6, 8)).sum(axis=0) % 2).astype(np.uint8)
    image = np.kron(cells, np.ones((50, 50), np.uint8)) * 255
    image = cv2.copyMakeBorder(image, 50, 50, 50, 50, cv2.BORDER_CONSTANT, value=255)
    (view,) = detect_views([("chess", image)], spec).views
    assert len(view.object_points) == spec.inner_corners == 35
    # Adjacent corners are 50 px apart in the image and one square apart on the board.
    step = np.linalg.norm(np.diff(view.image_points[:2], axis=0))
    assert step == pytest.approx(50.0, abs=0.2)
    assert np.linalg.norm(np.diff(view.object_points[:2], axis=0)) == pytest.approx(0.025)


def test_board_spec_is_checked():
    with pytest.raises(BoardSpecError, match="smaller than the square"):
        BoardSpec(5, 7, 0.02, 0.03, "DICT_6X6_250")
    with pytest.raises(BoardSpecError, match="unknown ArUco dictionary"):
        BoardSpec(5, 7, 0.03, 0.015, "DICT_6X6_251")
    with pytest.raises(BoardSpecError, match="both"):
        BoardSpec(5, 7, 0.03, 0.015)
    assert SPEC.describe() == "ChArUco 5x7 squares of 30 mm, markers 15 mm, DICT_6X6_250"


@given(st.integers(2, 100), st.integers(2, 100), st.sampled_from(["x", "X", " x ", "x "]))
def test_parse_grid_reads_what_it_is_given(cols, rows, separator):
    assert parse_grid(f"{cols}{separator}{rows}") == (cols, rows)


@given(st.text(max_size=12))
def test_parse_grid_takes_only_cols_x_rows(text):
    try:
        cols, rows = parse_grid(text)
    except BoardSpecError:
        return
    first, second = re.sub(r"\s", "", text).lower().split("x")
    assert first.isascii() and second.isascii()
    assert (int(first), int(second)) == (cols, rows)


@given(st.integers(0, 1000), st.integers(0, 1000))
def test_parse_grid_refuses_out_of_range(cols, rows):
    if 2 <= cols <= 100 and 2 <= rows <= 100:
        assert parse_grid(f"{cols}x{rows}") == (cols, rows)
    else:
        with pytest.raises(BoardSpecError, match="2 to 100"):
            parse_grid(f"{cols}x{rows}")
