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
from drivers.robots.dobot_link import BURST_GAP_S
from drivers.robots.dobot_protocol import (
    COUNTER_SIGNS,
    RESYNC,
    DobotCommand,
    DobotReplyError,
    check_reply,
    crc16_ccitt,
    encode_frame,
    encode_steps_payload,
    gripper_value,
    period_wire,
    tool_value,
)
from drivers.robots.serial_link import RobotProtocolError, RobotStoppedError
from drivers.sim import SimRig
from drivers.sim.firmware import DOBOT_QUEUE_SIZE, FakeOpenDobot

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
    # Not overruns: a board that runs at a fraction of real time (a loaded machine) can
    # get two replies in one of its frames, which delays an SPI byte; the steps made and
    # counted are what is checked.
    assert status["bad"] == 0
    return status


def settled_at(board, q: dict) -> dict:
    """:func:`settled` at the steps from the start pose to the joint angles ``q``."""
    return settled(board, tuple(a - b for a, b in zip(steps_of(q), steps_of(start_pose()),
                                                      strict=True)))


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
        settled_at(fresh, q)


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
        settled_at(fresh, q)


def test_pointgrasp_jog_on_a_fresh_board_half_a_degree(fresh):
    """The issue's case, as a user runs it."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, "-m", "pointgrasp.cli", "jog", "--rig", "dobot",
                          "--port", fresh.port, "--joint", "base", "--by", "0.5", "--timeout", "1"],
                         capture_output=True, text=True, env=env, timeout=60, check=False)
    assert run.returncode == 0, run.stderr
    settled(fresh, (44, 0, 0))


# ----------------------------------------------------------------------------- the driver's stops

def test_stop_and_the_fault_path_write_the_stop_before_the_0xff_bytes(fresh):
    """Behind ``0xFF x 20`` in one write, 1.2.2 drops a frame about one time in three.

    Bytes that reach it between two of its serial windows are gathered, and a leading
    0xFF then drops them all (see test_parity_a_frame_behind_0xff_bytes_...): a stop
    after the 0xFF bytes was lost 9 times in 25 on this board. Three faults in a row
    each stop a running move at once.
    """
    with connect(fresh) as robot:
        writes = []
        write = robot._write

        def spy(data, text=None):
            writes.append((time.monotonic(), bytes(data)))
            write(data, text)

        robot._write = spy
        stop = encode_frame(DobotCommand.EMERGENCY_STOP)[0]
        for _ in range(2):
            start = robot._counters               # as move_joints() marks a move in flight
            robot._in_flight = (start, (start[0] + 8 * 60, *start[1:]))
            robot._queue_slice((0, 0, 0), robot._stops, 0b001)
            for _ in range(60):                   # 1.2 s of slices
                robot._queue_slice((8, 0, 0), robot._stops, 0b001)
            del writes[:]
            robot.stop()
            assert writes[0][1] == stop + RESYNC
            assert writes[1][1] == stop and writes[1][0] - writes[0][0] >= BURST_GAP_S
            if robot._fault is not None:          # the counters not settled in its budget
                break                             # (a loaded machine): stopped all the same
            where = robot.counters()
            settled(fresh, tuple(c - s for c, s in zip(where, steps_of(start_pose()),
                                                         strict=True)))
    for _ in range(3):
        with connect(fresh) as robot:
            for _ in range(60):
                robot._queue_slice((8, 0, 0), robot._stops, 0b001)
            robot._fail(robot._error(RobotProtocolError, "a fault, for the test"))
            time.sleep(0.3)
            halted = made(fresh.status())
            time.sleep(0.5)                       # the queue ran on for 1 s unless cleared
            assert made(fresh.status()) == halted, "the fault's emergency stop was lost"


# ----------------------------------------------------------------------------- parity
#
# The same raw-frame checks against the fake open-dobot (drivers.sim.firmware) and the
# real 1.2.2 on the simulated board: where they differ, the fake is wrong. "made" is
# what the FPGA got (the harness's status, the fake's fpga_status()), as the counters
# would count it; the counters are what 1.2.2 made of the FPGA's step reports.

REPLY_S = 30.0                                # one reply that comes, on a loaded machine (s):
                                              # a listen ends at the reply, so this costs nothing
QUIET_S = 0.25                                # no reply within this: none comes (s)


class Wire:
    """Raw frames to a freshly booted board, fake or real, and what its FPGA got."""

    def __init__(self, port: str, status):
        import serial

        self.link = serial.Serial(port, 115200, timeout=0.02)
        self.status = status
        self._long_at = 0.0

    def listen(self, wait_s: float = QUIET_S, size: int = 64) -> bytes:
        """Up to ``size`` bytes within ``wait_s``, and one read after it (a host not
        scheduled for a while still takes what came meanwhile)."""
        deadline, raw = time.monotonic() + wait_s, b""
        while len(raw) < size:
            late = time.monotonic() >= deadline
            raw += self.link.read(size - len(raw))
            if late:
                break
        return raw

    def send(self, data: bytes, wait_s: float = QUIET_S, size: int = 64) -> bytes:
        """Write ``data`` alone; what comes back within ``wait_s`` (or ``size`` bytes)."""
        self.link.reset_input_buffer()
        self.link.write(data)
        return self.listen(wait_s, size)

    def ask(self, command: int, payload: bytes = b"", size: int = 0) -> bytes:
        """One request and its checked reply's payload."""
        if size == 12:              # never two 14-byte replies in one frame: 1.2.2 misses one
            time.sleep(max(0.0, self._long_at + 0.1 - time.monotonic()))
        frame, crc = encode_frame(command, payload)
        self.link.reset_input_buffer()
        self.link.write(frame)
        raw = self.listen(REPLY_S, size + 2)
        if size == 12:
            self._long_at = time.monotonic()
        return check_reply(crc, raw, size)

    def counters(self) -> tuple[int, ...]:
        payload = self.ask(DobotCommand.GET_COUNTERS, size=12)
        return tuple(int.from_bytes(payload[i:i + 4], "big", signed=True) for i in (0, 4, 8))

    def slice(self, periods, control: int, gripper: int = 480, tool: int = 0) -> int:
        """CMD_STEPS with raw FPGA periods (int, or a joint's 4 wire bytes); its answer."""
        wire = b"".join(p if isinstance(p, bytes) else p.to_bytes(4, "little") for p in periods)
        body = wire + bytes([control]) + gripper.to_bytes(2, "little") + tool.to_bytes(2, "little")
        return self.ask(DobotCommand.STEPS, body, 1)[0]

    def steps(self, counts, control: int, gripper: int = 480, tool: int = 0) -> int:
        return self.slice([period_wire(c) for c in counts], control, gripper, tool)

    def made(self) -> tuple[int, ...]:
        return made(self.status())

    def wait(self, predicate, timeout_s: float = 10.0):
        """The status once ``predicate`` holds (the real one's is rewritten every 0.1 s)."""
        deadline = time.monotonic() + timeout_s
        while not predicate(status := self.status()):
            assert time.monotonic() < deadline, f"the FPGA's status stayed at {status}"
            time.sleep(0.05)
        return status

    def settled(self, want=None) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """What was made (``want``, or once it stops changing) and the counters then.

        Settled: nothing made for three FPGA frames (the last slice's report comes two
        frames after it was sent), counted in frames, not seconds, as the board may
        run slower than real time.
        """
        status = self.status() if want is None else self.wait(lambda s: made(s) == tuple(want))
        mark, since = made(status), status["frames"]
        while True:
            now = self.wait(lambda s, m=mark, f=since: made(s) != m or s["frames"] >= f + 3)
            if made(now) == mark:
                return mark, self.counters()
            mark, since = made(now), now["frames"]


