"""``record --camera sim --board``: ChArUco views of the simulated camera, which
calibrate-camera turns back into the camera's true intrinsics and distortion."""

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.lens import BoardSpec, calibrate_lens, detect_views
from drivers.rigs import load_rig
from drivers.sim import ErrorProfile
from drivers.sim.board import CharucoSpec, record_board
from drivers.sim.profile import LENS_DISTORTION
from pointgrasp.cli.calibrate_camera import image_paths, read_images

REPO = Path(__file__).resolve().parents[2]
SPEC = CharucoSpec(5, 7, 0.035, 0.026, "DICT_6X6_250")
LENS = replace(ErrorProfile.realistic(), lens_distortion=LENS_DISTORTION)


def calibrate(folder: Path):
    images = read_images(image_paths([str(folder)]))
    detection = detect_views(images, BoardSpec(SPEC.cols, SPEC.rows, SPEC.square, SPEC.marker,
                                               SPEC.dictionary))
    return detection, calibrate_lens(detection.views, detection.image_size)


@pytest.mark.parametrize("seed", [3, 11])
def test_calibrate_camera_recovers_the_drawn_lens(tmp_path, seed):
    truth = record_board(tmp_path, load_rig("vicra"), seed, 16, SPEC, LENS)
    camera = truth["camera"]
    assert len(camera["distortion"]) == 5 and camera["distortion"][0] != 0.0
    detection, result = calibrate(tmp_path)
    assert len(detection.views) == 16 and not detection.skipped
    assert result.fx == pytest.approx(camera["fx"], rel=0.005)
    assert result.fy == pytest.approx(camera["fy"], rel=0.005)
    assert result.distortion[0] == pytest.approx(camera["distortion"][0], abs=0.02)
    assert abs(result.cx - camera["cx"]) < 3 and abs(result.cy - camera["cy"]) < 3
    assert result.rms_px < 0.3 and not result.warnings
    # The nominal camera is what the dataset says, as a device's factory file would.
    nominal = json.loads((tmp_path / "camera.json").read_text())
    assert "distortion" not in nominal and nominal["fx"] != camera["fx"]


def test_the_views_are_where_their_truth_puts_the_board(tmp_path):
    truth = record_board(tmp_path, load_rig("vicra"), 5, 6, SPEC, LENS)
    c = truth["camera"]
    K = np.array([[c["fx"], 0.0, c["cx"]], [0.0, c["fy"], c["cy"]], [0.0, 0.0, 1.0]])
    board = SPEC.board()
    detector = cv2.aruco.CharucoDetector(board)
    tilts = []
    for frame_id, frame in truth["frames"].items():
        grey = cv2.imread(str(tmp_path / "color" / f"{frame_id}.png"), cv2.IMREAD_GRAYSCALE)
        corners, ids, _, _ = detector.detectBoard(grey)
        assert len(ids) >= 0.5 * (SPEC.cols - 1) * (SPEC.rows - 1)     # some beyond the image
        T = np.array(frame["T_cam_board"])
        projected, _ = cv2.projectPoints(board.getChessboardCorners()[ids.ravel()],
                                         cv2.Rodrigues(T[:3, :3])[0], T[:3, 3], K,
                                         np.array(c["distortion"]))
        error = np.linalg.norm(projected.reshape(-1, 2) - corners.reshape(-1, 2), axis=1)
        assert error.max() < 0.6
        tilts.append(np.degrees(np.arccos(abs(T[2, 2]))))
        depth = cv2.imread(str(tmp_path / "depth" / f"{frame_id}.png"), cv2.IMREAD_UNCHANGED)
        assert np.count_nonzero(depth) > 0.1 * depth.size
    assert max(tilts) <= 40.0


def test_record_board_from_the_command_line(tmp_path):
    out = tmp_path / "board"
    result = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "record", "--camera",
                             "sim", "--board", "5x7", "--frames", "3", "--seed", "2", "--out",
                             str(out), "--json"], capture_output=True, text=True, cwd=REPO)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["frames"] == 3
    truth = json.loads((out / "truth.json").read_text())
    assert truth["board"] == {"cols": 5, "rows": 7, "square": 0.035, "marker": 0.026,
                              "dictionary": "DICT_6X6_250"}
    assert sorted(truth["frames"]) == ["000000", "000001", "000002"]
    assert truth["camera"]["distortion"] == []       # the realistic profile: a pinhole lens
    for bad in (["--board", "1x7"], ["--board", "5x7", "--marker", "0.04"],
                ["--board", "5x7", "--dictionary", "DICT_NONE"],
                ["--board", "5x7", "--camera", "dataset:" + str(out)]):
        failed = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "record", "--out",
                                 str(tmp_path / "bad"), "--frames", "1", *bad],
                                capture_output=True, text=True, cwd=REPO)
        assert failed.returncode == 2, (bad, failed.stderr)
        assert len(failed.stderr.strip().splitlines()) == 1, failed.stderr
