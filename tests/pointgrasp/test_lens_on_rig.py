"""The lens measured on the rig: from board views on the simulated rig, from calibrate-camera's
camera.json on hardware (calibrate --lens), kept in the calibration file, applied by
--calibration."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calibration.store import CalibrationFileError, CalibrationRecord
from drivers.frames import Intrinsics
from drivers.sim import SimRig, load_rig
from pointgrasp.errors import UsageError
from pointgrasp.tasks.camera_correction import correction_from_record, load_correction
from pointgrasp.tasks.lens import lens_intrinsics, measure_sim_board, read_lens

REPO = Path(__file__).resolve().parents[2]
NOMINAL = Intrinsics(560.0, 560.0, 319.5, 239.5, 640, 480)
LENS = {"fx": 555.5, "fy": 556.5, "cx": 321.0, "cy": 238.0, "width": 640, "height": 480,
        "distortion": [-0.05, 0.01, 0.0, 0.0, 0.0]}


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pointgrasp.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def test_the_simulated_rig_measures_its_lens_and_depth_scale_from_board_views():
    sim = SimRig(load_rig("vicra"), seed=1, objects=0, targets=0)
    try:
        board = measure_sim_board(sim)
        lens = board.lens
        true = sim.true_intrinsics()
        nominal = sim.camera.intrinsics
        scale = board.depth_scale(sim.errors.depth_radial)
        true_scale = sim.errors.depth_scale
    finally:
        sim.close()
    assert abs(true_scale - 1) >= 0.01                    # the drawn error: 1-2 %
    assert abs(scale.scale / true_scale - 1) < 0.003 and scale.std >= 0.001
    assert scale.n >= 12
    # The drawn errors (up to 1 % and 3 px) against what the views recover.
    assert abs(nominal.fx / true.fx - 1) > 5e-3 or np.hypot(nominal.cx - true.cx,
                                                           nominal.cy - true.cy) >= 1
    assert abs(lens["fx"] / true.fx - 1) < 2e-3 and abs(lens["fy"] / true.fy - 1) < 2e-3
    assert np.hypot(lens["cx"] - true.cx, lens["cy"] - true.cy) < 1.0
    assert lens["views_used"] >= 10 and lens["rms_px"] < 0.5


def test_the_simulated_board_is_the_one_record_board_records():
    from pointgrasp.cli.record import BOARD_DEFAULTS
    from pointgrasp.tasks.lens import SIM_BOARD

    assert SIM_BOARD[2:] == BOARD_DEFAULTS      # one board for calibrate and record --board


def test_a_lens_fits_only_frames_of_its_size_and_holds_finite_values():
    k = lens_intrinsics(LENS, 640, 480)
    assert (k.fx, k.cy, k.distortion[0]) == (555.5, 238.0, -0.05)
    with pytest.raises(ValueError, match="640x480"):
        lens_intrinsics(LENS, 1280, 720)
    with pytest.raises(ValueError, match="non-finite"):
        lens_intrinsics({**LENS, "fx": float("nan")}, 640, 480)


def test_the_calibrations_lens_wins_over_the_nominal_camera():
    record = CalibrationRecord("vicra", {"width": 640, "height": 480, "fx": 560.0},
                               "least_squares", {"lens": LENS}, {}, {})
    correction = correction_from_record(record, NOMINAL)
    assert correction.intrinsics == lens_intrinsics(LENS, 640, 480)
    broken = CalibrationRecord("vicra", {"width": 640, "height": 480}, "least_squares",
                               {"lens": {**LENS, "fx": "wide"}}, {}, {})
    with pytest.raises(CalibrationFileError, match="malformed lens"):
        correction_from_record(broken, NOMINAL)


def test_a_calibrate_camera_file_is_a_lens(tmp_path):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps({**LENS, "depth_scale": 1000.0}))
    assert read_lens(path)["distortion"] == LENS["distortion"]
    assert load_correction(str(path), NOMINAL).intrinsics.fx == 555.5
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({key: LENS[key] for key in ("fx", "fy", "cx", "cy", "width",
                                                            "height")} | {"depth_scale": 1e3}))
    with pytest.raises(UsageError, match="no distortion"):
        read_lens(plain)
    with pytest.raises(UsageError, match="--lens"):
        read_lens(tmp_path / "absent.json")


def test_calibrate_keeps_the_given_lens_and_marker_applies_it(tmp_path):
    lens_file = tmp_path / "lens.json"
    lens_file.write_text(json.dumps({**LENS, "depth_scale": 1000.0}))
    out = tmp_path / "cal.json"
    done = run("calibrate", "--seed", "3", "--out", str(out), "--lens", str(lens_file),
               "--json")
    assert done.returncode == 0, done.stderr
    stored = json.loads(out.read_text())
    assert stored["result"]["lens"]["fx"] == 555.5
    assert stored["camera"]["fx"] != 555.5               # the nominal camera, as before
    assert json.loads(done.stdout)["lens"]["cx"] == 321.0
    bad = run("calibrate", "--seed", "3", "--out", str(tmp_path / "x.json"), "--lens",
              str(tmp_path / "absent.json"))
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.json").exists()