def calibrate_frame(forward: int, back: int, pin: int, control: int) -> bytes:
    """CMD_CALIBRATE_JOINT: FPGA periods (little-endian, as CMD_STEPS), pin, control byte."""
    payload = forward.to_bytes(4, "little") + back.to_bytes(4, "little") + bytes([pin, control])
    return encode_frame(DobotCommand.CALIBRATE_JOINT, payload)[0]


def swapped(value: int) -> int:
    return ((value & 0xFF) << 8) | (value >> 8)


def open_wire(port: str, status, fake=None):
    wire = Wire(port, status)
    deadline = time.monotonic() + 5.0
    while True:                                  # the fake boots as the port opens
        try:
            wire.ask(DobotCommand.READY, size=1)
            break
        except DobotReplyError:
            assert time.monotonic() < deadline, "the board never answered CMD_READY"
    return wire


@pytest.fixture(params=["fake", "real"])
def wire(request):
    """Raw frames to a freshly booted board, fake or real."""
    if request.param == "real":
        board = request.getfixturevalue("fresh")
        wire = open_wire(board.port, board.status)
        yield wire
        wire.link.close()
        return
    fake = FakeOpenDobot(SimRig(RIG, seed=0, profile="ideal").arm, boot_delay_s=0.05)
    wire = open_wire(fake.port, fake.fpga_status)
    yield wire
    wire.link.close()
    fake.close()


