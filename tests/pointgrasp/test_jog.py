"""``pointgrasp jog`` against the fake firmwares on a pseudo-terminal.

The command line is parsed by the CLI's own parser (:func:`pointgrasp.cli.build_parser`),
and the handler runs the real drivers against the simulated rigs (profile "ideal").
"""

from __future__ import annotations

import argparse
import json
import math
from contextlib import contextmanager

import pytest

from drivers.errors import DriverError
from drivers.robots.base import JointLimitError
from drivers.robots.serial_link import RobotLinkError
from drivers.sim import SimRig, load_rig
from drivers.sim.firmware import FakeMarlin, FakeOpenDobot
from pointgrasp.cli import build_parser, jog
from pointgrasp.errors import UsageError


def parse(argv: list[str]) -> argparse.Namespace:
    return build_parser().parse_args(["jog", *argv])


def run(argv: list[str]) -> int:
    args = parse(argv)
    return args.handler(args)


@contextmanager
def board(rig_name: str):
    sim = SimRig(load_rig(rig_name), seed=0, profile="ideal")
    fake = FakeMarlin if rig_name == "vicra" else FakeOpenDobot
    with fake(sim.arm, time_scale=0.0, boot_delay_s=0.05) as fw:
        yield sim, fw


def test_jog_moves_the_vicra_shoulder_and_reports_json(capsys):
    with board("vicra") as (sim, fw):
        assert run(["--rig", "vicra", "--port", fw.port, "--joint", "shoulder", "--by", "10",
                    "--speed", "1", "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert math.degrees(sim.joint_positions()["shoulder"]) == pytest.approx(10, abs=0.03)
    assert report["rig"] == "vicra" and report["port"] == fw.port
    assert report["joint"] == "shoulder" and report["unit"] == "deg" and report["relative"]
    assert report["baudrate"] == 250000 and report["speed"] == 1.0
    assert report["position"] == pytest.approx({"shoulder": 10.0, "elbow": 90.0, "z": 250.0})
    assert report["units"] == {"shoulder": "deg", "elbow": "deg", "z": "mm"}


def test_jog_moves_z_in_mm_and_prints_text(capsys):
    with board("vicra") as (sim, fw):
        assert run(["--rig", "vicra", "--port", fw.port, "--joint", "z", "--by", "-20"]) == 0
        out = capsys.readouterr().out
        assert sim.joint_positions()["z"] == pytest.approx(0.230, abs=1e-5)
    assert f"vicra on {fw.port}: z moved by -20 mm at speed 0.5" in out
    assert "z 230.000 mm" in out


def test_jog_tool_is_an_absolute_servo_angle(capsys):
    with board("vicra") as (sim, fw):
        assert run(["--rig", "vicra", "--port", fw.port, "--joint", "tool", "--by", "90",
                    "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        tool = float(sim.data.qpos[sim.qadr["tool"]])
    assert tool == pytest.approx(math.pi / 2, abs=0.05)
    assert report["relative"] is False and report["unit"] == "deg"


def test_jog_the_dobot_base_and_gripper(capsys):
    with board("dobot") as (sim, fw):
        assert run(["--rig", "dobot", "--port", fw.port, "--joint", "base", "--by", "5",
                    "--baudrate", "115200", "--timeout", "0.5", "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert math.degrees(sim.joint_positions()["base"]) == pytest.approx(5, abs=0.03)
        assert report["position"]["base"] == pytest.approx(5.0)
        assert run(["--rig", "dobot", "--port", fw.port, "--joint", "gripper", "--by",
                    "30"]) == 0
        assert "gripper opened to 30 mm" in capsys.readouterr().out


def test_jog_refuses_a_joint_the_rig_does_not_have(tmp_path):
    with pytest.raises(UsageError, match="rig vicra has no joint 'base'"):
        run(["--rig", "vicra", "--port", "/dev/null", "--joint", "base", "--by", "1"])


def test_jog_past_a_limit_is_a_driver_error_and_nothing_moves():
    with board("vicra") as (sim, fw):
        before = sim.joint_positions()
        with pytest.raises(JointLimitError, match="shoulder would reach 130.00 deg"):
            run(["--rig", "vicra", "--port", fw.port, "--joint", "shoulder", "--by", "130"])
        assert sim.joint_positions() == before


def test_jog_errors_are_driver_errors_with_one_line():
    with pytest.raises(RobotLinkError) as caught:
        run(["--rig", "vicra", "--port", "/dev/no-such-port", "--joint", "z", "--by", "1"])
    assert isinstance(caught.value, DriverError) and "\n" not in str(caught.value)
    with pytest.raises(DriverError, match="no such rig file"):
        run(["--rig", "nosuchrig", "--port", "/dev/null", "--joint", "z", "--by", "1"])


@pytest.mark.parametrize("argv", [
    ["--joint", "wrist", "--by", "1"], ["--joint", "z", "--by", "nan"],
    ["--joint", "z", "--by", "1", "--speed", "3"], ["--joint", "z", "--by", "1", "--speed", "0"],
    ["--joint", "z", "--by", "1", "--baudrate", "fast"], ["--joint", "z"],
])
def test_jog_rejects_bad_arguments(argv):
    with pytest.raises(UsageError):                     # main() prints it on one line, exit 2
        parse(["--rig", "vicra", "--port", "/dev/null", *argv])


def test_the_handler_is_the_jog_command():
    assert parse(["--rig", "vicra", "--port", "p", "--joint", "z", "--by", "1"]).handler is jog.run


def test_the_cli_runs_jog_and_turns_bad_input_into_one_line(capsys):
    from pointgrasp.cli import main

    with board("vicra") as (sim, fw):
        assert main(["jog", "--rig", "vicra", "--port", fw.port, "--joint", "elbow", "--by",
                     "-5", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["position"]["elbow"] == pytest.approx(85.0)
    assert main(["jog", "--rig", "vicra", "--port", fw.port, "--joint", "base", "--by",
                 "1"]) == 2
    assert main(["jog", "--rig", "vicra", "--port", "/dev/no-such-port", "--joint", "z",
                 "--by", "1"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2 and "no joint 'base'" in err[0] and "cannot open" in err[1]
