"""DobotRobot end to end against the fake open-dobot firmware on a pseudo-terminal.

Every test drives the real simulated Dobot (profile "ideal") through
:class:`~drivers.sim.firmware.FakeOpenDobot`; :class:`ArmProbe` records what the
firmware asked of the arm. Line faults come from :class:`FlakyPort`, which
corrupts, cuts or drops the frames the driver writes, or the replies it reads.
"""

from __future__ import annotations

import math
import os
import threading
import time
import tty
from contextlib import contextmanager

import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from drivers.errors import DriverError
from drivers.robots.base import JointLimitError, Robot
from drivers.robots.dobot import DEFAULT_RETRIES, DEFAULT_TIMEOUT_S, STOP_BUDGET_S, DobotRobot
from drivers.robots.dobot_link import DRAIN_LIMIT_S, RESYNC_QUIET_S, read_exactly
from drivers.robots.dobot_protocol import (
    GRIPPER_RANGE,
    MAX_EXACT_SLICE_STEPS,
    RESYNC,
    SLICE_S,
    DobotCommand,
    DobotReplyError,
    check_reply,
    crc16_ccitt,
    decode_steps_payload,
    encode_frame,
    encode_steps_payload,
    gripper_value,
    idle_servo_value,
    period_wire,
    plan_slices,
    slice_steps_of_wire,
    tool_value,
)
from drivers.robots.serial_link import (
    RobotFaultedError,
    RobotLimitError,
    RobotLinkError,
    RobotProtocolError,
    RobotStoppedError,
    RobotTimeoutError,
)
from drivers.sim import SimRig, load_rig
from drivers.sim.firmware import DOBOT_QUEUE_SIZE, FakeOpenDobot
from drivers.sim.firmware import crc16_ccitt as firmware_crc
from drivers.sim.firmware.dobot import _DobotBoard
from tests.drivers.arm_probe import ArmProbe

DEG = math.pi / 180
SPU = 88.889 / DEG                     # the Dobot rig's steps per rad

# Timing. The driver promises a fault within 1 s on a babbling or silent port, and a
# stop() that returns within 1 s whatever the port does. The tests allow LOAD_FACTOR
# times the designed bound: far below a hang or an ignored deadline, and above what
# a loaded 2-core CI machine adds. test_the_deadlines_keep_the_promise_on_paper checks
# the design itself against the promise, without a clock.
PROMISE_S = 1.0
LOAD_FACTOR = 3
FAULT_BOUND_S = LOAD_FACTOR * PROMISE_S


