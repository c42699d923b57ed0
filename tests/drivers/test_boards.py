"""Marlin's settings from the rig file, and the real firmware on simulated boards.

The board tests need the firmware bundle (``$POINTGRASP_FIRMWARE`` or
``../shared/firmware``) and its Debian packages, and skip with the reason when
either is absent. The first run builds Marlin (about 80 s on 2 cores) into the
cache that every later test and run reuses; ``make firmware`` does it ahead.
"""

from __future__ import annotations

import dataclasses
import os
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

import drivers.rigs
from drivers.errors import DriverError
from drivers.rigs import RigError, load_rig
from drivers.robots.marlin_config import marlin_settings, render_header, render_settings
from drivers.sim import boards
from drivers.sim.boards import (
    BoardUnavailable,
    FirmwareBuildError,
    build_dobot,
    build_marlin,
    cache_dir,
    dobot_board,
    firmware_bundle,
    marlin_board,
    parse_status,
)

VICRA = load_rig("vicra")
REPLY_S = 20.0     # generous: a board on a loaded machine runs at ~0.8x real time


def settings_of(text: str) -> dict[str, str | None]:
    """A settings file as {name: value}; ``+NAME`` is "", ``-NAME`` None."""
    out: dict[str, str | None] = {}
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if line.startswith("+"):
            out[line[1:]] = ""
        elif line.startswith("-"):
            out[line[1:]] = None
        elif line:
            name, _, value = line.partition(" ")
            out[name] = value.strip()
    return out


def vicra_settings(advanced_ok: bool = True) -> str:
    return render_settings(marlin_settings(VICRA, advanced_ok=advanced_ok))


# ----------------------------------------------------------------------------- the settings

def test_vicra_settings_are_the_documented_contract():
    s = settings_of(vicra_settings())
    assert s["DEFAULT_AXIS_STEPS_PER_UNIT"] == "{ 44.444, 44.444, 400 }"
    assert s["DEFAULT_MAX_FEEDRATE"] == "{ 180, 180, 120 }"     # >= 2 x (60, 60, 40)
    assert s["DEFAULT_MAX_ACCELERATION"] == "{ 300, 300, 200 }"
    limits = {"X_MIN_POS": "-120", "X_MAX_POS": "120", "Y_MIN_POS": "-140",
              "Y_MAX_POS": "140", "Z_MIN_POS": "0", "Z_MAX_POS": "550"}
    assert {k: s[k] for k in limits} == limits
    assert s["MIN_SOFTWARE_ENDSTOPS"] == s["MAX_SOFTWARE_ENDSTOPS"] == ""
    assert s["NO_MOTION_BEFORE_HOMING"] is None
    assert s["NUM_SERVOS"] == "2" and s["SERVO_DELAY"] == "{ 300, 300 }"
    assert s["EMERGENCY_PARSER"] == "" and s["ADVANCED_OK"] == ""
    assert s["EXTRUDERS"] == "0" and s["TEMP_SENSOR_0"] == "0" and s["TEMP_SENSOR_BED"] == "0"
    assert s["AXIS_RELATIVE_MODES"] == "{ false, false, false }"
    assert [s[f"INVERT_{a}_DIR"] for a in "XYZ"] == ["false"] * 3
    assert s["BAUDRATE"] == "250000"
    assert settings_of(vicra_settings(advanced_ok=False))["ADVANCED_OK"] is None


def test_settings_follow_the_rig_file(tmp_path):
    yaml = (Path(drivers.rigs.__file__).parent / "vicra.yaml").read_text()
    yaml = yaml.replace("limits: [-120, 120], start: 0, steps_per_unit: 44.444",
                        "limits: [-100, 110], start: 0, steps_per_unit: 80")
    yaml = yaml.replace("backlash: 0.02, max_speed: 40", "backlash: 0.02, max_speed: 25")
    (tmp_path / "arm.yaml").write_text(yaml)
    s = settings_of(render_settings(marlin_settings(load_rig(tmp_path / "arm.yaml"))))
    assert s["DEFAULT_AXIS_STEPS_PER_UNIT"] == "{ 80, 44.444, 400 }"
    assert s["DEFAULT_MAX_FEEDRATE"] == "{ 180, 180, 75 }"
    assert (s["X_MIN_POS"], s["X_MAX_POS"], s["X_BED_SIZE"]) == ("-100", "110", "210")


def test_header_has_the_defines_file_by_file():
    header = render_header(marlin_settings(VICRA, advanced_ok=False))
    main, adv = header.split("// ---- Configuration_adv.h")
    assert "// ---- Configuration.h" in main
    assert re.search(r"^#define DEFAULT_AXIS_STEPS_PER_UNIT \{ 44\.444, 44\.444, 400 \}", main,
                     re.M)
    assert re.search(r"^//#define NO_MOTION_BEFORE_HOMING", main, re.M)
    assert re.search(r"^#define EMERGENCY_PARSER\b", adv, re.M)
    assert re.search(r"^//#define ADVANCED_OK\b", adv, re.M)
    assert re.search(r"^#define AXIS_RELATIVE_MODES \{ false, false, false \}", adv, re.M)