@pytest.fixture(scope="module")
def slow_spi_board():
    """The real board with 20 us SPI bytes: at the model's 10 us the calibrator is late."""
    try:
        out = boards.build_dobot()
        board = boards.Board([str(out / "dobot_sim"), "fpga", str(out / "dobot-fpga.elf")],
                             env={"DOBOT_SIM_REALTIME": "1", "DOBOT_SIM_SPI_BYTE_US": "20"})
    except boards.BoardUnavailable as error:
        pytest.skip(f"no simulated open-dobot board: {error}")
    with board:
        yield board


# --- every command's reply

def test_parity_answers_of_every_command(wire):
    assert wire.ask(DobotCommand.READY, size=1) == b"\x40"
    assert wire.ask(DobotCommand.BOARD_VERSION, size=1) == b"\x00"      # the FPGA board
    assert wire.counters() == (0, 0, 0)                                 # 0 at power-up
    # 1.2.2 reads only the X channels, once at boot; the harness's SPI gives 0 for them
    assert wire.ask(DobotCommand.GET_ACCELS, size=12) == bytes(12)
    assert wire.ask(DobotCommand.SWITCH_TO_ACCEL_REPORT_MODE, size=12) == bytes(12)
    values = (-5, 123456, -(2**31))
    assert wire.ask(DobotCommand.SET_COUNTERS, b"".join(
        v.to_bytes(4, "big", signed=True) for v in values)) == b""     # the request's CRC
    assert wire.counters() == values
    assert wire.ask(DobotCommand.EMERGENCY_STOP) == b""
    assert wire.steps((0, 0, 0), 0) == 1
    for command in (DobotCommand.LASER_ON, DobotCommand.PUMP_ON, DobotCommand.VALVE_ON):
        assert wire.ask(command, b"\x01", 1) == b"\x01"


def test_parity_unknown_commands_and_exec_queue_get_no_reply(wire):
    assert wire.send(encode_frame(13)[0]) == b""          # the newest open-dobot's command 13
    for byte in (14, 0x80, 0xFF):
        assert wire.send(bytes([byte])) == b""           # dropped at once
    assert wire.send(bytes([DobotCommand.EXEC_QUEUE, 0, 0])) == b""   # CRC not even checked
    assert wire.ask(DobotCommand.READY, size=1) == b"\x40"


def test_parity_a_bad_crc_is_dropped_silently(wire):
    good = encode_frame(DobotCommand.STEPS, encode_steps_payload((5, 0, 0), 480, 0, 1))[0]
    assert wire.send(good[:-1] + bytes([good[-1] ^ 1])) == b""
    ready = encode_frame(DobotCommand.READY)[0]
    assert wire.send(ready[:-1] + bytes([ready[-1] ^ 0x80])) == b""
    assert wire.ask(DobotCommand.READY, size=1) == b"\x40"           # the next frame is taken
    time.sleep(0.2)
    assert wire.made() == (0, 0, 0) and wire.counters() == (0, 0, 0)