class FlakyPort:
    """A pyserial port that spoils frames as ``plan`` says.

    One ``plan`` entry per frame written (resync bytes pass untouched): None
    sends it as is, ``("flip", bit)`` flips one bit, ``("cut", keep)`` sends only
    the first ``keep`` bytes, ``("drop",)`` sends nothing, ``("noise", data)``
    sends ``data`` (bytes the board drops at once) before the frame. ``spoiled``
    counts the frames the board cannot have taken, ``noisy`` the noise before
    good frames. ``garble_reply`` flips a bit of the next reply read for that
    command byte. A write always reports the whole frame taken, as a port does
    when the line (not the port) spoils it.
    """

    def __init__(self, port, plan=()):
        self._port = port
        self.plan = list(plan)
        self.spoiled = 0
        self.noisy = 0
        self.garble_reply: int | None = None
        self._last_command: int | None = None

    def __getattr__(self, name):
        return getattr(self._port, name)

    def write(self, data: bytes):
        if data == RESYNC or not self.plan:
            self._last_command = data[0] if data != RESYNC else self._last_command
            return self._port.write(data)
        self._last_command = data[0]
        action = self.plan.pop(0)
        if action is None:
            return self._port.write(data)
        if action[0] == "noise":
            self.noisy += 1
            self._port.write(action[1] + data)
            return len(data)
        if action[0] == "cut" and action[1] >= len(data):
            return self._port.write(data)                       # nothing to cut
        self.spoiled += 1
        if action[0] == "flip":
            body = bytearray(data)
            body[(action[1] // 8) % len(body)] ^= 1 << (action[1] % 8)
            self._port.write(bytes(body))
        elif action[0] == "cut":
            self._port.write(data[:action[1]])
        return len(data)                                        # (or dropped on the way)

    def read(self, size: int = 1) -> bytes:
        data = self._port.read(size)
        if data and self.garble_reply is not None and self._last_command == self.garble_reply:
            self.garble_reply = None
            data = bytes([data[0] ^ 0x10]) + data[1:]
        return data


@pytest.fixture
def dobot():
    return SimRig(load_rig("dobot"), seed=0, profile="ideal")


@contextmanager
def connected(sim, arm=None, firmware=None, **options):
    """A FakeOpenDobot on ``arm`` (default the rig's) and a DobotRobot on its port.

    The default ``timeout_s`` of 1 s is far above what the fake needs: where a test
    is not about timeouts, a loaded machine that leaves the fake's threads waiting
    for a few hundred ms must not look like a board that failed.
    """
    firmware = {"time_scale": 0.0, "boot_delay_s": 0.05, **(firmware or {})}
    options = {"timeout_s": 1.0, "servo_wait_s": 0.0, **options}
    with FakeOpenDobot(arm or sim.arm, **firmware) as fw:
        robot = DobotRobot(sim.rig, fw.port, **options)
        try:
            yield fw, robot
        finally:
            robot.close()


def wait_until(condition, timeout_s: float = 2.0) -> bool:
    """Poll ``condition()`` until true or ``timeout_s``; its last value."""
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def start_steps(rig) -> tuple[int, ...]:
    return tuple(round(j.start * j.steps_per_unit) for j in rig.joints)


def when(condition, action, timeout_s: float = 10.0) -> threading.Thread:
    """In a thread: ``action()`` as soon as ``condition()`` holds (never after ``timeout_s``).

    Faults land at a point of the protocol (say, once the board holds a whole move)
    rather than at a wall-clock time that a loaded machine may reach anywhere.
    """
    def watch():
        if wait_until(condition, timeout_s):
            action()

    thread = threading.Thread(target=watch, daemon=True)
    thread.start()
    return thread


def slices_of(degrees: float, speed: float) -> int:
    """Slices the driver plans for a base move of ``degrees`` at ``speed`` (60 deg/s max)."""
    cap = math.floor(speed * 60 * 88.889 * SLICE_S)
    return math.ceil(round(degrees * 88.889) / cap)


# ----------------------------------------------------------------------------- happy path

def test_connects_and_sets_the_counters_to_the_start_pose(dobot):
    with connected(dobot) as (fw, robot):
        assert isinstance(robot, Robot)
        assert robot.joint_names == ("base", "rear_arm", "forearm")
        assert robot.board_version == 0
        assert robot.counters() == start_steps(dobot.rig)
        assert robot.accelerometers() == (0,) * 6
        assert robot.last_command == "CMD_GET_ACCELS"
        assert fw.boots == 1


def test_move_joints_slices_the_move_and_the_joints_turn_by_the_requested_amount(dobot):
    probe = ArmProbe(dobot.arm)
    start = dobot.joint_positions()
    delta = {"base": 10 * DEG, "rear_arm": -5 * DEG, "forearm": 7 * DEG}
    with connected(dobot, arm=probe) as (_, robot):
        robot.move_joints(delta, speed=1.0)
        truth = dobot.joint_positions()
        for name, change in delta.items():
            assert truth[name] - start[name] == pytest.approx(change, abs=2 / SPU)
        expected = tuple(round((dobot.rig.start[n] + delta.get(n, 0)) * SPU)
                         for n in robot.joint_names)
        assert robot.counters() == expected
        assert robot.logical_position() == pytest.approx(
            {n: dobot.rig.start[n] + delta[n] for n in delta}, abs=1e-12)
        # 60 deg/s: at most 106 steps per 20 ms slice; base's 889 steps take 9 slices,
        # between an empty one with the move's directions (unknown on connection) and
        # the empty one that sets the idle frames' servos (it may run after the return).
        assert wait_until(lambda: len(probe.moves()) == robot.stats.slices == 9 + 2)
        moves = probe.moves()
        assert not any(moves[0][0].values()) and not any(moves[-1][0].values())
        assert all(duration == 0.020 for _, duration in moves)
        assert all(abs(s) <= 106 for steps, _ in moves for s in steps.values())
        total = {n: sum(steps[n] for steps, _ in moves) for n in robot.joint_names}
        assert total == {n: e - s for n, e, s in zip(robot.joint_names, expected,
                                                     start_steps(dobot.rig), strict=True)}
        robot.move_joints({"base": -10 * DEG}, speed=0.25)             # 26 steps per slice
        back = 11 + 1 + math.ceil(889 / 26) + 1                        # base turns back
        assert wait_until(lambda: len(probe.moves()) == back)
        robot.move_joints({"base": -1 * DEG}, speed=0.25)              # the same way: no
        assert wait_until(lambda: len(probe.moves()) == back + 4 + 1)  # empty slice first


def test_sub_step_moves_are_remembered_until_they_add_up(dobot):
    with connected(dobot) as (_, robot):
        requests = robot.stats.requests
        for _ in range(2):
            robot.move_joints({"base": 0.2 / SPU}, speed=1.0)
        assert robot.stats.requests == requests                       # 0.4 step: nothing sent
        robot.move_joints({"base": 0.2 / SPU}, speed=1.0)
        assert robot.counters()[0] == 1                                # 0.6 rounds to 1
        for _ in range(9):
            robot.move_joints({"base": 0.2 / SPU}, speed=1.0)
        assert robot.counters()[0] == round(12 * 0.2)


def test_servos_and_switches(dobot):
    probe = ArmProbe(dobot.arm)
    width = dobot.rig.gripper_max_width
    with connected(dobot, arm=probe) as (fw, robot):
        robot.set_gripper(0.0)
        assert wait_until(lambda: ("set_gripper", 0.0) in probe.calls)
        # The last slice carries the set-points byte-swapped, for 1.2.2's idle frames.
        assert robot.last_command == f"CMD_STEPS base=+0 rear_arm=+0 forearm=+0 dir=000 " \
                                     f"gripper={idle_servo_value(GRIPPER_RANGE[0])} tool=0"
        robot.rotate_tool(math.pi / 2)
        assert wait_until(lambda: ("set_tool", math.pi / 2) in probe.calls)
        robot.set_gripper(width)
        assert wait_until(lambda: ("set_gripper", width) in probe.calls)
        robot.move_joints({"base": 1 * DEG})                          # servos ride along
        # Each batch's last slice carries them byte-swapped for 1.2.2's idle frames: its
        # own frame turns the servos away for 20 ms, the idle frames bring them back.
        assert wait_until(lambda: [c for c in probe.calls if c[0] == "set_tool"][-1]
                          == ("set_tool", math.pi / 2))
        assert [c for c in probe.calls if c[0] == "set_gripper"][-1] == ("set_gripper", width)
        with pytest.raises(RobotLimitError, match="gripper width"):
            robot.set_gripper(-0.001)
        with pytest.raises(RobotLimitError, match="tool angle"):
            robot.rotate_tool(4.0)
        for switch, state in ((robot.set_laser, "laser_on"), (robot.set_pump, "pump_on"),
                              (robot.set_valve, "valve_on")):
            switch(True)
            assert wait_until(lambda state=state: getattr(fw, state))
        robot.set_pump(False)
        assert wait_until(lambda: not fw.pump_on) and fw.laser_on and fw.valve_on
        assert robot.last_command == "CMD_PUMP_ON 0"


def test_set_position_sets_the_counters_and_moves_go_on_from_there(dobot):
    with connected(dobot) as (_, robot):
        robot.set_position({"base": 20 * DEG})
        assert robot.counters() == (round(20 * DEG * SPU), *start_steps(dobot.rig)[1:])
        before = dobot.joint_positions()["base"]
        robot.move_joints({"base": -5 * DEG}, speed=1.0)
        assert dobot.joint_positions()["base"] - before == pytest.approx(-5 * DEG, abs=2 / SPU)
        assert robot.logical_position()["base"] == pytest.approx(15 * DEG)
        with pytest.raises(RobotLimitError):
            robot.set_position({"rear_arm": 90 * DEG})


def test_move_past_a_soft_limit_is_refused_before_sending_and_nothing_moves(dobot):
    probe = ArmProbe(dobot.arm)
    with connected(dobot, arm=probe) as (fw, robot):
        requests = robot.stats.requests
        with pytest.raises(RobotLimitError) as caught:
            robot.move_joints({"base": 5 * DEG, "rear_arm": 60 * DEG})
        assert isinstance(caught.value, JointLimitError)
        assert "rear_arm would reach 90.00 deg" in str(caught.value) and fw.port in str(
            caught.value)
        assert caught.value.command.startswith("CMD_STEPS base=+444 rear_arm=+5333")
        assert robot.stats.requests == requests and probe.moves() == []
        with pytest.raises(ValueError, match="speed"):
            robot.move_joints({"base": 0.1}, speed=3)
        assert robot.faulted is None


def test_a_full_queue_is_waited_out_and_the_move_is_exact(dobot):
    class HoldFirstSlice(ArmProbe):
        """The board's first slice waits until the driver has met a full queue.

        So the queue fills however slowly a loaded machine runs the driver.
        """

        robot = None

        def move_steps(self, steps, duration_s, **options):
            if not self.moves():
                wait_until(lambda: self.robot.stats.queue_full > 0, 10.0)
            super().move_steps(steps, duration_s, **options)

    probe = HoldFirstSlice(dobot.arm)
    start = dobot.joint_positions()["base"]
    # 5 ms per slice; a timeout_s of 1 s gives the held board time to run again before
    # the driver calls the full queue a board that runs no slices.
    with connected(dobot, arm=probe, firmware={"time_scale": 0.25}, timeout_s=1.0) as (
            _, robot):
        probe.robot = robot
        robot.move_joints({"base": 80 * DEG}, speed=0.25)              # 274 slices
        assert robot.stats.slices == slices_of(80, 0.25) + 2 > DOBOT_QUEUE_SIZE
        assert robot.stats.queue_full > 0
        assert robot.counters()[0] == round(80 * DEG * SPU)
    assert dobot.joint_positions()["base"] - start == pytest.approx(80 * DEG, abs=2 / SPU)


# ----------------------------------------------------------------------------- line faults

def test_a_frame_the_board_drops_is_resent_once(dobot):
    probe = ArmProbe(dobot.arm)
    with connected(dobot, arm=probe, timeout_s=0.5) as (_, robot):    # 3 frames time out
        robot._serial = FlakyPort(robot._serial, [None, ("flip", 8 * 19 + 3), ("cut", 9),
                                                  ("drop",), ("noise", b"\x80\xfe")])
        robot.move_joints({"base": 4 * DEG}, speed=1.0)                # 4 slices
        assert robot.stats.resends == 3
        assert robot.counters()[0] == round(4 * DEG * SPU)
        assert sum(steps["base"] for steps, _ in probe.moves()) == round(4 * DEG * SPU)


def test_a_garbled_reply_to_a_query_is_asked_again(dobot):
    with connected(dobot) as (_, robot):
        robot._serial = FlakyPort(robot._serial)
        robot._serial.garble_reply = DobotCommand.GET_COUNTERS
        assert robot.counters() == start_steps(dobot.rig)
        assert robot.stats.resends == 1 and robot.faulted is None


def test_a_garbled_reply_to_steps_is_a_fault_and_stops_the_arm(dobot):
    with connected(dobot) as (fw, robot):
        robot._serial = FlakyPort(robot._serial)
        robot._serial.garble_reply = DobotCommand.STEPS
        with pytest.raises(RobotProtocolError, match="whether the board took") as caught:
            robot.move_joints({"base": 2 * DEG})
        assert caught.value.command.startswith("CMD_STEPS base=+") and fw.port in str(
            caught.value)
        with pytest.raises(RobotFaultedError, match="connect again"):
            robot.counters()


def test_counters_that_moved_behind_the_drivers_back_mean_a_reset(dobot):
    with connected(dobot) as (_, robot):
        frame, _ = encode_frame(DobotCommand.SET_COUNTERS, bytes(12))   # as after a power-up
        robot._serial.write(frame)
        time.sleep(0.05)
        with pytest.raises(RobotProtocolError, match="reset"):
            robot.move_joints({"base": 1 * DEG})


# ----------------------------------------------------------------------------- faults

def test_stop_from_another_thread_cuts_a_move_short_and_the_driver_goes_on(dobot):
    probe = ArmProbe(dobot.arm)
    with connected(dobot, arm=probe, firmware={"time_scale": 1.0}) as (_, robot):
        start = dobot.joint_positions()["base"]
        stopped_at = []

        def stop():
            stopped_at.append(time.monotonic())
            robot.stop()

        # Once the arm is under way: 5 of the move's 135 slices (2.7 s) ran.
        stopper = when(lambda: len(probe.moves()) >= 5, stop)
        with pytest.raises(RobotStoppedError, match="cut short by stop"):
            robot.move_joints({"base": 80 * DEG}, speed=0.5)
        assert time.monotonic() - stopped_at[0] < FAULT_BOUND_S
        stopper.join()
        done = robot.counters()[0]
        assert 0 < done < round(80 * DEG * SPU)
        assert robot.logical_position()["base"] == pytest.approx(done / SPU)
        assert dobot.joint_positions()["base"] - start == pytest.approx(done / SPU,
                                                                        abs=2 / SPU)
        robot.move_joints({"base": -done / SPU}, speed=2.0)             # usable after a stop
        assert robot.counters()[0] == 0


def test_a_port_that_disappears_mid_move_raises_promptly(dobot):
    probe = ArmProbe(dobot.arm)
    with connected(dobot, arm=probe, firmware={"time_scale": 1.0},
                   timeout_s=DEFAULT_TIMEOUT_S) as (fw, robot):
        closed_at = []

        def vanish():
            closed_at.append(time.monotonic())
            fw.close()

        closer = when(lambda: len(probe.moves()) >= 3, vanish)        # under way
        with pytest.raises((RobotLinkError, RobotTimeoutError)) as caught:
            robot.move_joints({"base": 80 * DEG}, speed=0.5)           # 2.7 s
        assert time.monotonic() - closed_at[0] < FAULT_BOUND_S
        closer.join()
        assert caught.value.port == fw.port and fw.port in str(caught.value)
        assert caught.value.command.startswith("CMD_")
        with pytest.raises(RobotFaultedError):
            robot.move_joints({"base": 0.01})


def test_replies_that_never_come_time_out_and_stop_the_arm(dobot):
    with connected(dobot, firmware={"time_scale": 1.0}, timeout_s=0.1, retries=2) as (fw,
                                                                                     robot):
        start = dobot.joint_positions()["base"]
        mark, slices, muted_at = len(fw.received), slices_of(80, 0.5), []

        def mute():
            muted_at.append(time.monotonic())
            fw.inject("silent")                                        # the board goes mute

        # Once the board holds the whole move (2.7 s), which it has only begun to run:
        # the driver is waiting for the counters.
        muter = when(lambda: steps_taken_since(fw, mark) == slices + 2, mute)
        with pytest.raises(RobotTimeoutError, match="no valid reply in 3 tries") as caught:
            robot.move_joints({"base": 80 * DEG}, speed=0.5)
        assert time.monotonic() - muted_at[0] < FAULT_BOUND_S
        muter.join()
        assert caught.value.command == "CMD_GET_COUNTERS"
        # The emergency stop cleared the queue: the arm comes to rest short of the target.
        assert wait_until(lambda: fw.emergency_stops > 0)
        positions = [dobot.joint_positions()["base"]]

        def at_rest():
            positions.append(dobot.joint_positions()["base"])
            return positions[-1] == positions[-2]

        assert wait_until(lambda: time.sleep(5 * SLICE_S) or at_rest(), 5.0)
        assert 0 < positions[-1] - start < (80 - 1) * DEG


def test_an_arm_that_stops_moving_is_a_timeout(dobot):
    with connected(dobot, timeout_s=0.2) as (_, robot):
        dobot.arm.halt()
        with pytest.raises(RobotTimeoutError, match="did not finish in time"):
            robot.move_joints({"base": 5 * DEG}, speed=1.0)


def test_a_silent_port_times_out_at_connection():
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        port = os.ttyname(slave)
        t0 = time.monotonic()
        with pytest.raises(RobotTimeoutError, match="no answer to CMD_READY") as caught:
            DobotRobot(load_rig("dobot"), port, timeout_s=0.1, boot_timeout_s=0.3)
        # Designed: the boot timeout, then at most one more try and its resync.
        assert time.monotonic() - t0 < LOAD_FACTOR * (0.3 + 0.1 + DRAIN_LIMIT_S)
        assert caught.value.command == "CMD_READY" and port in str(caught.value)
    finally:
        os.close(slave)
        os.close(master)


def test_fake_open_dobot_brings_the_arm_to_rest_when_a_stop_lands_mid_slice(dobot):
    """drivers.sim.firmware fix: a stop during a slice that expected more left the arm moving."""
    import serial

    class StopDuringSlice(ArmProbe):
        def move_steps(self, steps, duration_s, **options):
            if len(self.moves()) == 3:                       # queue not empty: no settle
                host.write(encode_frame(DobotCommand.EMERGENCY_STOP)[0])
                assert wait_until(lambda: not fw._board._queue)
            super().move_steps(steps, duration_s, **options)

    probe = StopDuringSlice(dobot.arm)
    start = dobot.joint_positions()["base"]
    with FakeOpenDobot(probe, time_scale=1.0, boot_delay_s=0.05) as fw:
        host = serial.Serial(fw.port, 115200, timeout=1.0)
        try:
            assert wait_until(lambda: fw.boots == 1)         # the boot
            piece = encode_steps_payload((100, 0, 0), GRIPPER_RANGE[1], 0)
            for _ in range(20):
                host.write(encode_frame(DobotCommand.STEPS, piece)[0])
            assert wait_until(lambda: len(probe.moves()) == 5)   # 4 slices, then the rest
            time.sleep(0.1)
        finally:
            host.close()
    assert probe.moves()[-1] == ({"base": 0, "rear_arm": 0, "forearm": 0}, 0.0)
    assert sum(steps["base"] for steps, _ in probe.moves()) == 400
    assert dobot.joint_positions()["base"] - start == pytest.approx(400 / SPU, abs=0.5 / SPU)


# ----------------------------------------------------------------------------- properties

def test_crc_and_wire_values_of_the_driver():
    assert crc16_ccitt(b"123456789") == 0x29B1
    assert period_wire(0) == bytes.fromhex("0242f000") and slice_steps_of_wire(period_wire(0)) == 0
    assert period_wire(1200) == (416).to_bytes(4, "little")
    assert gripper_value(0, 0.06) == 208 and gripper_value(0.06, 0.06) == 480
    assert tool_value(math.pi / 2) == 512
    assert all(slice_steps_of_wire(period_wire(n)) == n for n in range(MAX_EXACT_SLICE_STEPS + 1))
    assert slice_steps_of_wire(period_wire(MAX_EXACT_SLICE_STEPS + 1)) != MAX_EXACT_SLICE_STEPS + 1


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=64), seed=st.integers(0, 0xFFFF))
def test_crc_matches_the_firmwares(data, seed):
    assert crc16_ccitt(data, seed) == firmware_crc(data, seed)