def test_marlin_needs_three_joints():
    with pytest.raises(RigError, match="3 joints"):
        marlin_settings(dataclasses.replace(VICRA, joints=VICRA.joints[:2]))


def test_parse_status():
    line = ("pc=0x400a uart_tx=17 udre_fixes=1 real=1.5 sim=1.4 ratio=0.93 "
            "X:steps=-444,pulses=444,dir=0,en=0 Y:steps=0,pulses=0,dir=1,en=1 "
            "S0:us=1474 S1:us=546 gap_us=16257..16257")
    status = parse_status(line)
    assert status["X"] == {"steps": -444, "pulses": 444, "dir": 0, "en": 0}
    assert status["S0"] == 1474 and status["S1"] == 546
    assert status["pc"] == "0x400a" and status["ratio"] == 0.93
    assert status["gap_us"] == "16257..16257"


# ----------------------------------------------------------------------------- unavailable

def fake_bundle(tmp_path: Path, build_sh: str) -> Path:
    bundle = tmp_path / "bundle"
    (bundle / "harness").mkdir(parents=True)
    for name in ("configure.py", "marlin-2.1.2.1.tar.gz", "harness/marlin_sim.c",
                 "build-dobot.sh", "open-dobot-1.2.2.tar.gz", "harness/dobot_sim.c"):
        (bundle / name).write_text("")
    (bundle / "build.sh").write_text("#!/bin/sh\n" + build_sh)
    (bundle / "build.sh").chmod(0o755)
    return bundle


def test_no_bundle_is_one_line(monkeypatch, tmp_path):
    monkeypatch.setenv("POINTGRASP_FIRMWARE", str(tmp_path / "nowhere"))
    with pytest.raises(BoardUnavailable, match="no firmware bundle at .*nowhere") as error:
        build_marlin("EXTRUDERS 0")
    assert "\n" not in str(error.value)
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "build.sh").write_text("")
    monkeypatch.setenv("POINTGRASP_FIRMWARE", str(tmp_path / "half"))
    with pytest.raises(BoardUnavailable, match="has no build-dobot.sh"):
        firmware_bundle()


def test_a_missing_package_is_named(monkeypatch, tmp_path):
    monkeypatch.setenv("POINTGRASP_FIRMWARE", str(fake_bundle(tmp_path, "exit 0\n")))
    monkeypatch.setitem(boards._PACKAGE_PROBES, "libsimavr-dev", lambda: False)
    with pytest.raises(BoardUnavailable, match="Debian package.*libsimavr-dev"):
        build_dobot()


def test_build_script_exit_2_is_unavailable_and_1_a_build_error(monkeypatch, tmp_path):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    monkeypatch.setattr(boards, "missing_packages", lambda packages: [])
    bundle = fake_bundle(tmp_path, 'echo "build.sh: make is missing" >&2; exit 2\n')
    monkeypatch.setenv("POINTGRASP_FIRMWARE", str(bundle))
    with pytest.raises(BoardUnavailable, match="make is missing"):
        build_marlin("EXTRUDERS 0")
    (bundle / "build.sh").write_text('#!/bin/sh\necho "static assertion failed" >&2; exit 1\n')
    with pytest.raises(FirmwareBuildError, match="static assertion failed"):
        build_marlin("EXTRUDERS 0")


def test_cache_key_is_the_bundle_and_the_settings_meaning(monkeypatch, tmp_path):
    monkeypatch.setenv("POINTGRASP_FIRMWARE", str(fake_bundle(tmp_path, "exit 0\n")))
    plain = cache_dir("marlin", "EXTRUDERS 0\n+EMERGENCY_PARSER\n")
    assert cache_dir("marlin", "# a title\nEXTRUDERS 0   # why\n\n+EMERGENCY_PARSER\n") == plain
    assert cache_dir("marlin", "EXTRUDERS 0\n") != plain
    (tmp_path / "bundle" / "configure.py").write_text("changed")
    assert cache_dir("marlin", "EXTRUDERS 0\n+EMERGENCY_PARSER\n") != plain


# ----------------------------------------------------------------------------- real boards

@pytest.fixture(scope="module")
def marlin_build() -> Path:
    try:
        return build_marlin(vicra_settings())
    except BoardUnavailable as error:
        pytest.skip(str(error))


@pytest.fixture(scope="module")
def dobot_build() -> Path:
    try:
        return build_dobot()
    except BoardUnavailable as error:
        pytest.skip(str(error))


