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