def test_parity_a_frame_in_pieces_waits_and_0xff_ends_a_partial_one(wire):
    frame, crc = encode_frame(DobotCommand.STEPS, encode_steps_payload((5, 0, 0), 480, 0, 1))
    assert wire.send(frame[:9]) == b""
    assert check_reply(crc, wire.send(frame[9:], REPLY_S, 3), 1) == b"\x01"   # no timeout
    assert wire.send(frame[:9]) == b""
    assert wire.send(encode_frame(DobotCommand.READY)[0]) == b""     # swallowed by the partial
    assert wire.send(RESYNC) == b""              # completes it (bad CRC), the rest dropped
    assert wire.ask(DobotCommand.READY, size=1) == b"\x40"
    assert wire.settled((5, 0, 0)) == ((5, 0, 0), (-5, 0, 0))   # (a lone slice: see below)


def test_parity_a_frame_behind_0xff_bytes_in_one_write_may_be_lost_before_them_never(wire):
    """Taken whenever it leads; behind 0xFF, only when 1.2.2 parses as the bytes come."""
    stop = encode_frame(DobotCommand.EMERGENCY_STOP)[0]
    for _ in range(4):
        assert wire.send(stop + RESYNC, REPLY_S, 2) == stop[-2:]
    ready, crc = encode_frame(DobotCommand.READY)
    answered = [wire.send(RESYNC + ready, 0.1, 3) == b"\x40" + crc16_ccitt(
        b"\x40", crc).to_bytes(2, "big") for _ in range(12)]
    assert any(answered)                          # the fake always; 1.2.2 in about 2 of 3


# --- slices

def test_parity_steps_per_slice_are_500000_over_the_period(wire):
    slices = [(500000, 250000, 166666), (11363, 1666, 684), (499, 500, 0),
              (period_wire(0), 500001, 999)]      # the driver's "no steps" value
    assert wire.steps((0, 0, 0), 0b111) == 1     # the directions first (see below)
    for periods in slices:
        assert wire.slice(periods, 0b111) == 1
    # 1, 44 (44.003), 1002, 0; 2, 300 (300.1), 1000, 0; 3, 730 (730.99), 0, 500
    assert wire.settled((1047, 1302, -1233)) == ((1047, 1302, -1233), (1047, 1302, -1233))


def test_parity_a_slice_is_counted_two_frames_after_it_is_sent(wire):
    timely, total = 0, 0
    assert wire.steps((0, 0, 0), 0b001) == 1
    for _ in range(6):
        before = wire.counters()
        time.sleep(0.12)                          # so the next counters need no spacing
        sent = time.monotonic()
        assert wire.steps((3, 0, 0), 0b001) == 1
        now = wire.counters()
        if time.monotonic() - sent < 0.03:        # at most one frame boundary since
            timely += 1
            assert now == before
        total += 3
        assert wire.settled((total, 0, 0)) == ((total, 0, 0), (total, 0, 0))
    if not timely:
        pytest.skip("the host was never quick enough to look within a frame")


def test_parity_the_queue_holds_199_slices_and_refuses_the_200th(wire):
    """Held by a calibration at speed 0 (it runs instead of the queue) to fill it exactly."""
    hold = calibrate_frame(0, 0, pin=0, control=0b000)
    assert wire.send(hold, REPLY_S, 2) == hold[-2:]
    for _ in range(DOBOT_QUEUE_SIZE - 1):
        assert wire.steps((1, 0, 0), 0b001) == 1
    assert wire.steps((1, 0, 0), 0b001, gripper=300, tool=700) == 0     # full
    assert wire.ask(DobotCommand.LASER_ON, b"\x01", 1) == b"\x00"
    time.sleep(0.2)
    assert wire.made() == (0, 0, 0) and wire.counters() == (0, 0, 0)
    assert wire.ask(DobotCommand.EMERGENCY_STOP) == b""                # clears it, and the hold
    # A refused slice's servo values are kept all the same: the idle frames carry them.
    wire.wait(lambda s: (s["grip"], s["tool"]) == (swapped(300), swapped(700)))
    assert wire.steps((5, 0, 0), 0b001) == 1
    # Counted with the calibration slices' direction byte (0): they went through writeSpi.
    assert wire.settled((5, 0, 0)) == ((5, 0, 0), (-5, 0, 0))


