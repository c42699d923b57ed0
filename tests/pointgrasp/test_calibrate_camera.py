"""``pointgrasp calibrate-camera`` on real photos, its exit codes, and ``pointgrasp board``."""

from __future__ import annotations

import json
import re
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.lens import BoardSpec
from pointgrasp.cli import main
from tests.conftest import realdata

REAL_BOARD = ["--charuco", "5x7", "--square", "0.036195", "--marker", "0.018256",
              "--dictionary", "DICT_6X6_250"]
SET_FX, SET_FY = 1352.0, 1356.1          # the set's own calibration (cal_data.yaml)


def run(argv: list[str], capsys) -> tuple[int, str, str]:
    code = main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def real_images() -> Path:
    return realdata("charuco-eye-to-hand") / "images"


def test_real_photos_meet_the_targets(real_images, tmp_path, capsys):
    out = tmp_path / "camera.json"
    # The set's folder: its images/ folder is found.
    code, stdout, _ = run(["calibrate-camera", str(real_images.parent), *REAL_BOARD, "--json",
                           "--out", str(out)], capsys)
    assert code == 0
    result = json.loads(stdout)
    assert result["fx"] == pytest.approx(SET_FX, rel=0.01)
    assert result["fy"] == pytest.approx(SET_FY, rel=0.01)
    assert -0.25 <= result["distortion"][0] <= -0.05
    assert result["rms_px"] <= 0.6
    assert (result["width"], result["height"]) == (1600, 1200)
    assert result["views_used"] + result["views_rejected"] == 10 and not result["skipped"]
    assert set(result["std"]) >= {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"}
    written = json.loads(out.read_text())
    assert written["depth_scale"] == 1000.0
    assert written["fx"] == result["fx"] and written["distortion"] == result["distortion"]
    assert set(written) == {"width", "height", "fx", "fy", "cx", "cy", "depth_scale",
                            "distortion"}


def test_an_existing_depth_scale_is_kept(real_images, tmp_path, capsys):
    (tmp_path / "camera.json").write_text(json.dumps(
        {"width": 640, "height": 480, "fx": 500, "fy": 500, "cx": 320, "cy": 240,
         "depth_scale": 5000}))
    images = [str(real_images / f"{i}.png") for i in (0, 1, 3, 5, 6, 8)]
    code, stdout, _ = run(["calibrate-camera", *images, *REAL_BOARD, "--out", str(tmp_path)],
                          capsys)
    assert code == 0 and "wrote" in stdout and "RMS" in stdout
    written = json.loads((tmp_path / "camera.json").read_text())
    assert written["depth_scale"] == 5000 and written["width"] == 1600


def one_line_error(code: int, stderr: str) -> str:
    assert code == 2
    assert len(stderr.strip().splitlines()) == 1 and "Traceback" not in stderr
    return stderr


def test_bad_input_exits_2_with_one_line(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    garbage = tmp_path / "garbage.png"
    garbage.write_bytes(b"not an image")
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((60, 80), 200, np.uint8))
    cases = {
        "no images": [str(empty), *REAL_BOARD],
        "no such file": [str(tmp_path / "absent"), *REAL_BOARD],
        "not a readable image": [str(garbage), *REAL_BOARD],
        "expected COLSxROWS": [str(blank), "--charuco", "5by7", *REAL_BOARD[2:]],
        "2 to 100": [str(blank), "--chessboard", "1x7", "--square", "0.02"],
        "needs --marker": [str(blank), "--charuco", "5x7", "--square", "0.03"],
        "unknown ArUco dictionary": [str(blank), *REAL_BOARD[:-1], "DICT_NOPE"],
        "0 views": [str(blank), *REAL_BOARD],
    }
    for reason, argv in cases.items():
        code, _, stderr = run(["calibrate-camera", *argv], capsys)
        assert reason in one_line_error(code, stderr), reason


def test_too_few_real_views_exit_2(real_images, capsys):
    images = [str(real_images / name) for name in ("0.png", "1.png")]
    code, _, stderr = run(["calibrate-camera", *images, *REAL_BOARD], capsys)
    assert "2 views" in one_line_error(code, stderr)


def test_board_png_is_detected_whole(tmp_path, capsys):
    out = tmp_path / "board.png"
    code, stdout, _ = run(["board", *REAL_BOARD, "--out", str(out), "--dpi", "150"], capsys)
    assert code == 0 and "print at 100 %" in stdout
    image = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    spec = BoardSpec(5, 7, 0.036195, 0.018256, "DICT_6X6_250")
    corners, ids, _, _ = cv2.aruco.CharucoDetector(spec.charuco_board()).detectBoard(image)
    assert ids is not None and sorted(ids.ravel()) == list(range(spec.inner_corners))
    # A square is round(36.195 mm at 150 dpi) = 214 px, and the PNG says so (pHYs).
    square_px = round(0.036195 / 0.0254 * 150)
    assert image.shape[1] == 5 * square_px + 2 * round(0.015 * square_px / 0.036195)
    data = out.read_bytes()
    at = data.index(b"pHYs")
    ppm = int.from_bytes(data[at + 4:at + 8], "big")
    assert ppm == round(square_px / 0.036195) and data[at + 12] == 1


def test_board_pdf_page_is_true_to_scale(tmp_path, capsys):
    out = tmp_path / "board.pdf"
    code, _, _ = run(["board", *REAL_BOARD, "--out", str(out)], capsys)
    assert code == 0
    data = out.read_bytes()
    assert data.startswith(b"%PDF-1.4") and data.rstrip().endswith(b"%%EOF")
    box = re.search(rb"/MediaBox \[0 0 ([\d.]+) ([\d.]+)\]", data)
    width_pt, height_pt = float(box[1]), float(box[2])
    margin = 0.015
    assert width_pt == pytest.approx((5 * 0.036195 + 2 * margin) / 0.0254 * 72, abs=0.5)
    # The height adds the caption band (6 mm) to the board and its margins.
    assert height_pt == pytest.approx((7 * 0.036195 + 2 * margin + 0.006) / 0.0254 * 72,
                                      abs=0.5)
    # The cross-reference table points at each object, and the image is whole.
    xref = int(re.search(rb"startxref\n(\d+)", data)[1])
    offsets = [int(line[:10]) for line in data[xref:].split(b"\n")[3:8]]
    for number, offset in enumerate(offsets, start=1):
        assert data[offset:].startswith(b"%d 0 obj" % number)
    size = re.search(rb"/Width (\d+) /Height (\d+)", data)
    start = data.index(b"stream\n", data.index(b"/Subtype /Image")) + len(b"stream\n")
    pixels = zlib.decompressobj().decompress(data[start:])
    assert len(pixels) == int(size[1]) * int(size[2])


def test_board_bad_options_exit_2(tmp_path, capsys):
    cases = {
        ".png or .pdf": [*REAL_BOARD, "--out", str(tmp_path / "board.svg")],
        "too low": [*REAL_BOARD, "--out", str(tmp_path / "b.png"), "--dpi", "20"],
        "smaller than the square": ["--charuco", "5x7", "--square", "0.02", "--marker",
                                    "0.03", "--dictionary", "DICT_6X6_250",
                                    "--out", str(tmp_path / "b.png")],
    }
    for reason, argv in cases.items():
        code, _, stderr = run(["board", *argv], capsys)
        assert reason in one_line_error(code, stderr), reason
