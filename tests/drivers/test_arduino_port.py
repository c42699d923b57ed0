"""The resetting port: a simulated board that reboots when its port opens, as an Arduino.

Runs the real Marlin 2.1.2.1 and open-dobot 1.2.2 on their simulated boards (skips
with the reason when the firmware bundle or its Debian packages are absent).
"""

from __future__ import annotations

import math
import time

import pytest
import serial

from drivers.robots.dobot import DobotRobot
from drivers.robots.marlin import MarlinRobot
from drivers.robots.marlin_config import marlin_settings, render_settings
from drivers.sim import load_rig
from drivers.sim.arduino_port import ResettingPort
from drivers.sim.boards import BoardUnavailable, dobot_board, marlin_board

VICRA = load_rig("vicra")
DOBOT = load_rig("dobot")
# Replies wait this long at most: only a hang reaches it (a loaded machine runs the
# simulated board well below real time).
TIMEOUT_S = 30.0


@pytest.fixture(scope="module")
def marlin_port():
    try:
        board = marlin_board(render_settings(marlin_settings(VICRA)))
    except BoardUnavailable as error:
        pytest.skip(f"real Marlin unavailable: {error}")
    with board, ResettingPort(board) as port:
        yield port


def test_every_connection_boots_the_board_and_the_driver_sees_its_banner(marlin_port):
    for attempt in (1, 2):
        with MarlinRobot(VICRA, marlin_port.port, timeout_s=TIMEOUT_S,
                         boot_timeout_s=TIMEOUT_S) as robot:
            assert robot.banner[0] == "start"
            assert any("Marlin 2.1.2.1" in line for line in robot.banner)
            robot.move_joints({"shoulder": math.radians(2.0)}, speed=2.0)
        assert marlin_port.resets == attempt


def _read_until(port: serial.Serial, text: bytes, timeout: float) -> bytes:
    seen, deadline = b"", time.monotonic() + timeout
    while text not in seen and time.monotonic() < deadline:
        seen += port.read(256)
    return seen


def test_a_board_halted_by_m112_comes_back_on_the_next_connection(marlin_port):
    with serial.Serial(marlin_port.port, 250000, timeout=0.2) as host:
        assert b"start" in _read_until(host, b"start", TIMEOUT_S)      # booted on open
        _read_until(host, b"\nok", TIMEOUT_S)                          # the settings report
        host.write(b"M112\n")
        assert b"kill() called!" in _read_until(host, b"kill() called!", TIMEOUT_S)
        host.write(b"M114\n")
        assert _read_until(host, b"ok", 1.0).strip() == b""              # halted: silent
    with MarlinRobot(VICRA, marlin_port.port, timeout_s=TIMEOUT_S,
                     boot_timeout_s=TIMEOUT_S) as robot:
        assert robot.banner[0] == "start"
        robot.move_joints({"elbow": math.radians(1.0)}, speed=2.0)
        position = robot.firmware_position()
        start = VICRA.joint("elbow").start
        assert position["elbow"] == pytest.approx(start + math.radians(1.0), abs=1e-3)


def test_open_dobot_boots_on_connection_and_moves():
    try:
        board = dobot_board()
    except BoardUnavailable as error:
        pytest.skip(f"real open-dobot unavailable: {error}")
    with board, ResettingPort(board) as port:
        for attempt in (1, 2):
            with DobotRobot(DOBOT, port.port, timeout_s=5.0) as robot:
                robot.move_joints({"base": math.radians(1.0)})
            assert port.resets == attempt
            # A fresh board each time: the steps the modelled FPGA made start again at 0.
            status = board.wait_status(lambda s: s.get("real", 0) > 0.2, timeout=TIMEOUT_S)
            assert status is not None
