import numpy as np
import pytest

from drivers.scene import CLEARANCE_M, SceneObject, scatter
from drivers.synthetic import (
    ASTRA_INTRINSICS,
    NOISELESS,
    DepthNoise,
    TabletopScene,
    look_at,
    random_tabletop,
    render,
)


def test_noiseless_depth_matches_the_geometry():
    T_cam_table = look_at([0.0, -0.6, 0.6], [0.0, 0.0, 0.0])
    box = SceneObject("box", (0.0, 0.0), (0.1, 0.1, 0.08), 0.0)
    scene = TabletopScene(T_cam_table, [box])
    frame = render(scene, noise=NOISELESS)
    top_center = T_cam_table[:3, :3] @ [0.0, 0.0, 0.08] + T_cam_table[:3, 3]
    u, v = np.rint(ASTRA_INTRINSICS.project(top_center[None])[0]).astype(int)
    assert frame.depth[v, u] == pytest.approx(top_center[2], abs=2e-3)
    truth = scene.truth()
    # The plane of the truth passes through the table origin and faces the camera.
    normal, offset = np.array(truth["plane"]["normal"]), truth["plane"]["offset"]
    assert normal @ T_cam_table[:3, 3] + offset == pytest.approx(0.0, abs=1e-12)
    assert offset > 0


def test_depth_noise_grows_with_distance():
    rng = np.random.default_rng(0)
    noise = DepthNoise(disparity_subpixel=0, edge_hole_probability=0, dropout_probability=0)
    spread = []
    for distance in (0.6, 1.5):
        T = look_at([0.0, -0.01, distance], [0.0, 0.0, 0.0])
        frame = render(TabletopScene(T, []), noise=noise, rng=rng)
        clean = render(TabletopScene(T, []), noise=NOISELESS).depth
        both = (frame.depth > 0) & (clean > 0)
        error = frame.depth[both] - clean[both]
        # Errors follow sigma_z(z) = 1.2 mm + 1.9 mm (z - 0.4)^2 pixel by pixel.
        assert np.std(error / noise.sigma(clean[both])) == pytest.approx(1.0, abs=0.03)
        spread.append(np.std(error))
    assert spread[1] > 1.5 * spread[0]


def test_disparity_quantisation_steps_grow_with_depth_squared():
    noise = DepthNoise(sigma_0=0, sigma_quadratic=0, edge_hole_probability=0,
                       dropout_probability=0)
    T = look_at([0.0, -0.6, 0.6], [0.0, 0.0, 0.0])
    depth = render(TabletopScene(T, []), noise=noise).depth
    levels = np.unique(depth[(depth > 0) & (depth < 1.0)])      # the table, not the floor
    z = levels[:-1]
    steps = np.diff(levels)
    expected = z**2 / (ASTRA_INTRINSICS.fx * noise.baseline * noise.disparity_subpixel)
    np.testing.assert_allclose(steps, expected, rtol=0.05)


def test_random_scenes_repeat_for_a_seed():
    a = render(random_tabletop(np.random.default_rng(3)), rng=np.random.default_rng(1))
    b = render(random_tabletop(np.random.default_rng(3)), rng=np.random.default_rng(1))
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.color, b.color)


def test_a_scene_object_takes_xy_before_size():
    with pytest.raises(ValueError, match="xy"):
        SceneObject("box", (0.05, 0.07, 0.07), (0.42, 0.05))


def test_scatter_keeps_footprints_apart_and_stops_at_n():
    rng = np.random.default_rng(5)
    cube = SceneObject("box", (0.0, 0.0), (0.05, 0.05, 0.05))
    placed = []
    objects = scatter(rng, 6, lambda r: cube, lambda r: r.uniform(-0.2, 0.2, 2), placed,
                      draws=1000, spot_tries=1)
    assert len(objects) == 6 == len(placed)
    for i, a in enumerate(objects):
        for b in objects[i + 1:]:
            gap = np.hypot(a.xy[0] - b.xy[0], a.xy[1] - b.xy[1])
            assert gap > a.footprint_radius + b.footprint_radius + CLEARANCE_M
