"""DobotRobot against the real open-dobot 1.2.2 firmware on a simulated Mega 2560.

The firmware is the bundle's (``drivers.sim.boards``); the FPGA that makes the
step pulses is the harness's model, whose status gives the steps it made, signed
by the direction bits it was sent, and the servo values of its last frame. A
test that needs a fresh board (open-dobot's direction record starts at 0 after
power-up) restarts it. Skipped when the bundle or a Debian package is absent.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from drivers.rigs import load_rig
from drivers.robots.dobot import DobotRobot
from drivers.robots.dobot_protocol import COUNTER_SIGNS, gripper_value, tool_value
from drivers.robots.serial_link import RobotStoppedError

boards = pytest.importorskip("drivers.sim.boards")

DEG = math.pi / 180
RIG = load_rig("dobot")
AXES = ("base", "rear", "fore")               # the harness's names for the joints
JOINTS = tuple(j.name for j in RIG.joints)
SETTLE_S = 3.0                                # status catching up with the board (s)
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def board():
    try:
        board = boards.dobot_board()
    except boards.BoardUnavailable as error:
        pytest.skip(f"no simulated open-dobot board: {error}")
    with board:
        yield board


@pytest.fixture
def fresh(board):
    """A board just powered up (its direction record and counters at 0)."""
    board.restart()
    return board


def made(status) -> tuple[int, ...]:
    """Steps the modelled FPGA made, as the firmware's counters count them."""
    return tuple(status[a]["steps"] * sign for a, sign in zip(AXES, COUNTER_SIGNS, strict=True))


def steps_of(q) -> tuple[int, ...]:
    return tuple(round(q[j.name] * j.steps_per_unit) for j in RIG.joints)


def start_pose() -> dict[str, float]:
    return {j.name: j.start for j in RIG.joints}


def settled(board, expected, hold_s: float = 0.3):
    """The status once the steps reach ``expected``, checked again ``hold_s`` later."""
    board.wait_status(lambda s: made(s) == tuple(expected), SETTLE_S)
    time.sleep(hold_s)
    status = board.status()
    assert made(status) == tuple(expected)
    assert status["bad"] == 0 and status["overruns"] == 0
    return status


def connect(board, **options) -> DobotRobot:
    """The driver on the board; a reply may take 1 s (a loaded machine slows the board)."""
    return DobotRobot(RIG, board.port, **{"servo_wait_s": 0.0, "timeout_s": 1.0, **options})


def check_move(board, robot, start, delta, speed=0.5):
    """Move by ``delta``; counters and the FPGA's steps must both be exactly the plan."""
    robot.move_joints(delta, speed)
    target = dict(start)
    for name, change in delta.items():
        target[name] += change
    want = tuple(t - s for t, s in zip(steps_of(target), steps_of(start), strict=True))
    assert robot.counters() == steps_of(target)
    settled(board, want)
    return target


# ----------------------------------------------------------------------------- moves

@pytest.mark.parametrize("degrees", [0.5, -0.5, 1.0, -1.0, 10.0, -7.5])
@pytest.mark.parametrize("joint", JOINTS)
def test_each_joint_both_signs_on_a_fresh_board_moves_exactly(fresh, joint, degrees):
    with connect(fresh) as robot:
        check_move(fresh, robot, start_pose(), {joint: degrees * DEG})


def test_moves_back_and_forth_on_one_connection_stay_exact(fresh):
    """Every direction change, lone slices and long moves, in one session."""
    with connect(fresh) as robot:
        q, start = start_pose(), start_pose()
        for joint, degrees in [("base", 0.5), ("base", -0.5), ("base", -0.5), ("rear_arm", 5),
                               ("rear_arm", -0.5), ("forearm", -0.5), ("forearm", 2),
                               ("base", 1.0), ("base", -12.0)]:
            robot.move_joints({joint: degrees * DEG}, 0.5)
            q[joint] += degrees * DEG
            assert robot.counters() == steps_of(q)
        settled(fresh, tuple(a - b for a, b in zip(steps_of(q), steps_of(start), strict=True)))