class Serial:
    """A raw session on a board's pty: write lines, read until a reply."""

    def __init__(self, port: str) -> None:
        self.fd = os.open(port, os.O_RDWR | os.O_NOCTTY)
        self.seen = ""

    def read_until(self, pattern: str, timeout: float = REPLY_S) -> str:
        """The lines up to and including the first whole line matching ``pattern``."""
        deadline = time.monotonic() + timeout
        while True:
            whole = self.seen[:self.seen.rfind("\n") + 1]     # a reply may come in pieces
            match = re.search(pattern + r".*\n", whole, re.M)
            if match:
                text, self.seen = self.seen[:match.end()], self.seen[match.end():]
                return text
            left = deadline - time.monotonic()
            assert left > 0, f"no {pattern!r} within {timeout} s: {self.seen!r}"
            if select.select([self.fd], [], [], min(left, 0.1))[0]:
                self.seen += os.read(self.fd, 4096).decode(errors="replace")

    def command(self, line: str) -> str:
        os.write(self.fd, line.encode() + b"\n")
        return self.read_until(r"^ok\b")

    def close(self) -> None:
        os.close(self.fd)


def test_the_settings_build_and_report_what_they_changed(marlin_build):
    assert (marlin_build / "Marlin.elf").is_file() and (marlin_build / "marlin_sim").is_file()
    log = (marlin_build / "configure.log").read_text()
    assert "#define DEFAULT_AXIS_STEPS_PER_UNIT { 44.444, 44.444, 400 }" in log
    assert "#define EMERGENCY_PARSER" in log
    started = time.monotonic()
    assert build_marlin(vicra_settings()) == marlin_build           # cached: no rebuild
    assert time.monotonic() - started < 5.0


def test_a_bad_setting_is_a_build_error(monkeypatch, tmp_path, marlin_build):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    with pytest.raises(FirmwareBuildError, match="NOT_A_MARLIN_OPTION"):
        build_marlin("NOT_A_MARLIN_OPTION 1\n")


def test_marlin_boots_moves_and_servos_and_restarts_fresh(marlin_build):
    with marlin_board(vicra_settings()) as board:
        link = Serial(board.port)
        try:
            link.read_until(r"^start")
            assert "FIRMWARE_NAME:Marlin 2.1.2.1" in link.command("M115")
            assert re.search(r"^ok P\d+ B\d+", link.command("G91"), re.M)   # ADVANCED_OK
            link.command("G1 X10 F600")
            link.command("M280 P0 S90")
            link.command("M400")
            status = board.wait_status(lambda s: s["X"]["pulses"] >= 444, REPLY_S)
            assert status["X"] == {**status["X"], "steps": 444, "pulses": 444}
            assert status["Y"]["pulses"] == status["Z"]["pulses"] == 0
            assert abs(board.wait_status(lambda s: s["S0"] > 0, REPLY_S)["S0"] - 1474) <= 5
        finally:
            link.close()
        board.restart()
        assert board.alive
        link = Serial(board.port)
        try:
            link.read_until(r"^start")
            status = board.status()
            assert status["X"]["pulses"] == 0 and status["S0"] == 0
        finally:
            link.close()
    assert not board.alive


def test_dobot_board_runs_the_modelled_fpga(dobot_build):
    with dobot_board() as board:
        status = board.wait_status(lambda s: s["frames"] > 5, REPLY_S)
        assert status["base"] == {"steps": 0, "pulses": 0, "dir": 0, "en": 0}
        assert {"rear", "fore", "grip", "tool"} <= set(status)


def test_a_board_that_cannot_start_says_why(tmp_path):
    with pytest.raises(BoardUnavailable, match="did not start"):
        boards.Board([sys.executable, "-c", "import sys; sys.exit('no ELF')"])


# ----------------------------------------------------------------------------- the command

def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pointgrasp.cli", *args], capture_output=True,
                          text=True, timeout=120)


def test_marlin_config_command_prints_settings_that_build(marlin_build):
    result = run("marlin-config", "--rig", "vicra")
    assert result.returncode == 0, result.stderr
    assert settings_of(result.stdout) == settings_of(vicra_settings())
    assert build_marlin(result.stdout) == marlin_build        # the same firmware, cached


def test_marlin_config_command_header_and_errors(tmp_path):
    result = run("marlin-config", "--rig", "vicra", "--format", "header", "--no-advanced-ok")
    assert result.returncode == 0, result.stderr
    assert "#define NUM_SERVOS 2" in result.stdout
    assert "//#define ADVANCED_OK" in result.stdout
    for rig in ("nope", str(tmp_path / "bad.yaml"), "dobot"):
        (tmp_path / "bad.yaml").write_text("name: [")
        bad = run("marlin-config", "--rig", rig)
        assert bad.returncode == 2 and "Traceback" not in bad.stderr
        assert len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert "does not run Marlin" in bad.stderr            # the Dobot runs open-dobot


def test_driver_errors_are_driver_errors():
    assert issubclass(BoardUnavailable, DriverError)
    assert issubclass(FirmwareBuildError, DriverError)