@settings(max_examples=300, deadline=None)
@given(command=st.sampled_from(list(DobotCommand)), request=st.binary(max_size=17),
       payload=st.binary(max_size=12), bit=st.integers(0, 8 * 14 - 1),
       garbage=st.binary(min_size=14, max_size=14))
def test_reply_check_rejects_every_bit_error_and_wrong_length(command, request, payload, bit,
                                                              garbage):
    _, request_crc = encode_frame(command, request)
    raw = payload + crc16_ccitt(payload, request_crc).to_bytes(2, "big")
    assert check_reply(request_crc, raw, len(payload)) == payload
    flipped = bytearray(raw)
    flipped[(bit // 8) % len(raw)] ^= 1 << (bit % 8)
    with pytest.raises(DobotReplyError, match="CRC"):
        check_reply(request_crc, bytes(flipped), len(payload))
    with pytest.raises(DobotReplyError, match="bytes instead"):
        check_reply(request_crc, raw[:-1], len(payload))
    with pytest.raises(DobotReplyError, match="bytes instead"):
        check_reply(request_crc, raw + b"\x00", len(payload))
    garbage = garbage[:len(raw)]
    assume(garbage != raw)
    with pytest.raises(DobotReplyError):
        check_reply(request_crc, garbage, len(payload))


@settings(max_examples=300, deadline=None)
@given(reply=st.binary(min_size=1, max_size=14), extra=st.binary(max_size=20),
       cuts=st.lists(st.integers(0, 40), max_size=8), arrived=st.integers(0, 14),
       silent=st.booleans())
def test_replies_are_gathered_from_any_split_and_never_overread(reply, extra, cuts, arrived,
                                                                silent):
    stream = reply[:arrived] if silent else reply + extra    # silent: the rest never comes
    points = sorted({0, len(stream), *(c % (len(stream) + 1) for c in cuts)})
    pieces = [stream[a:b] for a, b in zip(points, points[1:], strict=False)]
    available = bytearray()
    ticks = iter(range(10**6))

    def read(size: int) -> bytes:                      # one more piece arrives per read
        if pieces:
            available.extend(pieces.pop(0))
        out = bytes(available[:size])
        del available[:size]
        return out

    got = read_exactly(read, len(reply), deadline=500, clock=lambda: next(ticks))
    if silent:
        assert got == reply[:arrived]
    else:
        assert got == reply
        assert bytes(available) + b"".join(pieces) == extra    # the rest stays unread


@settings(max_examples=300, deadline=None)
@given(steps=st.lists(st.integers(-MAX_EXACT_SLICE_STEPS, MAX_EXACT_SLICE_STEPS),
                      min_size=3, max_size=3),
       gripper=st.integers(0, 0xFFFF), tool=st.integers(0, 0xFFFF))
def test_steps_payload_round_trips(steps, gripper, tool):
    payload = encode_steps_payload(steps, gripper, tool)
    assert len(payload) == 17
    assert decode_steps_payload(payload) == (tuple(steps), gripper, tool)


@settings(max_examples=300, deadline=None)
@given(steps=st.lists(st.integers(-5000, 5000), min_size=1, max_size=3),
       caps=st.lists(st.integers(1, MAX_EXACT_SLICE_STEPS), min_size=3, max_size=3))
def test_slices_sum_exactly_and_never_exceed_a_joints_speed(steps, caps):
    caps = caps[:len(steps)]
    slices = plan_slices(steps, caps)
    assert len(slices) == max(math.ceil(abs(s) / c) for s, c in zip(steps, caps, strict=True))
    for j, (total, cap) in enumerate(zip(steps, caps, strict=True)):
        column = [piece[j] for piece in slices]
        assert sum(column) == total
        assert all(abs(v) <= cap and v * total >= 0 for v in column)
        assert not column or max(column) - min(column) <= 1


@pytest.fixture(scope="module")
def shared_robot():
    """One simulated board and driver for every example of the line-fault property."""
    sim = SimRig(load_rig("dobot"), seed=0, profile="ideal")
    with connected(sim, timeout_s=0.5, retries=4) as (_, robot):
        robot._serial = FlakyPort(robot._serial)
        yield sim, robot


line_fault = st.one_of(
    st.none(),
    st.tuples(st.just("flip"), st.integers(0, 8 * 20 - 1)),
    # A cut frame is finished by the resync's 0xFF bytes; cutting a CMD_STEPS frame
    # into its servo bytes (never 0xFF) makes sure it then fails its CRC.
    st.tuples(st.just("cut"), st.integers(1, 16)),
    st.tuples(st.just("drop")),
    st.tuples(st.just("noise"), st.binary(min_size=1, max_size=8).map(
        lambda b: bytes(x | 0x80 for x in b))))                      # bytes > 12: dropped


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=st.lists(line_fault, max_size=3), size=st.integers(1, 300))
def test_spoiled_frames_are_resent_until_the_move_is_exact(shared_robot, plan, size):
    sim, robot = shared_robot
    port = robot._serial
    base = robot.counters()[0]
    change = -size if base > 0 else size
    port.plan, port.spoiled, port.noisy = list(plan), 0, 0
    resends = robot.stats.resends
    robot.move_joints({"base": change / SPU}, speed=2.0)
    port.plan = []
    assert robot.faulted is None
    assert robot.counters()[0] == base + change
    event(f"{port.spoiled} spoiled frames, {port.noisy} with noise")
    assert robot.stats.resends - resends == port.spoiled


# ----------------------------------------------------------------------------- injected faults
#
# The fake board misbehaves on request (FakeOpenDobot.inject). Each test drives the real
# driver through one fault, with the driver's default timeouts: the right typed error
# within FAULT_BOUND_S (well above what the driver needs, about 0.9 s at most, and far
# below a hang), the emergency stop written, and no belief in a move that did not happen.

def bounded(call, bound_s: float = FAULT_BOUND_S):
    """Run ``call()`` in a thread; its error (or None) and the seconds it took.

    A call still running ``bound_s`` + 2 s later is a hang: the test fails instead of
    hanging with it.
    """
    outcome: dict = {}

    def run():
        t0 = time.monotonic()
        try:
            call()
        except Exception as error:                                    # handed to the test
            outcome["error"] = error
        outcome["elapsed"] = time.monotonic() - t0

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(bound_s + 2.0)
    assert not thread.is_alive(), f"still running {bound_s + 2.0:g} s later: it hangs"
    assert outcome["elapsed"] < bound_s, f"took {outcome['elapsed']:.2f} s"
    return outcome.get("error"), outcome["elapsed"]


@contextmanager
def faulty(sim, arm=None, time_scale=0.0):
    """connected() with the driver's default timeouts, after a first move of 2 deg."""
    with connected(sim, arm=arm, firmware={"time_scale": time_scale},
                   timeout_s=DEFAULT_TIMEOUT_S) as (fw, robot):
        robot.move_joints({"base": 2 * DEG}, speed=1.0)
        yield fw, robot


def steps_taken_since(fw, mark: int) -> int:
    return fw.received[mark:].count(DobotCommand.STEPS)


def assert_stopped_and_believed_nothing(fw, robot, stops_before, belief_before):
    assert wait_until(lambda: fw.emergency_stops > stops_before), "no emergency stop written"
    assert robot.logical_position() == belief_before
    with pytest.raises(RobotFaultedError):
        robot.move_joints({"base": 0.01})


def test_the_deadlines_keep_the_promise_on_paper():
    """The designed worst cases of the default deadlines stay within PROMISE_S.

    A try waits ``timeout_s`` and one more poll; a resync's drain ends after
    RESYNC_QUIET_S of silence; a drain past its limit, or the last read of a
    stop past its budget, adds at most a quiet window and two polls.
    """
    silent = (DEFAULT_RETRIES + 1) * (DEFAULT_TIMEOUT_S + RESYNC_QUIET_S)
    babble = DEFAULT_TIMEOUT_S + DRAIN_LIMIT_S + 2 * RESYNC_QUIET_S
    stop = STOP_BUDGET_S + 2 * RESYNC_QUIET_S
    assert max(silent, babble, stop) < PROMISE_S


@pytest.mark.parametrize("fault", ["babble", "silent"])
def test_stop_returns_within_the_bound_on_a_babbling_or_silent_port(dobot, fault):
    with faulty(dobot) as (fw, robot):
        before, stops = robot.logical_position(), fw.emergency_stops
        fw.inject(fault)
        error, _ = bounded(robot.stop)
        assert error is None                                           # stop() never raises
        # The stop was written first, and not confirmed: the driver is faulted.
        assert wait_until(lambda: fw.emergency_stops > stops)
        expected = RobotTimeoutError if fault == "silent" else (RobotProtocolError,
                                                                RobotTimeoutError)
        assert isinstance(robot.faulted, expected)
        assert robot.logical_position() == before


def test_stop_returns_at_once_on_a_vanished_or_closed_port(dobot):
    with faulty(dobot) as (fw, robot):
        fw.close()                                                     # the board vanished
        error, _ = bounded(robot.stop)
        assert error is None and isinstance(robot.faulted, RobotLinkError)
        robot.close()
        error, _ = bounded(robot.stop)
        assert error is None


def test_stop_on_a_healthy_board_is_confirmed_and_the_driver_goes_on(dobot):
    with faulty(dobot) as (fw, robot):
        stops = fw.emergency_stops
        error, _ = bounded(robot.stop)
        assert error is None and robot.faulted is None
        assert fw.emergency_stops > stops
        robot.move_joints({"base": -2 * DEG}, speed=1.0)
        assert robot.counters() == start_steps(dobot.rig)


def test_a_babbling_port_is_a_fault_within_the_bound_and_nothing_is_queued(dobot):
    with faulty(dobot) as (fw, robot):
        before, stops, mark = robot.logical_position(), fw.emergency_stops, len(fw.received)
        fw.inject("babble")
        error, _ = bounded(lambda: robot.move_joints({"base": 3 * DEG}, speed=1.0))
        # Babble is caught by the drain's deadline; should the babble thread be starved
        # for a whole quiet window, the garbled replies run out the tries instead.
        assert isinstance(error, (RobotProtocolError, RobotTimeoutError))
        assert error.port == fw.port
        if isinstance(error, RobotProtocolError):
            assert "the line babbles" in str(error)
        assert steps_taken_since(fw, mark) == 0
        assert_stopped_and_believed_nothing(fw, robot, stops, before)


def test_a_port_that_goes_silent_is_a_timeout_within_the_bound(dobot):
    with faulty(dobot) as (fw, robot):
        before, stops, mark = robot.logical_position(), fw.emergency_stops, len(fw.received)
        fw.inject("silent")
        error, _ = bounded(lambda: robot.move_joints({"base": 3 * DEG}, speed=1.0))
        assert isinstance(error, RobotTimeoutError)
        assert "no valid reply in 4 tries of 0.2 s" in str(error)
        assert error.command == "CMD_GET_COUNTERS"
        assert steps_taken_since(fw, mark) == 0
        assert_stopped_and_believed_nothing(fw, robot, stops, before)


@pytest.mark.parametrize("fault", ["garbage", "lose_reply", "stale_reply"])
def test_a_spoilt_reply_to_a_query_is_asked_again(dobot, fault):
    with faulty(dobot) as (fw, robot):
        truth = robot.counters()
        assert robot.accelerometers() == (0,) * 6     # stale: the 12 zero bytes of its answer
        resends = robot.stats.resends
        fw.inject(fault, command=DobotCommand.GET_COUNTERS)
        assert robot.counters() == truth
        # Asked again (once, or more when a loaded host let a healthy reply come late).
        assert robot.stats.resends - resends >= 1 and robot.faulted is None


@pytest.mark.parametrize("fault", ["garbage", "stale_reply"])
def test_a_spoilt_reply_to_a_slice_is_a_fault_and_no_move_is_believed(dobot, fault):
    with faulty(dobot) as (fw, robot):
        before, stops = robot.logical_position(), fw.emergency_stops
        fw.inject(fault, command=DobotCommand.STEPS)
        error, _ = bounded(lambda: robot.move_joints({"base": 3 * DEG}, speed=1.0))
        assert isinstance(error, RobotProtocolError)
        assert "whether the board took the command is unknown" in str(error)
        assert error.command.startswith("CMD_STEPS base=+")
        assert_stopped_and_believed_nothing(fw, robot, stops, before)


@pytest.mark.parametrize("time_scale", [0.0, 1.0])
def test_a_slice_whose_reply_was_lost_runs_twice_and_that_is_a_fault(dobot, time_scale):
    """The slice ran, its reply was lost, the driver sent it again: queued twice.

    At full speed the counters can pass the target one slice early (two slices of
    equal size): they are then watched a few slices longer.
    """
    probe = ArmProbe(dobot.arm)
    with faulty(dobot, arm=probe, time_scale=time_scale) as (fw, robot):
        before, stops, moves = robot.logical_position(), fw.emergency_stops, len(probe.moves())
        fw.inject("lose_reply", command=DobotCommand.STEPS)
        error, _ = bounded(lambda: robot.move_joints({"base": 212 / SPU}, speed=1.0))
        assert isinstance(error, RobotProtocolError) and "ran twice" in str(error)
        assert robot.stats.ambiguous == 1
        assert_stopped_and_believed_nothing(fw, robot, stops, before)
    # Two slices of 106, the first run twice: the board did move 318 steps, not 212.
    assert sum(steps["base"] for steps, _ in probe.moves()[moves:]) == 318


@pytest.mark.parametrize("time_scale", [0.0, 1.0])
def test_an_acknowledged_slice_the_board_dropped_is_a_fault_not_a_move(dobot, time_scale):
    probe = ArmProbe(dobot.arm)
    with faulty(dobot, arm=probe, time_scale=time_scale) as (fw, robot):
        before, stops = robot.logical_position(), fw.emergency_stops
        moves = len(probe.moves())
        fw.inject("drop_slice")
        error, _ = bounded(lambda: robot.move_joints({"base": 3 * DEG}, speed=1.0))
        assert isinstance(error, RobotTimeoutError) and "did not finish in time" in str(error)
        assert_stopped_and_believed_nothing(fw, robot, stops, before)
    # 3 deg is 267 steps in 3 slices of 89; one was acknowledged and never run.
    assert sum(steps["base"] for steps, _ in probe.moves()[moves:]) == 267 - 89


def test_a_board_that_reset_is_a_fault_before_any_slice_is_sent(dobot):
    with faulty(dobot) as (fw, robot):
        before, stops, mark = robot.logical_position(), fw.emergency_stops, len(fw.received)
        fw.inject("reset")
        error, _ = bounded(lambda: robot.move_joints({"base": 3 * DEG}, speed=1.0))
        assert isinstance(error, RobotProtocolError) and "reset" in str(error)
        assert steps_taken_since(fw, mark) == 0
        assert_stopped_and_believed_nothing(fw, robot, stops, before)


def test_counters_a_stop_finds_off_the_way_of_any_move_are_a_fault_not_adopted(dobot):
    with faulty(dobot) as (fw, robot):
        before = robot.logical_position()
        fw.inject("reset")
        time.sleep(2 * 0.05)                                           # the reset's boot
        error, _ = bounded(robot.stop)
        assert error is None
        assert isinstance(robot.faulted, RobotProtocolError) and "reset" in str(robot.faulted)
        assert robot.logical_position() == before


def test_a_reset_in_the_middle_of_a_move_is_a_fault(dobot):
    """The board resets once it holds the whole move: its counters jump off the way."""
    with faulty(dobot, time_scale=1.0) as (fw, robot):
        before, stops, mark = robot.logical_position(), fw.emergency_stops, len(fw.received)
        slices = slices_of(80, 0.5)                                    # 2.7 s
        # The same way as faulty()'s first move: no empty slice before, one after.
        resetter = when(lambda: steps_taken_since(fw, mark) == slices + 1,
                        lambda: fw.inject("reset"))
        error, _ = bounded(lambda: robot.move_joints({"base": 80 * DEG}, speed=0.5),
                           LOAD_FACTOR * slices * SLICE_S)
        resetter.join()
        assert isinstance(error, RobotProtocolError) and "left the way" in str(error)
        assert_stopped_and_believed_nothing(fw, robot, stops, before)


def test_fault_injection_rejects_unknown_faults(dobot):
    with FakeOpenDobot(dobot.arm, time_scale=0.0) as fw:
        with pytest.raises(ValueError, match="unknown fault"):
            fw.inject("gremlins")
        with pytest.raises(ValueError, match="count"):
            fw.inject("garbage", count=0)


# ----------------------------------------------------------------------------- parser properties

@settings(max_examples=500, deadline=None)
@given(raw=st.binary(max_size=40), request_crc=st.integers(0, 0xFFFF),
       size=st.integers(0, 16))
def test_check_reply_takes_any_bytes_and_raises_only_its_typed_error(raw, request_crc, size):
    try:
        payload = check_reply(request_crc, raw, size)
    except DobotReplyError as error:
        assert isinstance(error, DriverError) and str(error)
        event("refused")
    else:
        # Taken only when it is exactly the reply chained from this request's CRC.
        assert len(payload) == size and raw == payload + crc16_ccitt(
            payload, request_crc).to_bytes(2, "big")
        event("taken")


@settings(max_examples=300, deadline=None)
@given(command=st.sampled_from(list(DobotCommand)), request=st.binary(max_size=17),
       other=st.binary(max_size=17), payload=st.binary(max_size=12))
def test_a_reply_to_another_request_is_refused(command, request, other, payload):
    _, crc = encode_frame(command, request)
    _, other_crc = encode_frame(command, other)
    assume(other_crc != crc)
    reply = payload + crc16_ccitt(payload, other_crc).to_bytes(2, "big")
    with pytest.raises(DobotReplyError, match="CRC"):
        check_reply(crc, reply, len(payload))


@settings(max_examples=300, deadline=None)
@given(payload=st.binary(max_size=40))
def test_decode_steps_payload_takes_any_bytes_and_raises_only_its_typed_error(payload):
    try:
        steps, gripper, tool = decode_steps_payload(payload)
    except DobotReplyError:
        assert len(payload) != 17
    else:
        assert len(payload) == 17 and len(steps) == 3
        assert 0 <= gripper <= 0xFFFF and 0 <= tool <= 0xFFFF


@pytest.fixture(scope="module")
def bare_board():
    """The fake's real frame parser, fed directly; its answers are collected."""
    sim = SimRig(load_rig("dobot"), seed=0, profile="ideal")
    with FakeOpenDobot(sim.arm, time_scale=0.0) as fw:
        answers: list[bytes] = []
        fw._send = answers.append
        yield _DobotBoard(fw), answers                 # not started: nothing is run


@settings(max_examples=300, deadline=None)
@given(noise=st.binary(max_size=64))
def test_the_fake_boards_parser_survives_any_bytes_and_a_resync_recovers_it(bare_board, noise):
    board, answers = bare_board
    board.feed(noise)
    del answers[:]
    frame, crc = encode_frame(DobotCommand.READY)
    board.feed(RESYNC + frame)
    assert answers[-1] == check_reply(crc, answers[-1], 1) + crc16_ccitt(
        b"\x40", crc).to_bytes(2, "big")
    assert check_reply(crc, answers[-1], 1) == b"\x40"
