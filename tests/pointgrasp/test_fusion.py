"""The fusion's weights with systematic terms, the depth scale in the calibration file and
``marker`` / ``perceive --calibration`` on a small simulated dataset."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from calibration.store import CalibrationRecord, read_calibration, write_calibration
from drivers.frames import Intrinsics
from drivers.rigs import load_rig
from drivers.sim.record import record_sim
from pointgrasp.markers.detection import DEPTH_SCALE_PRIOR, MarkerDetector, MarkerNoise
from pointgrasp.tasks.calibrate import corrected_camera
from pointgrasp.tasks.camera_correction import correction_from_record, load_correction

REPO = Path(__file__).resolve().parents[2]
QUIET = MarkerNoise(depth_sigma_0=0.0, depth_sigma_quadratic=0.0, depth_floor=0.0,
                    depth_scale_std=0.0)


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pointgrasp.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two frames of the simulated vicra (seed 0) and a calibration of its depth."""
    root = tmp_path_factory.mktemp("fusion")
    truth = record_sim(root / "ds", load_rig("vicra"), 0, 2, targets=2)
    cal = root / "cal.json"
    camera = {key: truth["camera"][key] for key in ("width", "height")}
    write_calibration(cal, CalibrationRecord("vicra", camera, "least_squares", {
        "depth_bend": 0.003, "depth_scale": truth["errors"]["depth_scale"],
        "depth_scale_std": 0.001}, {}, {}))
    return root / "ds", cal, truth


def _measure(frame, noise):
    return MarkerDetector("DICT_4X4_50", 0.05, sizes={0: 0.04}, noise=noise).measure(frame)


def test_with_no_depth_error_the_fused_z_is_depths(dataset):
    from drivers.dataset import DatasetCamera

    frame = DatasetCamera(dataset[0]).load("000000")
    for m in _measure(frame, QUIET).markers.values():
        assert m.position[2] == pytest.approx(m.depth_z, abs=1e-9)


def test_with_a_large_scale_prior_the_fused_z_stays_at_arucos(dataset):
    from drivers.dataset import DatasetCamera

    frame = DatasetCamera(dataset[0]).load("000000")
    for m in _measure(frame, MarkerNoise(depth_scale_std=0.5)).markers.values():
        assert abs(m.position[2] - m.position_rgb[2]) < 0.02 * abs(m.depth_z - m.position_rgb[2])


def test_the_sigmas_hold_the_systematic_terms():
    assert MarkerNoise().depth_scale_std == 0.0 and MarkerNoise().size_std == 0.0
    noise = MarkerNoise().with_priors()
    assert noise.depth_scale_std == DEPTH_SCALE_PRIOR
    assert noise.sigma_depth(1.0, 10_000) >= 0.02
    assert noise.sigma_rgb(1.0, 550.0, 0.05) >= 0.015
    assert replace(noise, size_std=0.0).sigma_rgb(1.0, 550.0, 0.05) == pytest.approx(
        0.3 / (550 * 0.05))


def test_the_depth_scale_round_trips_through_the_calibration_file(tmp_path):
    record = CalibrationRecord("vicra", {"width": 4, "height": 3}, "least_squares",
                               {"depth_bend": 0.0, "depth_scale": 1.0123,
                                "depth_scale_std": 0.0031}, {}, {})
    write_calibration(tmp_path / "c.json", record)
    back = read_calibration(tmp_path / "c.json")
    assert back.result["depth_scale"] == 1.0123 and back.result["depth_scale_std"] == 0.0031
    k = Intrinsics(5.0, 5.0, 1.5, 1.0, 4, 3)
    correction = correction_from_record(back, k)
    assert correction.depth_scale == 1.0123 and correction.noise().depth_scale_std == 0.0031
    # A scale without its std (an older Dobot file's hand-eye scale) is not applied.
    old = replace(back, result={"depth_scale": 1.05})
    assert correction_from_record(old, k).depth_scale == 1.0
    assert correction_from_record(old, k).noise().depth_scale_std == 0.02    # the prior
    camera = SimpleNamespace(intrinsics=k)
    assert corrected_camera(camera, old) is camera                  # nothing to correct


def test_the_correction_divides_depth_and_takes_the_files_lens(dataset):
    from drivers.dataset import DatasetCamera

    camera = DatasetCamera(dataset[0])
    frame = camera.load("000000")
    correction = load_correction(str(dataset[1]), camera.intrinsics)
    corrected = correction.apply(frame)
    centre = frame.depth[240, 320]
    assert corrected.depth[240, 320] == pytest.approx(centre / correction.depth_scale, rel=1e-3)
    record = read_calibration(dataset[1])
    record.camera = {**record.camera, "fx": 500.0, "fy": 501.0, "cx": 320.0, "cy": 240.0,
                     "distortion": [-0.1, 0.01, 0.0, 0.0, 0.0]}
    lens = correction_from_record(record, camera.intrinsics).apply(frame).intrinsics
    assert lens.fx == 500.0 and lens.distortion[0] == -0.1


def test_marker_and_perceive_apply_the_calibration(dataset):
    path, cal, truth = dataset
    measured = {}
    for option in ([], ["--calibration", str(cal)]):
        result = run("marker", str(path), "--id", "0", "--size", "0.04", "--json", *option)
        assert result.returncode == 0, result.stderr
        measured[bool(option)] = {f["id"]: f["markers"][0]
                                  for f in json.loads(result.stdout)["frames"] if f["markers"]}
    assert measured[True].keys() == measured[False].keys() and measured[True]
    scale = truth["errors"]["depth_scale"]
    for frame_id, m in measured[True].items():
        # The depth divided by the file's scale, and the fused centre held by it.
        assert m["depth_z"] == pytest.approx(measured[False][frame_id]["depth_z"] / scale,
                                             rel=2e-3)
        centre = next(t["center"] for t in truth["frames"][frame_id]["markers"]
                      if t["id"] == 0)
        assert np.linalg.norm(np.subtract(m["position"], centre)) < 0.004
    plain = json.loads(run("perceive", str(path), "--json").stdout)["frames"][0]["plane"]
    result = run("perceive", str(path), "--json", "--calibration", str(cal))
    assert result.returncode == 0, result.stderr
    fixed = json.loads(result.stdout)["frames"][0]["plane"]
    true_offset = truth["frames"]["000000"]["plane"]["offset"]
    assert abs(fixed["offset"] - true_offset) < abs(plain["offset"] - true_offset)
    # A camera.json is taken for calibrate-camera's lens: a dataset's has none to give.
    other = run("marker", str(path), "--calibration", str(path / "camera.json"))
    assert other.returncode == 2 and "no distortion in it" in other.stderr
    assert len(other.stderr.strip().splitlines()) == 1
    garbage = path / "garbage.json"
    garbage.write_text("[1, 2")
    bad = run("marker", str(path), "--calibration", str(garbage))
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1


def test_the_fusion_experiment_beats_aruco_alone():
    from pointgrasp.apps.experiments.fusion import fusion_experiment

    report = fusion_experiment(seeds=(0,), frames=2, targets=2)
    assert report["markers"] >= 4
    assert report["fused_median_mm"] < 0.5 * report["rgb_median_mm"]
    assert report["seeds"][0]["depth_scale_std"] < 0.006
