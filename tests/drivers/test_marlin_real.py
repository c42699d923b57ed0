"""The real :class:`~drivers.robots.marlin.MarlinRobot` against the real Marlin 2.1.2.1.

The firmware is built from the bundle (:mod:`drivers.sim.boards`, cached) with the
settings that ``marlin-config`` derives from the VICRA rig file, and runs on a
simulated RAMPS 1.4 whose pins are counted: every step and servo pulse checked here
is one the firmware made. One board serves the module; a test that needs a fresh one
(the power-up position known, or a halted board) restarts it. Nothing waits on the
board's speed (0.8-2x real time) beyond the driver's own timeouts; the pins are read
once the status file was rewritten after the driver returned. The raw-G-code protocol
tests that run against the fake and the real firmware alike are in
``test_marlin_parity.py``.
"""

from __future__ import annotations

import math
import threading

import pytest

serial = pytest.importorskip("serial")

from drivers.robots.marlin import MarlinRobot  # noqa: E402
from drivers.robots.serial_link import (  # noqa: E402
    FirmwareHaltedError,
    RobotLimitError,
    RobotStoppedError,
    RobotTimeoutError,
)
from tests.drivers.marlin_boards import (  # noqa: E402
    AXES,
    RIG,
    SPU,
    TIMEOUT_S,
    booted,
    pins,
    settled,
    start_board,
    steps,
)

POWER_UP = {"shoulder": -120.0, "elbow": -140.0, "z": 0.0}   # Marlin's minimum corner
SERVO_US = (544.0, 2400.0)      # Marlin's servo pulse at 0 and 180 deg (Servo.h)
SERVO_TOLERANCE_US = 5.0        # the servo timer's resolution and the harness's sampling


def _unit(name: str, value: float) -> float:
    """Marlin units (deg, mm) to the driver's SI units."""
    return math.radians(value) if RIG.joint(name).unit == "rad" else value / 1000.0


@pytest.fixture(scope="module")
def board():
    with start_board(advanced_ok=True) as running:
        yield running


@pytest.fixture
def fresh(board):
    """The module's board, restarted before the test and after it (a power-up board)."""
    board.restart()
    yield board
    board.restart()


def connect(board, **options) -> MarlinRobot:
    """A driver on ``board`` once it has booted: a board already running prints no
    banner, so the driver waits 1 s for one and goes on."""
    booted(board)
    options.setdefault("boot_timeout_s", 1.0)
    options.setdefault("timeout_s", TIMEOUT_S)
    return MarlinRobot(RIG, board.port, **options)


def expected_steps(native0: dict[str, float], moved: dict[str, float]) -> dict[str, int]:
    """Marlin's steps from native ``native0`` after relative moves summing to ``moved``."""
    out = {}
    for name, start in native0.items():
        exact = (start + moved.get(name, 0.0)) * SPU[name]
        assert abs(abs(exact - math.floor(exact)) - 0.5) > 1e-2, "a test value on a half step"
        out[name] = round(exact) - round(start * SPU[name])
    return out


def servo_us(angle_deg: float) -> float:
    return SERVO_US[0] + (SERVO_US[1] - SERVO_US[0]) * angle_deg / 180.0


# ----------------------------------------------------------------------------- connection

def test_connects_to_a_running_board_without_banner(board):
    with connect(board) as robot:
        assert robot.banner == []                      # the board was running already
        assert robot.firmware_name.startswith("Marlin 2.1.2.1")
        assert robot.emergency_parser                   # M115's Cap:EMERGENCY_PARSER:1
        assert robot._advanced_ok is True
        position = robot.firmware_position()            # G92 declared the rig's start
        for joint in RIG.joints:
            assert position[joint.name] == pytest.approx(joint.start, abs=1e-4)


# A board that boots as the port opens (an Arduino's reset, the banner seen): see
# test_arduino_port.py, where the port restarts the board on every open.


# ----------------------------------------------------------------------------- moves

def test_each_joint_both_signs_exact_steps_and_count(fresh):
    """On a power-up board the native position is the minimum corner: every step known."""
    moves = [("shoulder", 7.3), ("shoulder", -11.9), ("elbow", 12.1), ("elbow", -4.7),
             ("z", 3.7), ("z", -8.1)]
    with connect(fresh) as robot:
        counts0 = robot._read_counts()
        assert counts0 == {n: round(POWER_UP[n] * SPU[n]) for n in AXES}   # M114 Count
        before, moved = steps(pins(fresh)), {}
        for name, change in moves:
            robot.move_joints({name: _unit(name, change)}, speed=2.0)
            moved[name] = moved.get(name, 0.0) + change
            done = {n: s - before[n] for n, s in steps(pins(fresh)).items()}
            assert done == expected_steps(POWER_UP, moved), (name, change)
            counts = robot._read_counts()
            assert {n: counts[n] - counts0[n] for n in AXES} == done


def test_several_joints_at_once(board):
    with connect(board) as robot:
        counts0, before = robot._read_counts(), steps(pins(board))
        change = {"shoulder": 5.5, "elbow": -9.25, "z": 12.5}
        robot.move_joints({n: _unit(n, v) for n, v in change.items()}, speed=1.5)
        done = {n: s - before[n] for n, s in steps(pins(board)).items()}
        counts = robot._read_counts()
        for name, value in change.items():
            assert done[name] == counts[name] - counts0[name]
            assert abs(done[name] - value * SPU[name]) <= 1.0      # to one step
        robot.move_joints({n: -_unit(n, v) for n, v in change.items()}, speed=2.0)
        assert robot.logical == pytest.approx({j.name: j.start for j in RIG.joints})


