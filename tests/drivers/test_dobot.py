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

from drivers.dobot import (
    GRIPPER_RANGE,
    MAX_EXACT_SLICE_STEPS,
    RESYNC,
    DobotCommand,
    DobotReplyError,
    DobotRobot,
    check_reply,
    crc16_ccitt,
    decode_steps_payload,
    encode_frame,
    encode_steps_payload,
    gripper_value,
    period_wire,
    plan_slices,
    read_exactly,
    slice_steps_of_wire,
    tool_value,
)
from drivers.robot import JointLimitError, Robot
from drivers.serial_robot import (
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
from tests.drivers.arm_probe import ArmProbe

DEG = math.pi / 180
SPU = 88.889 / DEG                     # the Dobot rig's steps per rad


class FlakyPort:
    """A pyserial port that spoils frames as ``plan`` says.

    One ``plan`` entry per frame written (resync bytes pass untouched): None
    sends it as is, ``("flip", bit)`` flips one bit, ``("cut", keep)`` sends only
    the first ``keep`` bytes, ``("drop",)`` sends nothing, ``("noise", data)``
    sends ``data`` (bytes the board drops at once) before the frame. ``spoiled``
    counts the frames the board cannot have taken, ``noisy`` the noise before
    good frames. ``garble_reply`` flips a bit of the next reply read for that
    command byte.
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
            return self._port.write(action[1] + data)
        if action[0] == "cut" and action[1] >= len(data):
            return self._port.write(data)                       # nothing to cut
        self.spoiled += 1
        if action[0] == "flip":
            body = bytearray(data)
            body[(action[1] // 8) % len(body)] ^= 1 << (action[1] % 8)
            return self._port.write(bytes(body))
        if action[0] == "cut":
            return self._port.write(data[:action[1]])
        return len(data)                                        # dropped on the way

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
    """A FakeOpenDobot on ``arm`` (default the rig's) and a DobotRobot on its port."""
    firmware = {"time_scale": 0.0, "boot_delay_s": 0.05, **(firmware or {})}
    options = {"timeout_s": 0.3, "servo_wait_s": 0.0, **options}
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
        # 60 deg/s: at most 106 steps per 20 ms slice; base's 889 steps take 9 slices.
        moves = probe.moves()
        assert len(moves) == robot.stats.slices == 9
        assert all(duration == 0.020 for _, duration in moves)
        assert all(abs(s) <= 106 for steps, _ in moves for s in steps.values())
        total = {n: sum(steps[n] for steps, _ in moves) for n in robot.joint_names}
        assert total == {n: e - s for n, e, s in zip(robot.joint_names, expected,
                                                     start_steps(dobot.rig), strict=True)}
        robot.move_joints({"base": -10 * DEG}, speed=0.25)             # 26 steps per slice
        assert len(probe.moves()) == 9 + math.ceil(889 / 26)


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
        assert robot.last_command == f"CMD_STEPS base=+0 rear_arm=+0 forearm=+0 gripper=" \
                                     f"{GRIPPER_RANGE[0]} tool=0"
        robot.rotate_tool(math.pi / 2)
        assert wait_until(lambda: ("set_tool", math.pi / 2) in probe.calls)
        robot.set_gripper(width)
        assert wait_until(lambda: ("set_gripper", width) in probe.calls)
        robot.move_joints({"base": 1 * DEG})                          # servos ride along
        assert probe.calls.count(("set_tool", math.pi / 2)) == 1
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
    start = dobot.joint_positions()["base"]
    with connected(dobot, firmware={"time_scale": 0.25}) as (_, robot):  # 5 ms per slice
        robot.move_joints({"base": 80 * DEG}, speed=0.25)              # 274 slices
        assert robot.stats.slices == math.ceil(round(80 * DEG * SPU) / 26) > DOBOT_QUEUE_SIZE
        assert robot.stats.queue_full > 0
        assert robot.counters()[0] == round(80 * DEG * SPU)
    assert dobot.joint_positions()["base"] - start == pytest.approx(80 * DEG, abs=2 / SPU)


# ----------------------------------------------------------------------------- line faults

def test_a_frame_the_board_drops_is_resent_once(dobot):
    probe = ArmProbe(dobot.arm)
    with connected(dobot, arm=probe) as (_, robot):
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
    with connected(dobot, firmware={"time_scale": 1.0}) as (_, robot):
        start = dobot.joint_positions()["base"]
        timer = threading.Timer(0.3, robot.stop)
        timer.start()
        t0 = time.monotonic()
        with pytest.raises(RobotStoppedError, match="cut short by stop"):
            robot.move_joints({"base": 60 * DEG}, speed=1.0)           # 1 s
        assert time.monotonic() - t0 < 0.8
        timer.join()
        done = robot.counters()[0]
        assert 0 < done < round(60 * DEG * SPU)
        assert robot.logical_position()["base"] == pytest.approx(done / SPU)
        assert dobot.joint_positions()["base"] - start == pytest.approx(done / SPU,
                                                                        abs=2 / SPU)
        robot.move_joints({"base": -done / SPU}, speed=2.0)             # usable after a stop
        assert robot.counters()[0] == 0


def test_a_port_that_disappears_mid_move_raises_promptly(dobot):
    with connected(dobot, firmware={"time_scale": 1.0}) as (fw, robot):
        timer = threading.Timer(0.3, fw.close)
        timer.start()
        t0 = time.monotonic()
        with pytest.raises((RobotLinkError, RobotTimeoutError)) as caught:
            robot.move_joints({"base": 60 * DEG}, speed=1.0)           # 1 s
        assert time.monotonic() - t0 < 2.0
        timer.join()
        assert caught.value.port == fw.port and fw.port in str(caught.value)
        assert caught.value.command.startswith("CMD_")
        with pytest.raises(RobotFaultedError):
            robot.move_joints({"base": 0.01})


def test_replies_that_never_come_time_out_and_stop_the_arm(dobot):
    with connected(dobot, firmware={"time_scale": 1.0}, timeout_s=0.1, retries=2) as (fw,
                                                                                     robot):
        start = dobot.joint_positions()["base"]

        def mute():
            fw._send = lambda data: None                               # the board goes mute

        timer = threading.Timer(0.25, mute)
        timer.start()
        t0 = time.monotonic()
        with pytest.raises(RobotTimeoutError, match="no valid reply in 3 tries") as caught:
            robot.move_joints({"base": 60 * DEG}, speed=1.0)           # 1 s
        assert time.monotonic() - t0 < 1.0
        timer.join()
        assert caught.value.command == "CMD_GET_COUNTERS"
        time.sleep(0.05)                                               # the running slice
        still = dobot.joint_positions()["base"]
        time.sleep(0.2)
        assert dobot.joint_positions()["base"] == still                # the queue was cleared
        assert 0 < still - start < 50 * DEG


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
        assert time.monotonic() - t0 < 1.5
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
            time.sleep(0.2)                                  # the boot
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
    with connected(sim, timeout_s=0.15, retries=4) as (_, robot):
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
