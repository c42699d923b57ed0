"""One camera per simulated rig: the seed alone draws the rig's errors, in every command;
the simulated lens distortion is rendered right."""

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from drivers.frames import Intrinsics
from drivers.rigs import load_rig
from drivers.sim import ErrorProfile, RigErrors, SimRig
from drivers.sim import record as sim_record
from drivers.sim.camera import LensWarp
from drivers.sim.profile import LENS_DISTORTION, LENS_TANGENTIAL
from pointgrasp.cli import main
from pointgrasp.tasks.rigs import open_rig

LENS = replace(ErrorProfile.realistic(), lens_distortion=LENS_DISTORTION)


def as_errors(document: dict) -> RigErrors:
    return RigErrors(**{k: tuple(v) if isinstance(v, list) else v for k, v in document.items()})


def test_one_seed_is_one_rig_in_record_calibrate_and_run(tmp_path, monkeypatch):
    seed = 7
    # calibrate opens the rig without objects, run with them: the same errors.
    with open_rig("sim", seed) as calibrating, open_rig("sim", seed, objects=2,
                                                        targets=1) as running:
        expected = calibrating.sim.errors
        assert running.sim.errors == expected
        assert running.sim.objects != calibrating.sim.objects
    seen = []

    class Spy(SimRig):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            seen.append(self.errors)

    monkeypatch.setattr(sim_record, "SimRig", Spy)
    out = tmp_path / "captures"
    assert main(["record", "--camera", "sim", "--seed", str(seed), "--frames", "2",
                 "--objects", "1", "--out", str(out)]) == 0
    assert seen == [expected, expected]
    truth = json.loads((out / "truth.json").read_text())
    assert as_errors(truth["errors"]) == expected
    assert truth["camera"]["fx"] == pytest.approx(
        load_rig("vicra").camera.focal_px * expected.focal_scale)
    assert truth["camera"]["distortion"] == []
    board = tmp_path / "board"
    assert main(["record", "--camera", "sim", "--board", "5x7", "--seed", str(seed),
                 "--frames", "1", "--out", str(board)]) == 0
    assert json.loads((board / "truth.json").read_text())["errors"] == truth["errors"]


def test_the_errors_are_the_seeds_alone():
    rig = load_rig("vicra")
    profile = ErrorProfile.realistic()
    assert RigErrors.for_seed(profile, 3) == RigErrors.for_seed(profile, 3)
    draws = [RigErrors.for_seed(profile, seed) for seed in range(6)]
    assert len({e.focal_scale for e in draws}) == 6
    assert len({e.depth_scale for e in draws}) == 6
    # Child 1 of the seed's spawned streams, as SimRig always drew them: the figures of
    # the runs and experiments stay as they were.
    stream = np.random.default_rng(np.random.SeedSequence(3).spawn(4)[1])
    assert RigErrors.for_seed(profile, 3) == RigErrors.draw(profile, stream)
    a = SimRig(rig, seed=3, objects=0, targets=0)
    b = SimRig(rig, seed=3, objects=0, targets=0, scene_seed=99)
    c = SimRig(rig, seed=4, objects=0, targets=0, scene_seed=99)
    try:
        assert a.errors == b.errors == draws[3]
        assert c.errors != b.errors
        assert c.true_intrinsics() != b.true_intrinsics()
        # Another scene of the same rig has noise of its own.
        assert a.noise_rng.integers(2**63) != b.noise_rng.integers(2**63)
    finally:
        for sim in (a, b, c):
            sim.close()


def test_per_frame_noise_varies_but_not_the_camera():
    sim = SimRig(load_rig("vicra"), seed=5, objects=1, targets=1)
    try:
        first, second = sim.camera.read(), sim.camera.read()
    finally:
        sim.close()
    both = first.valid_depth & second.valid_depth
    assert np.mean(first.depth[both] != second.depth[both]) > 0.3
    # (The colour noise is drawn into the red channel only: cv2.randn takes the scalar
    # standard deviation as (sigma, 0, 0, 0).)
    assert np.mean(first.color[..., 0] != second.color[..., 0]) > 0.5
    assert first.intrinsics == second.intrinsics


