import numpy as np
import pytest

from drivers.errors import FrameError
from drivers.frames import Intrinsics
from drivers.registration import register_depth_to_color
from drivers.scene import SceneObject
from drivers.synthetic import NOISELESS, TabletopScene, look_at, render

COLOR_K = Intrinsics.from_fov(320, 240, 60.0)
DEPTH_K = Intrinsics(540.0, 540.0, 318.0, 243.0, 640, 480)   # wider and finer than colour


def scene_seen_from(T_cam_table):
    return TabletopScene(T_cam_table, [SceneObject("box", (0.0, 0.0), (0.1, 0.08, 0.06), 0.3)])


def test_registration_reproduces_the_colour_camera_view():
    T_color_table = look_at([0.0, -0.5, 0.5], [0.0, 0.0, 0.0])
    T_color_depth = np.eye(4)
    T_color_depth[:3, 3] = [0.025, 0.0, 0.0]        # the depth camera sits 25 mm to the left
    T_depth_table = np.linalg.inv(T_color_depth) @ T_color_table
    depth_view = render(scene_seen_from(T_depth_table), DEPTH_K, NOISELESS).depth
    color_view = render(scene_seen_from(T_color_table), COLOR_K, NOISELESS).depth
    registered = register_depth_to_color(depth_view, DEPTH_K, COLOR_K, T_color_depth)
    both = (registered > 0) & (color_view > 0)
    assert both.sum() / np.count_nonzero(color_view) > 0.95     # a little is occluded
    error = np.abs(registered[both] - color_view[both])
    # A colour pixel takes the nearest of the few depth samples landing on it: on the
    # slanted table that is within a pixel footprint (~1 mm) of its true depth.
    assert np.median(error) < 1e-3
    assert np.mean(error < 0.005) > 0.97


def test_registration_keeps_the_nearest_surface():
    depth = np.zeros((480, 640), np.float32)
    depth[100:140, 100:140] = 0.5
    depth[100:140, 141:181] = 1.0
    registered = register_depth_to_color(depth, DEPTH_K, DEPTH_K, np.eye(4))
    np.testing.assert_allclose(registered, depth)


def test_registration_rejects_bad_input():
    with pytest.raises(FrameError, match="intrinsics"):
        register_depth_to_color(np.zeros((10, 10)), DEPTH_K, COLOR_K, np.eye(4))
    with pytest.raises(FrameError, match="rigid"):
        register_depth_to_color(np.zeros((480, 640)), DEPTH_K, COLOR_K, np.zeros((4, 4)))
    with pytest.raises(FrameError, match="rigid"):
        register_depth_to_color(np.zeros((480, 640)), DEPTH_K, COLOR_K, 2 * np.eye(4))
    with pytest.raises(FrameError, match="shape"):
        register_depth_to_color(np.zeros(10), DEPTH_K, COLOR_K, np.eye(4))