def test_parity_emergency_stop_clears_the_queue_the_counters_say_what_ran(wire):
    assert wire.steps((0, 0, 0), 0b001) == 1
    for _ in range(150):                          # 3 s of slices
        assert wire.steps((10, 0, 0), 0b001) == 1
    wire.wait(lambda s: made(s)[0] >= 100)
    assert wire.ask(DobotCommand.EMERGENCY_STOP) == b""
    done, counters = wire.settled()               # (all 150, if the host was slower)
    assert counters == done and done[0] % 10 == 0 and 100 <= done[0] <= 1500
    # The direction record outlives the stop: a lone slice the other way counts as +.
    assert wire.steps((7, 0, 0), 0b000) == 1
    assert wire.settled((done[0] - 7, 0, 0)) == ((done[0] - 7, 0, 0), (done[0] + 7, 0, 0))


# --- calibration, switches, servos

def test_parity_calibrate_joint_answers_clears_the_queue_refuses_joint_3(wire):
    """With a pin of 13 or more 1.2.2 clears the queue and answers, and starts nothing."""
    illegal = calibrate_frame(5000, 5000, pin=0, control=0b011)
    assert wire.send(illegal) == b""                       # joint 3: no reply, nothing
    assert wire.steps((0, 0, 0), 0b001) == 1
    for _ in range(100):
        assert wire.steps((10, 0, 0), 0b001) == 1
    wire.wait(lambda s: made(s)[0] >= 50)
    unknown_pin = calibrate_frame(50000, 50000, pin=13, control=0b100)
    assert wire.send(unknown_pin, REPLY_S, 2) == unknown_pin[-2:]
    done, counters = wire.settled()               # (all 100, if the host was slower)
    assert counters == done and 50 <= done[0] <= 1000
    assert wire.steps((10, 0, 0), 0b001) == 1     # no calibrator holds the queue
    assert wire.settled((done[0] + 10, 0, 0)) == ((done[0] + 10, 0, 0),) * 2


@pytest.fixture(params=["fake", "real"])
def calibrating(request):
    """A fresh board, fake or real (20 us SPI bytes: see slow_spi_board)."""
    if request.param == "real":
        board = request.getfixturevalue("slow_spi_board")
        board.restart()
        wire = open_wire(board.port, board.status)
    else:
        fake = FakeOpenDobot(SimRig(RIG, seed=0, profile="ideal").arm, boot_delay_s=0.05)
        wire = open_wire(fake.port, fake.fpga_status)
    yield wire
    wire.link.close()
    if request.param == "fake":
        fake.close()


def test_parity_calibration_runs_the_joint_until_the_emergency_stop(calibrating):
    """No limit switch is wired: the calibrator runs until stopped.

    Forward: the joint's period, the way control bit 2 says; with bit 4 (a low pin is
    "hit") it backs off at once, always with direction bit 0. Its slices carry the
    servo values of the last CMD_STEPS as received: on a fresh board 0xe001 (480 as
    the idle frames would swap it).
    """
    wire = calibrating
    forward = calibrate_frame(50000, 25000, pin=0, control=0b00100)    # base, 10 a frame
    assert wire.send(forward, REPLY_S, 2) == forward[-2:]
    status = wire.wait(lambda s: made(s)[0] >= 100)
    assert (status["move_grip"], status["move_tool"]) == (0xE001, 0)
    assert wire.ask(DobotCommand.EMERGENCY_STOP) == b""
    done, counters = wire.settled()
    assert counters == done and done[0] % 10 == 0 and done[1:] == (0, 0)
    back = calibrate_frame(50000, 25000, pin=0, control=0b10101)       # rear arm, backing
    assert wire.send(back, REPLY_S, 2) == back[-2:]
    wire.wait(lambda s: made(s)[1] <= -100)
    assert wire.ask(DobotCommand.EMERGENCY_STOP) == b""
    again, counters = wire.settled()
    assert counters == again and again[0] == done[0] and again[1] % 20 == 0


