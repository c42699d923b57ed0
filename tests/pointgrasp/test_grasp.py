import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.scene import SceneObject
from drivers.synthetic import NOISELESS, TabletopScene, look_at, render
from pointgrasp.perception.grasp import GraspParams, fit_circle, grasp_uncertainty
from pointgrasp.perception.scene import PerceptionParams, perceive


def test_sigma_g_is_the_propagated_covariance():
    """Eq 12-13 against a Monte-Carlo propagation of the normal disturbance (eq 11)."""
    rng = np.random.default_rng(0)
    n_s = np.array([0.0, 0.0, 1.0])
    eigenvectors = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    eigenvectors[:, 2] = [0.6, 0.0, 0.8]                   # a patch tilted 37 degrees off n_s
    eigenvectors[:, 0] = [0.0, 1.0, 0.0]
    eigenvectors[:, 1] = np.cross(eigenvectors[:, 2], eigenvectors[:, 0])
    eigenvalues = np.array([4e-3, 1e-3, 1e-6])
    count, sigma2 = 500, 1e-6
    g, sigma_g = grasp_uncertainty(n_s, eigenvalues[None], eigenvectors[None],
                                   np.array([count]), np.array([sigma2]))
    g, sigma_g = g[0], sigma_g[0]
    assert g @ n_s == pytest.approx(0) and g @ eigenvectors[:, 2] == pytest.approx(0)
    std = np.sqrt(sigma2 / (count * eigenvalues[:2]))
    samples = []
    for s in rng.normal(size=(20000, 2)) * std:
        n_i = eigenvectors[:, 2] + eigenvectors[:, :2] @ s
        g_s = np.cross(n_s, n_i)
        samples.append(g_s / np.linalg.norm(g_s))
    u = np.cross(n_s, g)
    assert np.var(np.array(samples) @ u) == pytest.approx(sigma_g, rel=0.05)


def arc(cx, cy, radius, arc_deg, noise, seed):
    rng = np.random.default_rng(seed)
    angles = rng.uniform(0, np.radians(arc_deg), 300)
    xy = np.c_[cx + radius * np.cos(angles), cy + radius * np.sin(angles)]
    return xy + rng.normal(0, noise, xy.shape)


@settings(max_examples=50, deadline=None)
@given(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(0.01, 0.15), st.floats(10, 360),
       st.integers(0, 10**6))
def test_circle_fit_is_exact_without_noise(cx, cy, radius, arc_deg, seed):
    center, r, rms = fit_circle(arc(cx, cy, radius, arc_deg, 0.0, seed))
    assert r == pytest.approx(radius, abs=1e-6)
    np.testing.assert_allclose(center, [cx, cy], atol=1e-6)
    assert rms < 1e-6


@settings(max_examples=50, deadline=None)
@given(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(0.02, 0.1), st.floats(90, 360),
       st.integers(0, 10**6))
def test_circle_fit_on_noisy_half_views(cx, cy, radius, arc_deg, seed):
    """0.5 mm noise over a quarter circle or more: the radius within 1.5 mm."""
    center, r, rms = fit_circle(arc(cx, cy, radius, arc_deg, 0.0005, seed))
    assert r == pytest.approx(radius, abs=0.0015)
    assert rms < 0.001


def box_scene(size, yaw=0.35):
    T = look_at([0.05, -0.55, 0.55], [0.0, 0.0, 0.0])
    return TabletopScene(T, [SceneObject("box", (0.0, 0.0), size, yaw)])


def test_width_feasibility_comes_before_uncertainty():
    """A 120 x 200 mm box: a 150 mm gripper must close across the 120 mm side."""
    frame = render(box_scene((0.12, 0.20, 0.08)), rng=np.random.default_rng(1))
    scene = perceive(frame)
    assert len(scene.objects) == 1
    grasp = scene.objects[0].grasp
    assert grasp.feasible and grasp.width == pytest.approx(0.12, abs=0.003)
    # With no width limit the least-uncertain face decides: the fingers close onto the
    # best-seen face, 200 mm apart.
    free = perceive(frame, PerceptionParams(grasp=GraspParams(max_width=10.0)))
    least_uncertain = free.objects[0].grasp
    assert least_uncertain.sigma_g <= grasp.sigma_g
    assert least_uncertain.width == pytest.approx(0.20, abs=0.003)


def test_too_wide_objects_are_marked_infeasible():
    frame = render(box_scene((0.16, 0.20, 0.06)), noise=NOISELESS)
    grasp = perceive(frame).objects[0].grasp
    assert not grasp.feasible and grasp.width > 0.15
