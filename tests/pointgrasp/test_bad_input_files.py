"""Hostile files through the commands: deep nesting, huge integers, file names that are
not UTF-8. Each is bad input: exit 2 (or one failed frame) with one line, never a
traceback or a crash."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from drivers.frames import Intrinsics
from pointgrasp.cli import main
from tests.conftest import write_synthetic_dataset

REPO = Path(__file__).resolve().parents[2]
SMALL = Intrinsics.from_fov(320, 240, 60.0)
DEEP_JSON = "[" * 100_000 + "]" * 100_000
HUGE_INTEGER = "9" * 5000


def one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    assert "Traceback" not in stderr
    return lines[0]


@pytest.fixture
def small_dataset(tmp_path):
    root = tmp_path / "ds"
    write_synthetic_dataset(root, frames=1, seed=3, intrinsics=SMALL)
    return root


@pytest.mark.parametrize("text, reason", [
    (DEEP_JSON, "nested deeper than 64 levels"),
    ('{"a":' * 100_000 + "1" + "}" * 100_000, "nested deeper than 64 levels"),
    ('{"width": ' + HUGE_INTEGER + "}", "5000 digits"),
    ('{"width": NaN}', "not finite"),
])
def test_perceive_refuses_a_hostile_camera_json(small_dataset, capsys, text, reason):
    (small_dataset / "camera.json").write_text(text)
    assert main(["perceive", str(small_dataset)]) == 2
    line = one_line(capsys.readouterr().err)
    assert "camera.json" in line and reason in line


@pytest.mark.parametrize("text, reason", [
    (DEEP_JSON, "nested deeper than 64 levels"),
    ('{"format": "pointgrasp-calibration", "version": ' + HUGE_INTEGER + "}", "5000 digits"),
])
def test_calibrate_and_run_refuse_a_hostile_calibration_file(tmp_path, capsys, text, reason):
    path = tmp_path / "cal.json"
    path.write_text(text)
    assert main(["calibrate", "--out", str(path)]) == 2
    assert reason in one_line(capsys.readouterr().err)
    assert main(["run", "--calibration", str(path), "--out", str(tmp_path / "run"),
                 "--quiet"]) == 2
    assert reason in one_line(capsys.readouterr().err)
    assert path.read_text() == text                  # not replaced


@pytest.mark.parametrize("text, reason", [
    ("[" * 100_000 + "]" * 100_000, "nested deeper than 64 levels"),
    ("".join("  " * i + "-\n" for i in range(2000)), "nested deeper than 64 levels"),
    ("kind: " + HUGE_INTEGER + "\n", "5000 characters"),
    ("kind: 2001-13-45\n", "month must be in 1..12"),
    ("a: &a [*a]\n", "refers to itself"),
])
def test_a_hostile_rig_file_is_refused(tmp_path, capsys, text, reason):
    path = tmp_path / "rig.yaml"
    path.write_text(text)
    assert main(["calibrate", "--rig", f"sim:{path}", "--out", str(tmp_path / "c.json")]) == 2
    line = one_line(capsys.readouterr().err)
    assert "rig.yaml" in line and reason in line
    assert not (tmp_path / "c.json").exists()


def add_frame_with_bytes_name(root: Path, source_id: str = "000000") -> None:
    """A copy of a frame whose file names are the single byte 0xff: not UTF-8."""
    for folder in ("color", "depth"):
        data = (root / folder / f"{source_id}.png").read_bytes()
        fd = os.open(os.fsencode(root / folder) + b"/\xff.png", os.O_WRONLY | os.O_CREAT, 0o644)
        try:
            os.write(fd, data)
        finally:
            os.close(fd)


def run_command(*args):
    # In a subprocess: the defect this guards against was a segmentation fault.
    return subprocess.run([sys.executable, "-m", "pointgrasp.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO, timeout=300)


def test_perceive_reports_a_frame_whose_name_is_not_utf8_and_does_the_others(small_dataset):
    add_frame_with_bytes_name(small_dataset)
    result = run_command("perceive", small_dataset)
    assert result.returncode == 2, result.stderr
    line = one_line(result.stderr)
    assert "frame \\xff skipped" in line and "not valid UTF-8" in line
    frames = [line for line in result.stdout.splitlines() if line.startswith("frame ")]
    assert len(frames) == 1 and frames[0].startswith("frame 000000: plane")


def test_batch_reports_a_frame_whose_name_is_not_utf8_and_does_the_others(small_dataset,
                                                                          tmp_path):
    add_frame_with_bytes_name(small_dataset)
    # A second dataset whose folder name is not UTF-8: its frame keys go to CSV and JSON.
    other = Path(os.fsdecode(os.fsencode(tmp_path) + b"/other\xfe"))
    shutil.copytree(small_dataset, other)
    out = tmp_path / "out"
    result = run_command("batch", small_dataset, other, "--out", out, "--workers", "1")
    assert result.returncode == 1, result.stderr
    assert "Traceback" not in result.stderr
    failures = [json.loads(line) for line in (out / "failures.jsonl").read_text().splitlines()]
    assert sorted(f["id"] for f in failures) == ["ds/\\xff", "other\\xfe/\\xff"]
    assert all("not valid UTF-8" in f["reason"] for f in failures)
    done = sorted(p.relative_to(out / "frames").as_posix()
                  for p in (out / "frames").rglob("[!.]*.json"))
    assert done == ["ds/000000.json", "other\\xfe/000000.json"]
    assert "other\\xfe/000000" in (out / "summary.csv").read_text()
