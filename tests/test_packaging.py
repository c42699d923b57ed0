"""The wheel works outside the checkout: package data travels, nothing reads the repository.

A wheel built from this tree is installed into a folder of its own and run from a folder
that is not the checkout, with only the installed copy of the three packages on the path
(the test environment provides the dependencies).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The folder a wheel of this tree was installed into (``pip install --target``)."""
    # A copy of the sources: setuptools builds in the source folder, and the checkout is
    # left as it was (other tests may be reading it).
    source = tmp_path_factory.mktemp("source")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    for package in ("pointgrasp", "drivers", "calibration"):
        shutil.copytree(REPO / package, source / package,
                        ignore=shutil.ignore_patterns("__pycache__"))
    build = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps",
                    "--no-build-isolation", "--wheel-dir", str(build), str(source)],
                   check=True, capture_output=True, timeout=300)
    (wheel,) = build.glob("pointgrasp-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "drivers/rigs/vicra.yaml" in names and "drivers/rigs/dobot.yaml" in names
    assert not any(name.startswith(("tests/", "data/")) for name in names)
    target = tmp_path_factory.mktemp("site")
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                    "--target", str(target), str(wheel)],
                   check=True, capture_output=True, timeout=300)
    return target


def _run_installed(target: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess:
    # The installed copy first on the path; the checkout is neither the folder nor on it.
    env = {**os.environ, "PYTHONPATH": str(target), "PYTHONSAFEPATH": "1"}
    return subprocess.run([sys.executable, "-c", "import sys; from pointgrasp.cli import main; "
                           "sys.exit(main(sys.argv[1:]))", *args],
                          cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def test_the_installed_wheel_imports_from_where_it_was_installed(installed, tmp_path):
    found = subprocess.run(
        [sys.executable, "-c", "import pointgrasp, drivers, calibration, drivers.rigs as s; "
         "print(pointgrasp.__file__, drivers.__file__, calibration.__file__, s.RIGS_DIR)"],
        cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(installed), "PYTHONSAFEPATH": "1"},
        capture_output=True, text=True, check=True).stdout.split()
    assert all(Path(path).is_relative_to(installed) for path in found), found


def test_a_grasp_run_from_the_installed_wheel_outside_the_checkout(installed, tmp_path):
    result = _run_installed(installed, tmp_path, "run", "--rig", "sim", "--objects", "1",
                            "--out", "run", "--json", "--quiet")
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads(result.stdout)
    assert [pick["placed"] for pick in report["picks"]] == [True]
    assert (tmp_path / "run" / "run.json").is_file()
