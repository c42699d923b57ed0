"""``batch --markers``: the markers of every frame, as ``pointgrasp marker`` measures them."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from calibration.store import CalibrationRecord, write_calibration
from pointgrasp.apps.batch import BatchSettings, MarkerOptions, run_batch

REPO = Path(__file__).resolve().parents[2]
PERCEPTION_KEYS = {"id", "plane", "objects", "timing_ms"}


def pointgrasp(*args):
    return subprocess.run([sys.executable, "-m", "pointgrasp.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=REPO, timeout=300)


def frame_docs(out: Path) -> dict:
    return {p.stem: json.loads(p.read_text()) for p in (out / "frames").glob("[!.]*.json")}


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """Two simulated frames with the arm's marker (id 0, 40 mm) and two target markers
    (50 mm), and a calibration file with a depth scale, bend and lens."""
    root = tmp_path_factory.mktemp("capture")
    recorded = pointgrasp("record", "--camera", "sim", "--profile", "ideal", "--seed", "4",
                          "--frames", "2", "--targets", "2", "--out", root / "sim")
    assert recorded.returncode == 0, recorded.stderr
    camera = json.loads((root / "sim" / "camera.json").read_text())
    lens = {k: camera[k] for k in ("width", "height", "fx", "fy", "cx", "cy")}
    write_calibration(root / "cal.json", CalibrationRecord(
        "vicra", {**lens, "fx": camera["fx"] * 1.002, "distortion": [0.01, 0, 0, 0, 0]},
        "least_squares", {"depth_bend": 0.002, "depth_scale": 1.015, "depth_scale_std": 0.002}))
    return root / "sim", root / "cal.json"


def _marker_json(dataset, *options):
    result = pointgrasp("marker", dataset, "--json", *options)
    assert result.returncode == 0, result.stderr
    return {f["id"]: f for f in json.loads(result.stdout)["frames"]}


@pytest.mark.parametrize("options", [("--size", "0.04"),
                                     ("--dictionary", "DICT_4X4_50", "--size", "0.05",
                                      "--refine", "subpix")])
def test_batch_markers_are_the_marker_commands(capture, tmp_path, options):
    dataset, _ = capture
    out = tmp_path / "out"
    result = pointgrasp("batch", dataset, "--out", out, "--workers", "1", "--markers", *options)
    assert result.returncode == 0, result.stderr
    docs, expected = frame_docs(out), _marker_json(dataset, *options)
    assert sorted(docs) == sorted(expected) == ["000000", "000001"]
    for key, doc in docs.items():
        assert set(doc) == PERCEPTION_KEYS | {"markers", "markers_rejected"}
        assert doc["markers"] == expected[key]["markers"]                  # exactly
        assert doc["markers_rejected"] == expected[key]["rejected"]
        assert sorted(m["id"] for m in doc["markers"]) == [0, 1, 2]
    if options == ("--size", "0.04"):      # the arm's marker is where truth says (as marker's)
        truth = json.loads((dataset / "truth.json").read_text())["frames"]
        for key, doc in docs.items():
            arm = next(m for m in truth[key]["markers"] if m["id"] == 0)
            found = next(m for m in doc["markers"] if m["id"] == 0)
            assert np.linalg.norm(np.subtract(found["position"], arm["center"])) < 0.006
    else:                                  # the options reached the detector
        assert docs["000000"]["markers"] != _marker_json(dataset)["000000"]["markers"]
    with open(out / "summary.csv") as handle:
        rows = {r["id"]: r for r in csv.DictReader(handle)}
    assert {k: int(r["markers"]) for k, r in rows.items()} == {k: 3 for k in docs}
    assert pq.read_table(out / "summary.parquet").column("markers").to_pylist() == [3, 3]


def test_the_calibration_corrects_perception_and_markers_alike(capture, tmp_path):
    dataset, cal = capture
    out = tmp_path / "out"
    result = pointgrasp("batch", dataset, "--out", out, "--workers", "1", "--markers",
                        "--size", "0.04", "--calibration", cal)
    assert result.returncode == 0, result.stderr
    docs = frame_docs(out)
    markers = _marker_json(dataset, "--size", "0.04", "--calibration", cal)
    perceived = pointgrasp("perceive", dataset, "--json", "--calibration", cal)
    assert perceived.returncode == 0, perceived.stderr
    scenes = {f["id"]: f for f in json.loads(perceived.stdout)["frames"]}
    plain = _marker_json(dataset, "--size", "0.04")
    for key, doc in docs.items():
        assert doc["markers"] == markers[key]["markers"]
        scene = {k: v for k, v in doc.items() if k not in ("markers", "markers_rejected")}
        scene.pop("timing_ms")
        scenes[key].pop("timing_ms")
        assert scene == scenes[key]
        # The correction did something: the depth scale moved the fused depth.
        assert doc["markers"][0]["depth_z"] != plain[key]["markers"][0]["depth_z"]
    assert json.loads((out / "batch.json").read_text())["calibration"]["depth_scale"] == 1.015


def test_without_markers_there_are_none(capture, tmp_path):
    dataset, _ = capture
    out = tmp_path / "out"
    result = pointgrasp("batch", dataset, "--out", out, "--workers", "1")
    assert result.returncode == 0, result.stderr
    assert all(set(doc) == PERCEPTION_KEYS for doc in frame_docs(out).values())
    with open(out / "summary.csv") as handle:
        assert "markers" not in next(csv.reader(handle))
    assert "markers" not in json.loads((out / "batch.json").read_text())


@pytest.mark.parametrize("args, says", [
    (["--markers", "--dictionary", "DICT_NOPE"], "unknown ArUco dictionary"),
    (["--markers", "--size", "-0.04"], "--size"),
    (["--markers", "--size", "0"], "--size"),
    (["--markers", "--size", "four"], "--size"),
    (["--markers", "--refine", "pattern"], "--refine"),
    (["--size", "0.05"], "add --markers"),
    (["--markers", "--calibration", "missing.json"], "no such calibration file"),
])
def test_bad_marker_options_exit_2_with_one_line(capture, tmp_path, args, says):
    dataset, _ = capture
    result = pointgrasp("batch", dataset, "--out", tmp_path / "out", *args)
    assert result.returncode == 2, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and says in result.stderr
    assert not (tmp_path / "out").exists()                 # refused before any output


def test_a_rerun_with_other_marker_options_is_refused(capture, tmp_path):
    dataset, cal = capture
    out = tmp_path / "out"
    first = pointgrasp("batch", dataset, "--out", out, "--markers", "--workers", "1", "--json")
    assert first.returncode == 0, first.stderr
    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "frames").iterdir()}
    for args, differing in ([["--markers", "--size", "0.05"], "other markers"],
                            [["--markers", "--refine", "none"], "other markers"],
                            [[], "other markers"],
                            [["--markers", "--calibration", cal], "other calibration"]):
        again = pointgrasp("batch", dataset, "--out", out, "--workers", "1", *args)
        assert again.returncode == 2 and differing in again.stderr, (args, again.stderr)
    same = pointgrasp("batch", dataset, "--out", out, "--markers", "--workers", "1", "--json")
    assert same.returncode == 0 and json.loads(same.stdout)["skipped"] == 2
    assert {p.name: p.stat().st_mtime_ns for p in (out / "frames").iterdir()} == stamps
    # A frame file from before markers were measured is redone, not taken as done.
    doc = json.loads((out / "frames" / "000001.json").read_text())
    del doc["markers"], doc["markers_rejected"]
    (out / "frames" / "000001.json").write_text(json.dumps(doc))
    redo = pointgrasp("batch", dataset, "--out", out, "--markers", "--workers", "1", "--json")
    assert (json.loads(redo.stdout)["processed"], json.loads(redo.stdout)["skipped"]) == (1, 1)
    assert "markers" in json.loads((out / "frames" / "000001.json").read_text())


def test_a_run_without_markers_refuses_to_add_them(capture, tmp_path):
    dataset, _ = capture
    out = tmp_path / "out"
    assert pointgrasp("batch", dataset, "--out", out, "--workers", "1").returncode == 0
    again = pointgrasp("batch", dataset, "--out", out, "--workers", "1", "--markers")
    assert again.returncode == 2 and "other markers" in again.stderr


def test_ray_measures_the_same_markers(capture, tmp_path):
    pytest.importorskip("ray")
    dataset, cal = capture
    settings = BatchSettings(markers=MarkerOptions(size=0.04))
    local = run_batch([dataset], tmp_path / "local", workers=1, settings=settings,
                      calibration=cal, progress=False)
    remote = run_batch([dataset], tmp_path / "ray", workers=1, executor="ray",
                       settings=settings, calibration=cal, progress=False)
    assert local.processed == remote.processed == 2
    a, b = frame_docs(tmp_path / "local"), frame_docs(tmp_path / "ray")
    for docs in (a, b):
        for doc in docs.values():
            doc.pop("timing_ms")
    assert a == b and all(len(doc["markers"]) == 3 for doc in a.values())
