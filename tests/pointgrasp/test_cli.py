"""The ``pointgrasp`` command, run as a user would: a separate process."""

import json
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from tests.conftest import write_synthetic_dataset


def run(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "pointgrasp.cli", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def assert_one_line_error(result):
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    return lines[0]


def test_perceive_json(synthetic_dataset, tmp_path):
    result = run("perceive", synthetic_dataset, "--json", "--overlay", tmp_path / "overlay")
    assert result.returncode == 0, result.stderr
    doc = json.loads(result.stdout)
    truth = json.loads((synthetic_dataset / "truth.json").read_text())["frames"]
    assert [f["id"] for f in doc["frames"]] == sorted(truth)
    for frame in doc["frames"]:
        assert len(frame["objects"]) == len(truth[frame["id"]]["objects"])
        overlay = cv2.imread(str(tmp_path / "overlay" / f"{frame['id']}.png"))
        assert overlay.shape == (480, 640, 3)


def test_perceive_text_output(synthetic_dataset):
    result = run("perceive", synthetic_dataset)
    assert result.returncode == 0
    assert "frame 000000: plane" in result.stdout and "grasp width" in result.stdout


def test_help_and_usage_errors():
    assert run("--help").returncode == 0
    assert "--overlay" in run("perceive", "--help").stdout
    assert "unrecognized" in assert_one_line_error(run("perceive", "x", "--bogus"))
    assert_one_line_error(run())
    assert_one_line_error(run("perceive", "x", "--stride", "0"))
    assert_one_line_error(run("synth", "x", "--frames", "many"))
    assert_one_line_error(run("perceive", "x", "--seed", "-1"))
    assert_one_line_error(run("perceive", "x", "--gripper-width", "nan"))
    assert_one_line_error(run("perceive", "x", "--z-min", "inf"))


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["jog", "--help"]])
def test_help_imports_neither_open3d_nor_mujoco(argv):
    """Help is fast: the heavy libraries are imported only when a command runs."""
    script = ("import sys\n"
              "from pointgrasp.cli import main\n"
              "try:\n"
              f"    main({argv!r})\n"
              "except SystemExit as exc:\n"
              "    assert exc.code == 0, exc.code\n"
              "print(sorted(m for m in sys.modules if m.split('.')[0] in\n"
              "             ('open3d', 'mujoco', 'cv2', 'filterpy', 'scipy')))\n")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[-1] == "[]"


@pytest.mark.parametrize("argv, message", [
    (["synth", "x", "--frames", "many"], "argument --frames: invalid _positive_int value: 'many'"),
    (["synth", "x", "--frames", "0"], "argument --frames: must be at least 1, got 0"),
    (["perceive", "x", "--seed", "-1"], "argument --seed: must not be negative, got -1"),
    (["marker", "x", "--size", "inf"], "argument --size: must be a positive number, got inf"),
    (["jog", "--rig", "vicra", "--port", "p", "--joint", "z", "--by", "nan"],
     "argument --by: must be a finite number, got nan"),
    (["jog", "--rig", "vicra", "--port", "p", "--joint", "z", "--by", "1", "--speed", "x"],
     "argument --speed: not a number: 'x'"),
    (["jog", "--rig", "vicra", "--port", "p", "--joint", "z", "--by", "1", "--baudrate",
      "fast"], "argument --baudrate: not a whole number: 'fast'"),
    (["jog", "--rig", "vicra", "--port", "p", "--joint", "z", "--by", "1", "--timeout", "0"],
     "argument --timeout: must be positive, got 0"),
])
def test_a_bad_number_is_named_in_one_line(argv, message, capsys):
    from pointgrasp.cli import main

    assert main(argv) == 2
    assert capsys.readouterr().err == f"pointgrasp: error: {message}\n"