def test_several_joints_at_once_with_a_slow_joint_that_steps_sparsely(fresh):
    """A joint with few steps over many slices has empty slices between its steps."""
    with connect(fresh) as robot:
        q = check_move(fresh, robot, start_pose(),
                       {"base": 0.1 * DEG, "rear_arm": 8 * DEG, "forearm": -3 * DEG})
        robot.move_joints({"base": -0.1 * DEG, "rear_arm": -0.3 * DEG, "forearm": 7 * DEG}, 0.3)
        q["base"] -= 0.1 * DEG
        q["rear_arm"] -= 0.3 * DEG
        q["forearm"] += 7 * DEG
        assert robot.counters() == steps_of(q)
        settled(fresh, tuple(a - b for a, b in zip(steps_of(q), steps_of(start_pose()),
                                                     strict=True)))


def test_a_host_late_with_every_slice_is_still_counted_exactly(fresh):
    """Slices that come a frame or more apart, each after idle frames (USB latency)."""
    with connect(fresh) as robot:
        send = robot._queue_slice

        def late(*args, **kwargs):
            time.sleep(0.05)                        # over two 20 ms frames
            send(*args, **kwargs)

        robot._queue_slice = late
        q = check_move(fresh, robot, start_pose(), {"base": 0.8 * DEG, "forearm": -0.6 * DEG},
                       0.1)
        start = start_pose()
        robot.move_joints({"base": -1.6 * DEG}, 0.1)
        q["base"] -= 1.6 * DEG
        assert robot.counters() == steps_of(q)
        settled(fresh, tuple(a - b for a, b in zip(steps_of(q), steps_of(start), strict=True)))


# ----------------------------------------------------------------------------- servos, stop

def test_gripper_and_tool_reach_the_idle_frames_and_nothing_steps(fresh):
    with connect(fresh) as robot:
        assert fresh.status()["grip"] == gripper_value(RIG.gripper_max_width,
                                                      RIG.gripper_max_width)
        for width, angle in [(0.0, 90 * DEG), (0.03, 45 * DEG), (0.06, 0.0), (0.01, 180 * DEG)]:
            robot.set_gripper(width)
            robot.rotate_tool(angle)
            want = (gripper_value(width, RIG.gripper_max_width), tool_value(angle))
            status = fresh.wait_status(lambda s, w=want: (s["grip"], s["tool"]) == w, SETTLE_S)
            assert made(status) == (0, 0, 0)
        check_move(fresh, robot, start_pose(), {"base": 2 * DEG})
        status = settled(fresh, (round(2 * DEG * RIG.joints[0].steps_per_unit), 0, 0))
        assert (status["grip"], status["tool"]) == want          # after a move as well
        assert (status["move_grip"], status["move_tool"]) == want


def test_stop_cuts_a_long_move_short_and_the_driver_goes_on(fresh):
    with connect(fresh) as robot:
        errors = []

        def move():
            try:
                robot.move_joints({"base": 60 * DEG}, 0.3)
            except RobotStoppedError as error:
                errors.append(error)

        thread = threading.Thread(target=move)
        thread.start()
        fresh.wait_status(lambda s: s["base"]["steps"] > 200, 10.0)
        robot.stop()
        thread.join(10.0)
        assert errors, "the move was not cut short"
        where = robot.counters()
        assert steps_of(start_pose())[0] < where[0] < steps_of(start_pose())[0] + 5330
        settled(fresh, tuple(c - s for c, s in zip(where, steps_of(start_pose()), strict=True)))
        q = dict(robot.logical)
        robot.move_joints({"base": -0.5 * DEG, "rear_arm": 0.5 * DEG})
        q["base"] -= 0.5 * DEG
        q["rear_arm"] += 0.5 * DEG
        assert robot.counters() == steps_of(q)
        settled(fresh, tuple(a - b for a, b in zip(steps_of(q), steps_of(start_pose()),
                                                     strict=True)))


