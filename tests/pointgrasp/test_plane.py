import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pointgrasp.errors import NoPlaneError
from pointgrasp.perception.plane import segment_plane, segment_supporting_plane


def plane_points(normal, offset, count, noise, rng, outliers=0.3):
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    helper = np.array([1.0, 0, 0]) if abs(normal[0]) < 0.9 else np.array([0, 1.0, 0])
    a = np.cross(normal, helper)
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    uv = rng.uniform(-0.4, 0.4, (count, 2))
    points = -offset * normal + uv[:, :1] * a + uv[:, 1:] * b
    points += rng.normal(0, noise, (count, 1)) * normal
    n_out = int(outliers * count)
    points[:n_out] += rng.uniform(0.02, 0.3, (n_out, 1)) * normal   # objects above it
    return points.astype(np.float32)


def angle_deg(a, b):
    cos = abs(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b))
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_plane_is_found_refined_and_oriented():
    rng = np.random.default_rng(0)
    normal = np.array([0.0, -0.5, -0.866])
    points = plane_points(normal, 0.7, 30000, 0.0015, rng)
    plane = segment_plane(points, rng=1)
    assert angle_deg(plane.normal, normal) < 0.1
    assert plane.offset == pytest.approx(0.7, abs=1e-3)
    assert plane.normal @ -plane.centroid > 0          # toward the camera at the origin
    assert plane.inlier_ratio == pytest.approx(0.7, abs=0.02)
    assert plane.rms == pytest.approx(0.0015, rel=0.15)


def test_same_seed_same_plane():
    points = plane_points([0.1, -0.6, -0.8], 0.9, 20000, 0.003, np.random.default_rng(5))
    a, b = segment_plane(points, rng=3), segment_plane(points, rng=3)
    np.testing.assert_array_equal(a.normal, b.normal)
    np.testing.assert_array_equal(a.inliers, b.inliers)


def test_normal_uncertainty_matches_the_scatter():
    normal = np.array([0.0, -0.5, -0.866])
    errors, predicted = [], []
    for seed in range(200):
        rng = np.random.default_rng(seed)
        plane = segment_plane(plane_points(normal, 0.7, 3000, 0.002, rng, 0.0), rng=seed)
        errors.append(np.radians(angle_deg(plane.normal, normal)))
        predicted.append(np.trace(plane.normal_covariance))
    # E|tilt|^2 = trace of the covariance; 200 trials pin the mean within ~10 %.
    assert np.mean(np.square(errors)) == pytest.approx(np.mean(predicted), rel=0.2)


def test_no_plane_in_scattered_points():
    points = np.random.default_rng(0).uniform(-1, 1, (5000, 3)).astype(np.float32)
    with pytest.raises(NoPlaneError):
        segment_plane(points, threshold=0.002, min_inliers=2000)
    with pytest.raises(NoPlaneError, match="too few"):
        segment_plane(points[:10])


@settings(max_examples=40, deadline=None)
@given(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(0.4, 2.0), st.integers(0, 10**6))
def test_any_plane_orientation_is_recovered(nx, ny, offset, seed):
    normal = np.array([nx, ny, -1.0])
    rng = np.random.default_rng(seed)
    plane = segment_plane(plane_points(normal, offset, 8000, 0.002, rng), rng=seed)
    assert angle_deg(plane.normal, normal) < 0.5
    assert plane.offset == pytest.approx(offset, abs=3e-3)


def test_supporting_plane_is_the_table_not_the_larger_floor():
    rng = np.random.default_rng(2)
    normal = np.array([0.0, -0.6, -0.8])
    floor = plane_points(normal, 1.5, 30000, 0.002, rng, outliers=0.0)
    table = plane_points(normal, 0.8, 8000, 0.002, rng, outliers=0.0)[:, :] * [0.4, 0.4, 1]
    table = table - (table @ normal + 0.8)[:, None] * normal       # back onto the plane
    box_top = plane_points(normal, 0.7, 1500, 0.001, rng, outliers=0.0) * [0.1, 0.1, 1]
    box_top = box_top - (box_top @ normal + 0.7)[:, None] * normal
    points = np.concatenate([floor, table, box_top]).astype(np.float32)
    assert segment_plane(points, rng=0).offset == pytest.approx(1.5, abs=0.01)
    plane = segment_supporting_plane(points, rng=0)
    assert plane.offset == pytest.approx(0.8, abs=0.005)           # not the floor, not the box
    assert plane.inliers.sum() == pytest.approx(8000, rel=0.02)
    assert plane.inlier_ratio == pytest.approx(8000 / len(points), rel=0.02)


def test_the_cloud_undoes_lens_distortion():
    """A tilted plane seen through a barrel lens comes back flat; the pinhole model bends it."""
    from drivers.frames import Intrinsics, RGBDFrame
    from pointgrasp.perception.cloud import organized_cloud

    lens = Intrinsics(540.0, 542.0, 320.0, 240.0, 640, 480, (-0.13, 0.09, 0.0, 0.0, -0.02))
    normal = np.array([0.0, -0.5, -1.0]) / np.linalg.norm([0.0, -0.5, -1.0])
    offset = -0.8                                          # normal . p = offset (m)
    uu, vv = np.meshgrid(np.arange(640.0), np.arange(480.0))
    rays = lens.undistort(np.stack([uu.ravel(), vv.ravel()], 1))
    z = offset / (rays @ normal[:2] + normal[2])
    depth = z.reshape(480, 640).astype(np.float32)
    color = np.zeros((480, 640, 3), np.uint8)

    def flatness(k):
        cloud = organized_cloud(RGBDFrame(color, depth, k, 0.0, "f"), stride=4)
        return np.max(np.abs(cloud.valid_points() @ normal - offset))

    assert flatness(lens) < 1e-5                            # float32 points
    assert flatness(lens.undistorted) > 0.01                # 10 mm and more at the corners
