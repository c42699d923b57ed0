"""The simulated VICRA driven by the real driver on real Marlin: the arm follows the pins.

Needs the firmware bundle and its Debian packages (skips with the reason otherwise).
The ideal profile has no backlash and no lost steps, so the simulated joints must move
by exactly what the firmware's STEP pulses say (one microstep is 1/44.444 deg).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import pytest

from drivers.sim.boards import BoardUnavailable, firmware_bundle, missing_packages
from drivers.sim.pin_follower import servo_degrees
from pointgrasp.tasks.rigs import open_rig

MICROSTEP_RAD = math.radians(1 / 44.444)


@pytest.fixture(scope="module")
def rig():
    try:
        opened = open_rig("sim", seed=0, profile="ideal", firmware="marlin")
    except BoardUnavailable as exc:
        pytest.skip(str(exc))
    with opened:
        yield opened


def test_servo_pulse_widths_map_to_the_commanded_angle():
    assert servo_degrees(544.0) == 0.0 and servo_degrees(2400.0) == 180.0
    assert servo_degrees(1474.0) == pytest.approx(90.2, abs=0.1)   # M280 S90, measured


def test_the_arm_moves_as_the_pins_say(rig):
    rig.camera.read()                                   # caught up with the boot
    before = rig.sim.joint_positions()
    rig.robot.move_joints({"shoulder": math.radians(5), "elbow": math.radians(-3), "z": -0.01})
    rig.camera.read()                                   # waits for the pins to be applied
    after = rig.sim.joint_positions()
    assert after["shoulder"] - before["shoulder"] == pytest.approx(math.radians(5),
                                                                   abs=2 * MICROSTEP_RAD)
    assert after["elbow"] - before["elbow"] == pytest.approx(math.radians(-3),
                                                             abs=2 * MICROSTEP_RAD)
    assert after["z"] - before["z"] == pytest.approx(-0.01, abs=2 / 400 / 1000)


def test_tool_and_gripper_follow_the_servo_pulses(rig):
    rig.robot.rotate_tool(math.radians(120))
    rig.robot.set_gripper(0.05)
    rig.camera.read()
    # What the simulated servos were told comes from the pulse widths at the pins alone.
    targets = rig.sim._servo_targets
    assert math.degrees(targets["tool"]) == pytest.approx(120, abs=1.0)
    assert targets["gripper"] == pytest.approx(0.05, abs=0.001)


def test_a_grasp_run_on_real_firmware_places_its_object(tmp_path):
    try:
        firmware_bundle()
    except BoardUnavailable as exc:
        pytest.skip(str(exc))
    if missing_packages():
        pytest.skip(f"Debian packages missing: {' '.join(missing_packages())}")
    result = subprocess.run(
        [sys.executable, "-m", "pointgrasp.cli", "run", "--rig", "sim", "--firmware", "marlin",
         "--objects", "1", "--seed", "2", "--json", "--quiet", "--out", str(tmp_path / "run")],
        capture_output=True, text=True, timeout=540, env=os.environ.copy())
    assert result.returncode == 0, result.stderr[-2000:]
    picks = json.loads(result.stdout)["picks"]
    assert [p["placed"] for p in picks] == [True]