def test_pointgrasp_jog_on_a_fresh_board_half_a_degree(fresh):
    """The issue's case, as a user runs it."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "jog", "--rig", "dobot",
                          "--port", fresh.port, "--joint", "base", "--by", "0.5", "--timeout", "1"],
                         capture_output=True, text=True, env=env, timeout=60, check=False)
    assert run.returncode == 0, run.stderr
    settled(fresh, (44, 0, 0))


# ----------------------------------------------------------------------------- parity
#
# The same wire-level checks against the fake open-dobot and the real 1.2.2: where they
# differ, the fake is wrong.

@pytest.fixture(params=["fake", "real"])
def wire(request):
    """A serial port on a freshly booted board, fake or real, and a raw request()."""
    import serial

    from drivers.robots.dobot_protocol import check_reply, encode_frame

    if request.param == "real":
        port, fake = request.getfixturevalue("fresh").port, None
    else:
        from drivers.sim import SimRig
        from drivers.sim.firmware import FakeOpenDobot

        fake = FakeOpenDobot(SimRig(RIG, seed=0, profile="ideal").arm, boot_delay_s=0.05)
        port = fake.port
    link = serial.Serial(port, 115200, timeout=0.05)

    def ask(command, payload=b"", size=0):
        frame, crc = encode_frame(command, payload)
        link.reset_input_buffer()
        link.write(frame)
        deadline, raw = time.monotonic() + 2.0, b""
        while len(raw) < size + 2 and time.monotonic() < deadline:
            raw += link.read(size + 2 - len(raw))
        return check_reply(crc, raw, size)

    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:           # the fake boots as the port opens
        try:
            ask(0, size=1)
            break
        except Exception:                        # noqa: BLE001 - still booting
            time.sleep(0.05)
    yield ask
    link.close()
    if fake is not None:
        fake.close()


def counters_of(ask):
    payload = ask(8, size=12)
    return tuple(int.from_bytes(payload[i:i + 4], "big", signed=True) for i in (0, 4, 8))


def queue(ask, steps, control, gripper=480, tool=0):
    from drivers.robots.dobot_protocol import encode_steps_payload

    assert ask(1, encode_steps_payload(steps, gripper, tool, control), 1) == b"\x01"


def counted(ask, before, want, timeout_s=2.0):
    """The counters' change once it stops changing (a few frames after the last slice)."""
    deadline, last = time.monotonic() + timeout_s, None
    while time.monotonic() < deadline:
        time.sleep(0.1)
        now = tuple(n - b for n, b in zip(counters_of(ask), before, strict=True))
        if now == last and now in want:
            return now
        last = now
    return last


def test_parity_answers(wire):
    assert wire(0, size=1) == b"\x40"                                  # CMD_READY
    assert wire(12, size=1) == b"\x00"                                 # FPGA board


def test_parity_a_lone_slice_in_a_new_direction_counts_with_the_old_one(wire):
    """1.2.2 counts a slice followed by idle frames with the previous slice's directions."""
    before = counters_of(wire)
    queue(wire, (44, 0, 0), 0b001)             # base +44; the record says 0 since power-up
    assert counted(wire, before, [(-44, 0, 0), (44, 0, 0)]) == (-44, 0, 0)


def test_parity_an_empty_slice_first_carries_the_direction_change(wire):
    before = counters_of(wire)
    queue(wire, (0, 0, 0), 0b101)
    queue(wire, (30, 0, 0), 0b101)
    time.sleep(0.1)                             # idle frames between: still exact
    queue(wire, (0, 0, -20), 0b101)             # the forearm's bit clear counts +, so set: -
    assert counted(wire, before, [(30, 0, -20)]) == (30, 0, -20)
