"""Perception against synthetic scenes with known truth (drivers.synthetic)."""

import json

import numpy as np
import pytest

from drivers.frames import Intrinsics, RGBDFrame
from drivers.scene import SceneObject
from drivers.synthetic import TabletopScene, look_at, random_tabletop, render
from pointgrasp.errors import ParameterError
from pointgrasp.perception.evaluate import score_scene
from pointgrasp.perception.grasp import GraspParams
from pointgrasp.perception.scene import PerceptionParams, perceive

SEEDS = range(10)


@pytest.fixture(scope="module")
def scored():
    results = []
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        scene = random_tabletop(rng, n_objects=5)
        frame = render(scene, rng=rng)
        perceived = perceive(frame, seed=seed)
        results.append((scene.truth(), perceived, score_scene(perceived, scene.truth())))
    return results


def test_plane_normal_within_half_a_degree(scored):
    for truth, scene, _ in scored:
        cos = abs(float(np.dot(scene.plane.normal, truth["plane"]["normal"])))
        assert np.degrees(np.arccos(min(cos, 1.0))) < 0.5
        assert scene.plane.offset == pytest.approx(truth["plane"]["offset"], abs=0.003)
        assert np.dot(scene.plane.normal, truth["plane"]["normal"]) > 0


def test_every_object_found_and_nothing_else(scored):
    for truth, scene, scores in scored:
        assert all(s.found for s in scores), [s for s in scores if not s.found]
        assert len(scene.objects) == len(truth["objects"])


def test_widths_within_3_mm_and_yaw_within_2_degrees(scored):
    scores = [s for _, _, frame_scores in scored for s in frame_scores]
    widths = np.array([s.width_error for s in scores])
    yaws = np.array([s.yaw_error_deg for s in scores if s.kind == "box"])
    assert np.all(np.abs(widths) < 0.003), widths
    assert np.all(yaws < 2.0), yaws
    assert {s.kind for s in scores} == {"box", "cylinder"}


def two_boxes(gap):
    T = look_at([0.0, -0.55, 0.6], [0.0, 0.0, 0.0])
    a = SceneObject("box", (0.0, 0.0), (0.08, 0.10, 0.10), 0.0, (200, 60, 40))
    # The second box stands `gap` from the first's +x face, lower and turned 15 degrees.
    yaw = np.radians(15)
    half_x, half_y = 0.04, 0.05
    corner_reach = half_x * np.cos(yaw) + half_y * np.sin(yaw)
    b = SceneObject("box", (0.04 + gap + corner_reach, 0.0), (0.08, 0.10, 0.06), yaw,
                    (40, 120, 200))
    return TabletopScene(T, [a, b])


def test_two_boxes_2_mm_apart_are_two_objects():
    scene = two_boxes(0.002)
    frame = render(scene, rng=np.random.default_rng(0))
    perceived = perceive(frame)
    assert len(perceived.objects) == 2
    scores = score_scene(perceived, scene.truth())
    assert all(s.found for s in scores)
    assert all(abs(s.width_error) < 0.003 for s in scores)


def test_a_small_table_wins_over_a_larger_floor():
    """Seen from high up, the floor holds more points than the table: objects stand on
    the table, so that is the supporting plane."""
    T = look_at([0.0, -0.9, 1.2], [0.0, 0.0, 0.0])
    box = SceneObject("box", (0.0, 0.0), (0.08, 0.1, 0.07), 0.4)
    scene = TabletopScene(T, [box], table_size=(0.5, 0.35), floor_depth=0.45)
    frame = render(scene, rng=np.random.default_rng(0))
    perceived = perceive(frame)
    assert perceived.plane.inlier_ratio < 0.5
    assert perceived.plane.offset == pytest.approx(scene.truth()["plane"]["offset"], abs=0.005)
    assert len(perceived.objects) == 1
    assert all(s.found for s in score_scene(perceived, scene.truth()))


def test_same_seed_same_result(scored):
    truth, scene, _ = scored[0]
    rng = np.random.default_rng(0)
    frame = render(random_tabletop(rng, n_objects=5), rng=rng)
    again = perceive(frame, seed=0).to_dict()
    first = scene.to_dict()
    again.pop("timing_ms")
    first.pop("timing_ms")
    assert json.dumps(first) == json.dumps(again)


def test_json_frame_follows_the_contract(scored):
    frame = scored[0][1].to_dict()
    assert set(frame) == {"id", "plane", "objects", "timing_ms"}
    assert set(frame["plane"]) == {"normal", "offset", "inlier_ratio"}
    assert "total" in frame["timing_ms"]
    for obj in frame["objects"]:
        assert set(obj) == {"center", "size", "rotation", "grasp"}
        assert len(obj["center"]) == 3 and len(obj["size"]) == 3
        rotation = np.array(obj["rotation"])
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
        assert np.linalg.det(rotation) == pytest.approx(1.0)
        # The third column is the plane normal.
        np.testing.assert_allclose(rotation[:, 2], frame["plane"]["normal"], atol=1e-9)
        assert set(obj["grasp"]) == {"position", "direction", "width", "sigma_g", "feasible"}
    json.dumps(frame)


@pytest.mark.parametrize("stride", [1, 3])
def test_other_strides_find_every_object(stride):
    """Sizes in grid pixels scale with the stride, so the result does not depend on it."""
    for seed in (1, 4):
        rng = np.random.default_rng(seed)
        scene = random_tabletop(rng, n_objects=5)
        frame = render(scene, rng=rng)
        perceived = perceive(frame, PerceptionParams(stride=stride), seed=seed)
        scores = score_scene(perceived, scene.truth())
        assert all(s.found for s in scores) and len(perceived.objects) == 5


@pytest.mark.parametrize("params", [PerceptionParams(stride=0),
                                    PerceptionParams(z_range=(0.0, 2.0)),
                                    PerceptionParams(z_range=(2.0, 1.0)),
                                    PerceptionParams(grasp=GraspParams(max_width=-1))])
def test_parameters_out_of_range_are_typed_errors(scored, params):
    frame_scene = scored[0][1]
    frame = RGBDFrame(frame_scene.cloud.colors, frame_scene.cloud.points[..., 2].copy(),
                      Intrinsics(300, 300, 160, 120, 320, 240))
    with pytest.raises(ParameterError):
        perceive(frame, params)


def test_open3d_cloud_carries_object_labels(scored):
    scene = scored[0][1]
    cloud = scene.to_open3d()
    labels = cloud.point.object.numpy().ravel()
    assert len(labels) == int(scene.cloud.valid.sum())
    assert set(np.unique(labels)) == {-1, *range(len(scene.objects))}