def test_unwritable_overlay_folder_fails_before_any_work(synthetic_dataset, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    line = assert_one_line_error(run("perceive", synthetic_dataset, "--overlay", blocker))
    assert "a-file" in line


def test_a_closed_pipe_is_not_an_error(synthetic_dataset):
    command = f"{sys.executable} -m pointgrasp.cli perceive {synthetic_dataset} | head -c 10"
    result = subprocess.run(["bash", "-o", "pipefail", "-c", command], capture_output=True,
                            text=True, timeout=120)
    assert "Traceback" not in result.stderr and "Broken pipe" not in result.stderr


@pytest.fixture
def small_dataset(tmp_path):
    root = tmp_path / "data"
    write_synthetic_dataset(root, frames=2, seed=3)
    return root


def test_missing_and_malformed_camera_json(small_dataset):
    (small_dataset / "camera.json").write_text("{")
    assert "camera.json" in assert_one_line_error(run("perceive", small_dataset))
    (small_dataset / "camera.json").unlink()
    assert "missing" in assert_one_line_error(run("perceive", small_dataset))
    assert_one_line_error(run("perceive", small_dataset / "nothing-here"))


@pytest.mark.parametrize("damage, reason", [
    ("truncate", "truncated"),
    ("resize", "differ in size"),
    ("8bit", "uint16"),
    ("zero", "no valid depth"),
    ("noplane", "plane"),
    ("nocolor", "no colour"),
])
def test_one_bad_frame_is_reported_and_the_other_kept(small_dataset, damage, reason):
    color, depth = small_dataset / "color" / "000001.png", small_dataset / "depth" / "000001.png"
    if damage == "truncate":
        color.write_bytes(color.read_bytes()[:1000])
    elif damage == "resize":
        cv2.imwrite(str(depth), np.full((240, 320), 800, np.uint16))
    elif damage == "8bit":
        cv2.imwrite(str(depth), np.full((480, 640), 80, np.uint8))
    elif damage == "zero":
        cv2.imwrite(str(depth), np.zeros((480, 640), np.uint16))
    elif damage == "noplane":
        rng = np.random.default_rng(0)
        cv2.imwrite(str(depth), rng.integers(300, 2000, (480, 640)).astype(np.uint16))
    else:
        color.unlink()
    result = run("perceive", small_dataset, "--json")
    line = assert_one_line_error(result)
    assert "000001" in line and reason in line
    frames = json.loads(result.stdout)["frames"]
    assert [f["id"] for f in frames] == ["000000"]


def test_marker_reports_one_bad_frame_and_measures_the_others(small_dataset):
    color = small_dataset / "color" / "000001.png"
    color.write_bytes(color.read_bytes()[:1000])
    result = run("marker", small_dataset, "--dictionary", "DICT_4X4_50", "--size", "0.04",
                 "--json")
    line = assert_one_line_error(result)
    assert "000001" in line and "truncated" in line
    assert [f["id"] for f in json.loads(result.stdout)["frames"]] == ["000000"]


def test_synth_writes_a_readable_dataset(tmp_path):
    result = run("synth", tmp_path / "s", "--frames", "1", "--seed", "4", "--json")
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["frames"] == 1
    truth = json.loads((tmp_path / "s" / "truth.json").read_text())
    assert list(truth["frames"]) == ["000000"]
    again = run("synth", tmp_path / "t", "--frames", "1", "--seed", "4")
    assert again.returncode == 0
    for sub in ("color", "depth"):
        a = cv2.imread(str(tmp_path / "s" / sub / "000000.png"), cv2.IMREAD_UNCHANGED)
        b = cv2.imread(str(tmp_path / "t" / sub / "000000.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(a, b)


def test_installed_entry_point(synthetic_dataset):
    exe = shutil.which("pointgrasp", path=str(__import__("pathlib").Path(sys.executable).parent))
    if exe is None:
        pytest.skip("the pointgrasp script is not installed next to this Python")
    result = subprocess.run([exe, "perceive", synthetic_dataset, "--json"], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0 and json.loads(result.stdout)["frames"]


def test_bench_on_a_small_dataset(synthetic_dataset):
    result = run("bench", synthetic_dataset, "--repeat", "1", "--json", timeout=300)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["frames"] == 3 and report["speedup"] > 0


def test_record_from_a_dataset_camera_round_trips(tmp_path):
    from drivers.dataset import DatasetCamera

    source = tmp_path / "source"
    write_synthetic_dataset(source, frames=2)
    result = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "record", "--camera",
                             f"dataset:{source}", "--frames", "2", "--out",
                             str(tmp_path / "copy"), "--json"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["frames"] == 2
    original, copy = DatasetCamera(source), DatasetCamera(tmp_path / "copy")
    for a, b in zip(original.ids, copy.ids, strict=True):
        np.testing.assert_array_equal(original.load(a).color, copy.load(b).color)
        np.testing.assert_allclose(original.load(a).depth, copy.load(b).depth, atol=1e-3)
    missing = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "record", "--camera",
                              "orbbec", "--out", str(tmp_path / "none")], capture_output=True,
                             text=True)
    assert missing.returncode == 2 and len(missing.stderr.strip().splitlines()) == 1


def test_leaving_a_rig_on_an_error_stops_the_arm():
    from drivers.rigs import load_rig
    from drivers.sim import SimRig
    from pointgrasp.tasks.rigs import OpenRig

    sim = SimRig(load_rig("vicra"), seed=0, objects=0, targets=0)
    with pytest.raises(RuntimeError), OpenRig(sim.rig, sim.robot, sim.camera, sim):
        raise RuntimeError("a fault in the caller")
    assert sim.arm.halted
    sim.close()