def test_lens_distortion_is_off_unless_turned_on():
    assert ErrorProfile.realistic().lens_distortion == (0.0, 0.0)
    assert ErrorProfile.ideal().lens_distortion == (0.0, 0.0)
    plain = RigErrors.for_seed(ErrorProfile.realistic(), 2)
    assert plain.distortion == ()
    for seed in range(20):
        lens = RigErrors.for_seed(LENS, seed)
        k1, k2, p1, p2, k3 = lens.distortion
        assert LENS_DISTORTION[0] <= abs(k1) <= LENS_DISTORTION[1]
        assert abs(k2) <= 0.5 * abs(k1) and k3 == 0.0
        assert max(abs(p1), abs(p2)) <= LENS_TANGENTIAL
        # The lens is drawn last: turning it on changes no other error of the seed.
        assert replace(lens, distortion=()) == RigErrors.for_seed(ErrorProfile.realistic(), seed)
    assert len({RigErrors.for_seed(LENS, s).distortion[0] > 0 for s in range(20)}) == 2


@pytest.mark.parametrize("k1", [-0.15, 0.12])
def test_the_lens_moves_each_point_to_where_the_model_projects_it(k1):
    k = Intrinsics(560.0, 560.0, 321.5, 238.5, 640, 480, (k1, 0.04, 8e-4, -6e-4, 0.0))
    warp = LensWarp(k, (-2, 1), 3)
    width, height = warp.render_size
    points = np.array([[x, y, 1.0] for x in np.linspace(-0.52, 0.52, 7)
                       for y in np.linspace(-0.38, 0.38, 5)])
    # A Gaussian spot at each point's pinhole pixel of the padded render ...
    x0, y0 = warp.origin
    ideal = np.stack([k.fx * points[:, 0] + k.cx + x0, k.fy * points[:, 1] + k.cy + y0], 1)
    v, u = np.mgrid[0:height, 0:width].astype(float)
    render = np.zeros((height, width), np.float32)
    for cu, cv in ideal:
        render += np.exp(-((u - cu) ** 2 + (v - cv) ** 2) / (2 * 1.5 ** 2)).astype(np.float32)
    image = warp.apply(render)
    assert image.shape == (480, 640)
    # ... is seen where the distorted model projects the point (spot centroids).
    iv, iu = np.mgrid[0:480, 0:640].astype(float)
    for expected in k.project(points):
        near = (np.abs(iu - expected[0]) < 6) & (np.abs(iv - expected[1]) < 6)
        weights = image * near
        centroid = np.array([np.sum(weights * iu), np.sum(weights * iv)]) / np.sum(weights)
        assert np.linalg.norm(centroid - expected) < 0.05
    # Depth and labels take values of the render only.
    labels = (render > 0.5).astype(np.float32) * 7.0
    assert set(np.unique(warp.apply(labels, nearest=True))) <= {0.0, 7.0}


def test_without_a_lens_the_view_is_the_crop_it_was():
    k = Intrinsics(560.0, 560.0, 321.5, 238.5, 640, 480)
    warp = LensWarp(k, (-2, 1), 3)
    render = np.random.default_rng(0).random((486, 646)).astype(np.float32)
    assert warp.maps is None and warp.render_size == (646, 486)
    assert np.array_equal(warp.apply(render), render[3 + 1:3 + 1 + 480, 3 - 2:3 - 2 + 640])


def test_a_distorted_frame_agrees_with_its_truth():
    # Noise-free but for the lens: each marker is seen where its true centre projects
    # through the true, distorted camera (the arm's, near the image's edge, 9 px from
    # where a pinhole would put it); the depth there is the marker's.
    profile = replace(ErrorProfile.ideal(), lens_distortion=(0.15, 0.15))
    sim = SimRig(load_rig("vicra"), seed=1, profile=profile, objects=0, targets=1)
    try:
        frame = sim.camera.read()
        truth = sim.truth()
        k = sim.true_intrinsics()
    finally:
        sim.close()
    assert abs(k.distortion[0]) == pytest.approx(0.15)
    detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = detector.detectMarkers(cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY))
    seen = {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners, strict=True)}
    shifts = []
    for marker in truth["markers"]:
        assert marker["visible_px"] >= 300
        center = np.array([marker["center"]])
        expected = k.project(center)[0]
        a, b, c, d = seen[marker["id"]]
        # The diagonals' crossing: the square's centre in the image.
        s, _ = np.linalg.solve(np.column_stack([c - a, b - d]), b - a)
        assert np.linalg.norm(a + s * (c - a) - expected) < 0.7
        shifts.append(np.linalg.norm(k.undistorted.project(center)[0] - expected))
        u, v = np.round(expected).astype(int)
        assert frame.depth[v, u] == pytest.approx(marker["center"][2], abs=0.003)
    assert max(shifts) > 5
