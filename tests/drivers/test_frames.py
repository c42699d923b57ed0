import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.errors import FrameError
from drivers.frames import Intrinsics, RGBDFrame

K = Intrinsics(500.0, 510.0, 319.5, 239.5, 640, 480)


def frame(color=None, depth=None, intrinsics=K):
    color = np.zeros((480, 640, 3), np.uint8) if color is None else color
    depth = np.ones((480, 640), np.float32) if depth is None else depth
    return RGBDFrame(color, depth, intrinsics, 0.0, "f")


def test_valid_frame_and_mask():
    depth = np.ones((480, 640), np.float32)
    depth[0, 0] = 0
    depth[0, 1] = np.nan
    f = frame(depth=depth)
    assert f.valid_depth.sum() == 480 * 640 - 2


@pytest.mark.parametrize("kwargs, message", [
    ({"color": np.zeros((480, 640), np.uint8)}, "HxWx3"),
    ({"color": np.zeros((480, 640, 3), np.float32)}, "uint8"),
    ({"depth": np.ones((480, 640), np.uint16)}, "float32"),
    ({"depth": np.ones((240, 320), np.float32)}, "differ in size"),
    ({"depth": -np.ones((480, 640), np.float32)}, "negative"),
    ({"intrinsics": Intrinsics(500, 500, 160, 120, 320, 240)}, "intrinsics say"),
])
def test_bad_frames_raise_frame_error(kwargs, message):
    with pytest.raises(FrameError, match=message):
        frame(**kwargs)


@pytest.mark.parametrize("values", [(0, 1, 1, 1, 10, 10), (1, 1, 1, 1, 0, 10),
                                    (1, 1, float("nan"), 1, 10, 10), (1, 1, 1, 1, 10.5, 10)])
def test_bad_intrinsics(values):
    with pytest.raises(FrameError):
        Intrinsics(*values)


def test_from_fov_gives_the_field_of_view():
    k = Intrinsics.from_fov(640, 480, 60.0)
    assert k.horizontal_fov_deg == pytest.approx(60.0)
    assert (k.cx, k.cy) == (319.5, 239.5)


@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(0.2, 5))
def test_projection_inverts_back_projection(x_over_z, y_over_z, z):
    point = np.array([[x_over_z * z, y_over_z * z, z]])
    u, v = K.project(point)[0]
    assert (u - K.cx) / K.fx * z == pytest.approx(point[0, 0], abs=1e-9)
    assert (v - K.cy) / K.fy * z == pytest.approx(point[0, 1], abs=1e-9)


# ----------------------------------------------------------------------------- distortion

# The barrel distortion of the shared ChArUco set's lens (OpenCV's own calibration of it).
BARREL = Intrinsics(1352.0, 1356.1, 800.0, 600.0, 1600, 1200, (-0.13, 0.09, 0.001, -0.0005, -0.02))


def test_distortion_matches_opencv_projection():
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-0.5, 0.5, 200), rng.uniform(-0.4, 0.4, 200),
                              rng.uniform(0.8, 2.0, 200)])
    ours = BARREL.project(points)
    theirs, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), BARREL.K, BARREL.D)
    assert np.max(np.abs(ours - theirs.reshape(-1, 2))) < 1e-9


@given(st.floats(0, 1599), st.floats(0, 1199))
def test_undistort_inverts_the_projection_over_the_image(u, v):
    xy = BARREL.undistort(np.array([[u, v]]))
    back = BARREL.project(np.column_stack([xy, np.ones(1)]))
    assert np.max(np.abs(back - [u, v])) < 1e-6


def test_pixel_rays_are_the_undistorted_pixels_and_cached():
    x_over_z, y_over_z = BARREL.pixel_rays(4)
    assert x_over_z.shape == y_over_z.shape == (300, 400)
    expected = BARREL.undistort(np.array([[40.0, 80.0]]))[0]    # column 10, row 20
    assert (x_over_z[20, 10], y_over_z[20, 10]) == pytest.approx(tuple(expected), abs=1e-6)
    assert BARREL.pixel_rays(4)[0] is x_over_z                      # computed once
    plain_x, plain_y = K.pixel_rays(2)
    assert plain_x.shape == (1, 320) and plain_y.shape == (240, 1)
    assert plain_x[0, 0] == pytest.approx(-319.5 / 500.0)


def test_zero_distortion_is_the_pinhole_model_and_bad_coefficients_are_refused():
    assert Intrinsics(500.0, 500.0, 320, 240, 640, 480, (0, 0, 0, 0, 0)) == \
        Intrinsics(500.0, 500.0, 320, 240, 640, 480)
    assert BARREL.undistorted.distortion == () and BARREL.undistorted.fx == BARREL.fx
    with pytest.raises(FrameError, match="4, 5 or 8"):
        Intrinsics(500.0, 500.0, 320, 240, 640, 480, (0.1, 0.2, 0.3))
    with pytest.raises(FrameError, match="finite"):
        Intrinsics(500.0, 500.0, 320, 240, 640, 480, (0.1, float("nan"), 0, 0))