def test_long_move_keeps_busy_and_m400_is_the_barrier(board):
    with connect(board) as robot:
        before = steps(pins(board))
        robot.move_joints({"shoulder": _unit("shoulder", 100.0)}, speed=0.5)   # > 3 s
        assert robot.stats.busy >= 1                    # echo:busy: processing, every 2 s
        at_return = steps(pins(board))                  # M400 answered: the move is over
        later = steps(pins(board))
        assert at_return == later
        assert abs(later["shoulder"] - before["shoulder"] - 100.0 * SPU["shoulder"]) <= 1
        robot.move_joints({"shoulder": _unit("shoulder", -100.0)}, speed=2.0)


def test_limit_refused_before_sending(board):
    with connect(board) as robot:
        sent, before = robot.stats.lines_sent, steps(pins(board))
        top = math.degrees(RIG.joint("shoulder").limits[1])
        with pytest.raises(RobotLimitError):
            robot.move_joints({"shoulder": _unit("shoulder", top + 1.0)}, speed=2.0)
        assert robot.stats.lines_sent == sent
        assert steps(pins(board)) == before
        robot.move_joints({"shoulder": _unit("shoulder", 1.0)}, speed=2.0)   # still usable
        robot.move_joints({"shoulder": _unit("shoulder", -1.0)}, speed=2.0)


def test_g92_rezero_moves_nothing_and_shifts_the_limits(board):
    with connect(board) as robot:
        before = steps(pins(board))
        robot.set_position({"shoulder": _unit("shoulder", 115.0), "z": _unit("z", 10.0)})
        position = robot.firmware_position()            # M114's logical position
        assert math.degrees(position["shoulder"]) == pytest.approx(115.0, abs=0.01)
        assert position["z"] * 1000 == pytest.approx(10.0, abs=0.01)
        assert steps(pins(board)) == before
        with pytest.raises(RobotLimitError):            # 115 + 6 > 120: the driver's guard
            robot.move_joints({"shoulder": _unit("shoulder", 6.0)}, speed=2.0)
        robot.move_joints({"shoulder": _unit("shoulder", -4.5)}, speed=2.0)
        done = steps(pins(board))["shoulder"] - before["shoulder"]
        assert abs(done + 4.5 * SPU["shoulder"]) <= 1.0
        robot.move_joints({"shoulder": _unit("shoulder", 4.5)}, speed=2.0)


# ----------------------------------------------------------------------------- servos

def test_servo_pulse_widths_follow_the_commanded_angle(board):
    with connect(board, servo_wait_s=0.4) as robot:
        for degrees in (0, 90, 180, 37):
            robot.rotate_tool(math.radians(degrees))
            assert pins(board)["S0"] == pytest.approx(servo_us(degrees), abs=SERVO_TOLERANCE_US)
        top = RIG.gripper_max_width
        for fraction in (0.0, 0.5, 1.0):
            robot.set_gripper(fraction * top)           # 0-100 mm linear over 0-180 deg
            assert pins(board)["S1"] == pytest.approx(servo_us(180 * fraction),
                                                      abs=SERVO_TOLERANCE_US)


# ----------------------------------------------------------------------------- stops

def _move_in_thread(robot, change_deg: float):
    caught: list[BaseException] = []

    def run():
        try:
            robot.move_joints({"shoulder": _unit("shoulder", change_deg)}, speed=0.5)
        except BaseException as error:                  # noqa: BLE001 - handed to the test
            caught.append(error)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, caught


def _wait_for_motion(board, before: dict[str, int]) -> None:
    board.wait_status(lambda s: steps(s)["shoulder"] != before["shoulder"], timeout=20.0)


def test_m112_halts_the_board_at_once_and_it_stays_silent(fresh):
    robot = connect(fresh)
    before = steps(pins(fresh))
    thread, caught = _move_in_thread(robot, 100.0)
    _wait_for_motion(fresh, before)
    with serial.Serial(fresh.port, 250000, timeout=0.1) as kill_switch:   # a second host
        kill_switch.write(b"\nM112\n")
        thread.join(30.0)
    assert isinstance(caught[0], FirmwareHaltedError), caught
    # Marlin's kill() lets the steppers run 0.6 s (simulated) after its message, so that
    # the message gets out (minkill), then stops every interrupt.
    halted = settled(fresh)
    assert 0 < halted["shoulder"] - before["shoulder"] < 100.0 * SPU["shoulder"] - 100
    robot.close()
    with pytest.raises(RobotTimeoutError):              # a killed Marlin answers nothing
        connect(fresh, boot_timeout_s=0.2, timeout_s=1.0)


def test_stop_quick_stops_a_move(fresh):
    with connect(fresh) as robot:
        before = steps(pins(fresh))
        thread, caught = _move_in_thread(robot, 100.0)
        _wait_for_motion(fresh, before)
        robot.stop()                                    # M410, answered: no M112 needed
        thread.join(30.0)
        assert isinstance(caught[0], RobotStoppedError), caught
        stopped = settled(fresh)
        assert stopped["shoulder"] - before["shoulder"] < 100.0 * SPU["shoulder"] - 100


# ----------------------------------------------------------------------------- ADVANCED_OK off

def test_without_advanced_ok():
    with start_board(advanced_ok=False) as plain, connect(plain) as robot:
        assert robot._advanced_ok is False
        before = steps(pins(plain))
        robot.move_joints({"elbow": _unit("elbow", -6.6), "z": _unit("z", 2.2)}, speed=2.0)
        done = {n: s - before[n] for n, s in steps(pins(plain)).items()}
        assert abs(done["elbow"] + 6.6 * SPU["elbow"]) <= 1
        assert abs(done["z"] - 2.2 * SPU["z"]) <= 1