def test_parity_laser_pump_and_valve_are_queued_and_take_a_frame_of_their_own(wire):
    """A switch at the head of the queue runs in a frame in which the Mega sends nothing."""
    bad = wire.status()["bad"]
    for command in (DobotCommand.LASER_ON, DobotCommand.PUMP_ON, DobotCommand.VALVE_ON):
        for on in (b"\x01", b"\x00"):
            assert wire.ask(command, on, 1) == b"\x01"
    status = wire.wait(lambda s: s["bad"] > bad)
    time.sleep(0.2)
    assert 1 <= wire.status()["bad"] - bad <= 6 and made(status) == (0, 0, 0)


def test_parity_idle_frames_carry_the_last_slices_servo_values_swapped(wire):
    wire.wait(lambda s: s["frames"] > 0)
    assert (wire.status()["grip"], wire.status()["tool"]) == (480, 0)  # 0xe001 swapped
    assert wire.steps((0, 0, 0), 0b000, gripper=300, tool=700) == 1
    wire.wait(lambda s: (s["grip"], s["tool"]) == (swapped(300), swapped(700)))
    assert wire.steps((20, 0, 0), 0b000, gripper=208, tool=512) == 1
    status = wire.wait(lambda s: (s["grip"], s["tool"]) == (swapped(208), 2))
    assert (status["move_grip"], status["move_tool"]) == (208, 512)
    # The driver's way out: an empty slice with the values swapped ends each batch.
    assert wire.steps((0, 0, 0), 0b000, gripper=swapped(208), tool=swapped(512)) == 1
    wire.wait(lambda s: (s["grip"], s["tool"]) == (208, 512))
    assert wire.settled((-20, 0, 0)) == ((-20, 0, 0), (-20, 0, 0))


# --- direction bookkeeping: a slice is counted with the byte of the slice sent before it
#     whenever the frame after it carries no slice (writeSpiRest leaves the record alone)

def test_parity_a_lone_slice_in_a_new_direction_counts_with_the_old_one(wire):
    assert wire.steps((44, 0, 0), 0b001) == 1    # the record says 0 since power-up
    assert wire.settled((44, 0, 0)) == ((44, 0, 0), (-44, 0, 0))


def test_parity_an_empty_slice_first_carries_the_direction_change(wire):
    assert wire.steps((0, 0, 0), 0b101) == 1
    assert wire.steps((30, 0, 0), 0b101) == 1
    time.sleep(0.1)                               # idle frames between: still exact
    assert wire.steps((0, 0, 20), 0b101) == 1     # the forearm's set bit counts -
    assert wire.settled((30, 0, -20)) == ((30, 0, -20), (30, 0, -20))


def test_parity_two_slices_with_idle_frames_between(wire):
    assert wire.steps((30, 0, 0), 0b001) == 1
    wire.wait(lambda s: made(s) == (30, 0, 0))   # idle frames: the first counts with 0
    assert wire.steps((20, 0, 0), 0b001) == 1     # the second with the first's byte
    assert wire.settled((50, 0, 0)) == ((50, 0, 0), (-10, 0, 0))


def test_parity_direction_changes_on_several_joints_at_once(wire):
    assert wire.steps((0, 0, 0), 0b111) == 1
    assert wire.steps((10, 20, 30), 0b111) == 1
    made_, counted = wire.settled((10, 20, -30))
    assert counted == (10, 20, -30)
    assert wire.steps((5, 5, 5), 0b000) == 1      # all three turn: counted the old way
    assert wire.settled((5, 15, -25)) == ((5, 15, -25), (15, 25, -35))
    assert wire.steps((7, 7, 7), 0b010) == 1      # base, forearm keep; rear arm turns
    assert wire.settled((-2, 22, -18)) == ((-2, 22, -18), (8, 18, -28))


def test_parity_set_counters_leaves_the_direction_record_alone(wire):
    values = (100, -200, 300)
    assert wire.ask(DobotCommand.SET_COUNTERS, b"".join(
        v.to_bytes(4, "big", signed=True) for v in values)) == b""
    assert wire.steps((10, 10, 10), 0b111) == 1   # a lone slice: the record is still 0
    assert wire.settled((10, 10, -10)) == ((10, 10, -10), (90, -210, 310))
