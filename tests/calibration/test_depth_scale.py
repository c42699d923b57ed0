"""The depth scale from commanded displacements (calibration.sensor.fit_depth_scale)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from calibration.sensor import DegenerateSensorDataError, fit_depth_scale


def _track(scale=1.015, n=7, step=-0.02, noise=0.0, seed=0, offset=0.0):
    """Depth-only points of a vertical track seen by a camera with a depth scale (and
    offset): true points P_i, measured = ray_i * (scale z_i + offset)."""
    rng = np.random.default_rng(seed)
    direction = np.array([0.0, 0.49, 0.87])
    direction /= np.linalg.norm(direction)
    t = step * np.arange(n)
    true = np.array([-0.24, -0.05, 0.65]) + np.outer(t, direction)
    rays = true / true[:, 2:3]
    measured = rays * (scale * true[:, 2:3] + offset) + rng.normal(0, noise, true.shape)
    return measured, t


def test_exact_track_gives_the_scale_and_zero_std():
    measured, t = _track(1.0173)
    fit = fit_depth_scale(measured, t)
    assert fit.scale == pytest.approx(1.0173, abs=1e-12)
    assert fit.std < 1e-9 and fit.n == 7 and fit.rejected == 0


def test_exact_3d_steps_give_the_scale():
    rng = np.random.default_rng(1)
    commanded = rng.uniform(-0.05, 0.05, (18, 3))
    rotation = Rotation.from_rotvec([0.3, -1.2, 0.4]).as_matrix()
    measured = 0.987 * (commanded @ rotation.T + [0.1, 0.0, 0.8])
    fit = fit_depth_scale(measured, commanded)
    assert fit.scale == pytest.approx(0.987, abs=1e-12) and fit.std < 1e-9


def test_std_matches_the_spread_of_repeated_fits():
    fits = [fit_depth_scale(*_track(1.01, noise=0.0004, seed=seed)) for seed in range(300)]
    scales = np.array([f.scale for f in fits])
    stds = np.array([f.std for f in fits])
    assert abs(scales.mean() - 1.01) < 3 * scales.std() / math.sqrt(len(scales))
    assert np.median(stds) == pytest.approx(scales.std(), rel=0.2)


def test_an_outlying_point_is_dropped():
    measured, t = _track(1.02, noise=0.0003, seed=3)
    measured[-1] += [0.01, -0.003, 0.0]            # the marker half hidden, a lost step
    fit = fit_depth_scale(measured, t)
    assert fit.rejected == 1 and fit.scale == pytest.approx(1.02, abs=0.01)
    assert fit_depth_scale(measured, t, reject=False).rejected == 0


def test_the_offset_is_found_exactly_but_is_poorly_determined_on_a_track():
    measured, t = _track(1.015, offset=0.01)
    exact = fit_depth_scale(measured, t, with_offset=True)
    assert exact.scale == pytest.approx(1.015, abs=1e-9)
    assert exact.offset == pytest.approx(0.01, abs=1e-9)
    noisy = fit_depth_scale(*_track(1.015, noise=0.0004, seed=5), with_offset=True)
    plain = fit_depth_scale(*_track(1.015, noise=0.0004, seed=5))
    # Displacements see an offset only through the rays' change along 12 cm: its error
    # is tens of mm and it inflates the scale's error several times: not worth fitting.
    assert noisy.offset_std > 0.02 and noisy.std > 3 * plain.std


def test_too_few_or_unspread_points_are_refused():
    measured, t = _track(n=3)
    with pytest.raises(DegenerateSensorDataError):
        fit_depth_scale(measured, t)
    measured, t = _track(n=6)
    with pytest.raises(DegenerateSensorDataError):
        fit_depth_scale(measured, np.zeros(6))


@settings(max_examples=40, deadline=None)
@given(st.floats(0.5, 2.0), st.integers(0, 10_000), st.booleans())
def test_scaling_the_measured_points_scales_the_fit(c, seed, three_d):
    rng = np.random.default_rng(seed)
    if three_d:
        commanded = rng.uniform(-0.05, 0.05, (12, 3))
        measured = commanded @ Rotation.random(random_state=seed).as_matrix().T + [0, 0, 0.8]
        measured += rng.normal(0, 0.0005, measured.shape)
    else:
        measured, commanded = _track(noise=0.0005, seed=seed)
    base = fit_depth_scale(measured, commanded, reject=False)
    scaled = fit_depth_scale(c * measured, commanded, reject=False)
    assert scaled.scale == pytest.approx(c * base.scale, rel=1e-9)
    assert scaled.std == pytest.approx(c * base.std, rel=1e-6)
