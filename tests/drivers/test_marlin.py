"""MarlinRobot end to end against the fake Marlin on a pseudo-terminal, and its parsers.

Every test drives the real simulated VICRA (profile "ideal") through
:class:`~drivers.sim.firmware.FakeMarlin`; :class:`ArmProbe` records what the
firmware asked of the arm. Faults are made by wrapping the driver's port
(:class:`FlakyPort`) or by silencing or closing the fake board.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import select
import threading
import time
import tty
from contextlib import ExitStack, contextmanager

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from drivers.errors import DriverError
from drivers.robots.base import JointLimitError, Robot
from drivers.robots.marlin import MarlinRobot
from drivers.robots.marlin_link import READ_POLL_S, STOP_ANSWER_S, STOP_BOUND_S, WRITE_TIMEOUT_S
from drivers.robots.marlin_protocol import (
    MAX_REPLY_LINE,
    MarlinReplyParser,
    ReplyKind,
    classify_reply,
    format_number,
    gcode_checksum,
    numbered_line,
)
from drivers.robots.serial_link import (
    FirmwareError,
    FirmwareRestartError,
    RobotFaultedError,
    RobotLimitError,
    RobotLinkError,
    RobotProtocolError,
    RobotStoppedError,
    RobotTimeoutError,
    StepCountError,
    UnexplainedReplyError,
)
from drivers.sim import SimRig, load_rig
from drivers.sim.firmware import FakeMarlin
from tests.drivers.arm_probe import ArmProbe

DEG = math.pi / 180


def marlin_reads(line: bytes) -> tuple[bytes, int]:
    """What Marlin takes from a numbered line: the text before ``*``, and the checksum
    as ``strtol`` reads it after ``*`` (leading blanks skipped, no digits read as 0)."""
    body, _, given = line.strip().partition(b";")[0].rpartition(b"*")
    digits = re.match(rb"\s*([-+]?\d+)", given)
    return body, int(digits.group(1)) if digits else 0


class FlakyPort:
    """A pyserial port whose numbered lines get corrupted as ``plan`` says.

    ``plan`` holds one entry per numbered line written: None sends it as is, an
    int flips that bit of the line (its newline excepted). A flip that would make
    a line terminator, which splits the line in two, an emergency command
    (``M112``, ``M410``: Marlin's emergency parser acts on those before any
    checksum), or one in the ``N<n>`` word, is left out (Marlin drops a line
    numbered as the last one taken or the one before without a word, and runs a
    line that no longer starts with ``N`` unchecked). ``flipped`` counts the lines
    that went out corrupted so that Marlin must refuse them; ``harmless`` those that
    Marlin reads as sent (a checksum ``0`` whose digit became a blank or a letter:
    ``strtol`` still reads 0).
    """

    def __init__(self, port, plan, emergency: bool = False):
        self._port = port
        self.emergency = emergency          # let flips make M112 / M410 after all
        self.plan = list(plan)
        self.written: list[bytes] = []
        self.flipped = 0
        self.harmless = 0

    def __getattr__(self, name):
        return getattr(self._port, name)

    def write(self, data: bytes):
        if data.startswith(b"N") and self.plan:
            bit = self.plan.pop(0)
            if bit is not None:
                body = bytearray(data[:-1])
                index = (bit // 8) % len(body)
                body[index] ^= 1 << (bit % 8)
                if (body[index] not in (0x0A, 0x0D) and index >= len(data.split(b" ")[0])
                        and (self.emergency or not re.search(rb"M(112|410)(?![\d.])",
                                                             bytes(body)))):
                    corrupted = bytes(body) + data[-1:]
                    if marlin_reads(corrupted) == marlin_reads(data):
                        self.harmless += 1
                    else:
                        self.flipped += 1
                    data = corrupted
        self.written.append(data)
        return self._port.write(data)


@pytest.fixture
def vicra():
    return SimRig(load_rig("vicra"), seed=0, profile="ideal")


@contextmanager
def connected(sim, arm=None, rig=None, firmware=None, **options):
    """A FakeMarlin on ``arm`` (default the rig's) and a MarlinRobot on its port."""
    firmware = {"time_scale": 0.0, "boot_delay_s": 0.05, **(firmware or {})}
    # timeout_s: a loaded machine must not make a good reply late; tests of timeouts
    # pass their own.
    options = {"timeout_s": 5.0, "banner_quiet_s": 0.05, "servo_wait_s": 0.0, **options}
    with FakeMarlin(arm or sim.arm, **firmware) as fw:
        robot = MarlinRobot(rig or sim.rig, fw.port, **options)
        try:
            yield fw, robot
        finally:
            robot.close()


def wait_until(condition, timeout_s: float = 10.0) -> bool:
    """Poll ``condition()`` until true or ``timeout_s``; its last value (a generous
    ``timeout_s`` costs nothing when the condition comes true)."""
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


# ----------------------------------------------------------------------------- happy path

def test_connects_through_the_boot_banner_and_handshake(vicra):
    with connected(vicra) as (fw, robot):
        assert isinstance(robot, Robot)
        assert robot.joint_names == ("shoulder", "elbow", "z")
        assert robot.banner[0] == "start" and robot.banner[-1].startswith("echo:  M206")
        assert robot.firmware_name.startswith("Marlin 2.1")
        assert robot.emergency_parser
        assert robot.stats.lines_sent == 6          # M110, M115, M84 S0, G92, G91, M114
        assert robot.last_command == "M114"         # the step counts' starting point
        assert robot.firmware_position() == pytest.approx(vicra.rig.start, abs=1e-9)
        assert fw.boots == 1


def test_move_joints_turns_the_simulated_joints_by_the_requested_amount(vicra):
    probe = ArmProbe(vicra.arm)
    start = vicra.joint_positions()
    delta = {"shoulder": 10 * DEG, "elbow": -20 * DEG, "z": -0.05}
    with connected(vicra, arm=probe) as (_, robot):
        robot.move_joints(delta, speed=1.0)
        truth = vicra.joint_positions()
        for name, change in delta.items():
            step = 1 / vicra.rig.joint(name).steps_per_unit
            assert truth[name] - start[name] == pytest.approx(change, abs=1.5 * step)
            assert robot.logical_position()[name] == pytest.approx(
                vicra.rig.start[name] + change, abs=1e-12)
        assert robot.firmware_position() == pytest.approx(robot.logical_position(), abs=1e-9)
        # The slowest joint sets the duration: z, 50 mm at 40 mm/s.
        ((steps, duration),) = probe.moves()
        assert duration == pytest.approx(0.05 / 0.040, rel=1e-4)
        assert steps == {"shoulder": round(10 * 44.444), "elbow": -round(20 * 44.444),
                         "z": -round(50 * 400)}
        robot.move_joints({"shoulder": 10 * DEG}, speed=0.25)
        assert probe.moves()[-1][1] == pytest.approx(10 / 15, rel=2e-3)   # 60 deg/s x 0.25


def test_small_relative_moves_add_up_without_drift(vicra):
    with connected(vicra) as (_, robot):
        for _ in range(20):
            robot.move_joints({"shoulder": 0.05 * DEG}, speed=1.0)
        assert robot.firmware_position()["shoulder"] == pytest.approx(1.0 * DEG, abs=1e-9)
        assert math.degrees(vicra.joint_positions()["shoulder"]) == pytest.approx(1.0,
                                                                                  abs=0.03)
        sent = robot.stats.lines_sent
        robot.move_joints({"elbow": 0.0}, speed=1.0)                 # nothing to send
        assert robot.stats.lines_sent == sent


def test_set_position_rezeroes_without_motion(vicra):
    with connected(vicra) as (_, robot):
        before = vicra.joint_positions()
        robot.set_position({"shoulder": 30 * DEG, "z": 0.3})
        assert robot.last_command == "G92 X30 Z300"
        assert vicra.joint_positions() == before
        assert robot.firmware_position()["shoulder"] == pytest.approx(30 * DEG, abs=1e-9)
        robot.move_joints({"shoulder": -10 * DEG}, speed=1.0)
        assert vicra.joint_positions()["shoulder"] - before["shoulder"] == pytest.approx(
            -10 * DEG, abs=0.03 * DEG)
        assert robot.logical_position()["shoulder"] == pytest.approx(20 * DEG, abs=1e-12)
        with pytest.raises(RobotLimitError, match="shoulder would reach 130.00 deg"):
            robot.set_position({"shoulder": 130 * DEG})
        with pytest.raises(KeyError, match="unknown joints"):
            robot.set_position({"base": 0.0})


def test_servos_through_m280(vicra):
    probe = ArmProbe(vicra.arm)
    width = vicra.rig.gripper_max_width
    with connected(vicra, arm=probe) as (_, robot):
        robot.rotate_tool(math.pi / 2)
        assert robot.last_command == "M280 P0 S90"
        robot.set_gripper(0.0)
        assert robot.last_command == "M280 P1 S0"
        robot.set_gripper(width / 2)
        robot.set_gripper(width)
        assert robot.last_command == "M280 P1 S180"
        with pytest.raises(RobotLimitError, match="gripper width"):
            robot.set_gripper(width + 0.01)
        with pytest.raises(RobotLimitError, match="tool angle"):
            robot.rotate_tool(-0.5)
        assert robot.faulted is None
    assert probe.calls == [("set_tool", math.pi / 2), ("set_gripper", 0.0),
                           ("set_gripper", width / 2), ("set_gripper", width)]


def test_bad_arguments_raise_before_anything_is_sent(vicra):
    with connected(vicra) as (_, robot):
        sent = robot.stats.lines_sent
        with pytest.raises(ValueError, match="speed"):
            robot.move_joints({"shoulder": 0.1}, speed=0.0)
        with pytest.raises(KeyError, match="unknown joints"):
            robot.move_joints({"forearm": 0.1})
        with pytest.raises(ValueError, match="finite"):
            robot.move_joints({"shoulder": math.nan})
        assert robot.stats.lines_sent == sent


# ----------------------------------------------------------------------------- limits

def test_move_past_a_soft_limit_is_refused_before_sending_and_nothing_moves(vicra):
    probe = ArmProbe(vicra.arm)
    with connected(vicra, arm=probe) as (fw, robot):
        sent = robot.stats.lines_sent
        truth = vicra.joint_positions()
        with pytest.raises(RobotLimitError) as caught:
            robot.move_joints({"shoulder": 121 * DEG, "elbow": 1 * DEG})
        assert isinstance(caught.value, JointLimitError)
        message = str(caught.value)
        assert fw.port in message and "G1 X121 Y1" in message and "120" in message
        with pytest.raises(JointLimitError, match="z would reach -50.00 mm"):
            robot.move_joints({"z": -0.3})
        assert robot.stats.lines_sent == sent
        assert vicra.joint_positions() == truth and probe.moves() == []
        robot.move_joints({"shoulder": 120 * DEG}, speed=2.0)       # exactly at the limit
        assert robot.logical_position()["shoulder"] == pytest.approx(120 * DEG)


def test_the_board_refuses_no_move_past_its_soft_endstops(vicra):
    # As real Marlin on an arm that never homed: the board takes the move, so the
    # driver's own check before sending is the only guard. A driver that believes in
    # wider limits than the board drives past them.
    wide = dataclasses.replace(vicra.rig, joints=tuple(
        dataclasses.replace(j, limits=(-math.pi, math.pi)) if j.unit == "rad" else j
        for j in vicra.rig.joints))
    probe = ArmProbe(vicra.arm)
    with connected(vicra, arm=probe, rig=wide) as (_, robot):
        robot.move_joints({"shoulder": 130 * DEG}, speed=2.0)
        assert robot.faulted is None and len(probe.moves()) == 1
        assert robot.firmware_position()["shoulder"] == pytest.approx(130 * DEG, abs=1e-4)


# ----------------------------------------------------------------------------- protocol

def test_a_corrupted_line_is_resent_and_runs_once(vicra):
    probe = ArmProbe(vicra.arm)
    with connected(vicra, arm=probe) as (_, robot):
        robot._serial = FlakyPort(robot._serial, [8 * 3 + 1, None, 8 * 5 + 2])   # G1, M400
        robot.move_joints({"shoulder": 4 * DEG}, speed=1.0)
        assert robot.stats.resends == 2
        assert len(probe.moves()) == 1
        assert robot.firmware_position()["shoulder"] == pytest.approx(4 * DEG, abs=1e-9)


def test_too_many_resends_are_a_fault_and_stop_the_arm(vicra):
    with connected(vicra, max_resends=2) as (_, robot):
        # A flip in the command: Marlin refuses the checksum. (One in the line number that
        # makes it the last line taken, or the one before, is dropped without a word.)
        robot._serial = FlakyPort(robot._serial, [8 * 3 + 1] * 3)
        with pytest.raises(RobotProtocolError, match="refused 3 times"):
            robot.move_joints({"shoulder": 1 * DEG})
        assert wait_until(lambda: vicra.arm.halted)                  # M112 went out
        assert robot._serial.written[-1] == b"\nM112\n"    # on a line of its own
        with pytest.raises(RobotFaultedError, match="connect again"):
            robot.move_joints({"shoulder": 1 * DEG})


def test_busy_keepalive_keeps_a_long_move_waiting(vicra):
    motion_s = 0.4                                                   # 24 deg at 60 deg/s
    with connected(vicra, firmware={"time_scale": 1.0, "keepalive_s": 0.05},
                   timeout_s=1.0) as (_, robot):
        t0 = time.monotonic()
        robot.move_joints({"shoulder": 24 * DEG}, speed=1.0)
        # The board paces the motion on the wall clock, so it cannot be shorter; the
        # driver returns at the board's ok, well within M400's allowance (timeout_s +
        # 2 x motion_s), which is what a driver that ignored its bound would pass.
        assert motion_s <= time.monotonic() - t0 < 1.0 + 2 * motion_s
        assert robot.stats.busy >= 2
        assert math.degrees(vicra.joint_positions()["shoulder"]) == pytest.approx(24, abs=0.03)


def test_an_unknown_command_is_a_fault(vicra):
    with connected(vicra) as (fw, robot):
        with pytest.raises(FirmwareError, match='Unknown command: "G29"') as caught:
            robot._command("G29")
        assert caught.value.command == "G29" and fw.port in str(caught.value)
        assert wait_until(lambda: vicra.arm.halted)
        with pytest.raises(RobotFaultedError):
            robot.rotate_tool(0.0)


def test_a_killed_board_refuses_the_connection(vicra):
    vicra.arm.halt()
    with FakeMarlin(vicra.arm, time_scale=0, boot_delay_s=0.05) as fw:
        with pytest.raises(RobotTimeoutError, match="no answer") as caught:   # killed: silent
            MarlinRobot(vicra.rig, fw.port, timeout_s=1.0, banner_quiet_s=0.05)
        assert caught.value.command == "M110 N0"


# ----------------------------------------------------------------------------- faults

def test_a_line_corrupted_into_m410_is_a_lost_move(vicra):
    # '0' -> '1' makes M400 an M410: the emergency parser quick-stops before any checksum.
    with connected(vicra, firmware={"time_scale": 1.0}) as (fw, robot):
        robot._serial = FlakyPort(robot._serial, [None, 8 * 5], emergency=True)
        # Marlin's M410 stops the steppers where they are: a few steps of the move ran.
        with pytest.raises(StepCountError,
                           match=r"shoulder \+\d{1,3} steps, \+2666\.\.\+2667 commanded"):
            robot.move_joints({"shoulder": 60 * DEG}, speed=1.0)
        assert robot.logical_position()["shoulder"] == 0.0
        assert wait_until(lambda: "M112" in fw.received)


def test_stop_sends_m410_and_the_driver_refuses_further_moves(vicra):
    with connected(vicra, timeout_s=30.0) as (fw, robot):
        t0 = time.monotonic()
        robot.stop()
        assert time.monotonic() - t0 < 4 * STOP_ANSWER_S    # designed: STOP_ANSWER_S
        assert "M410" in fw.received and "M112" not in fw.received
        assert not vicra.arm.halted                      # the board answered M410
        with pytest.raises(RobotFaultedError, match="stopped by stop"):
            robot.move_joints({"shoulder": 0.1})


def test_stop_on_a_silent_board_sends_m112_within_its_bound(vicra):
    with connected(vicra, timeout_s=30.0) as (fw, robot):
        fw._silent = True                                # nothing reaches the host from now
        t0 = time.monotonic()
        both = [threading.Thread(target=robot.stop) for _ in range(2)]   # a second caller
        for thread in both:
            thread.start()
        for thread in both:
            thread.join(30.0)
        # Designed: the first returns after STOP_ANSWER_S, the second waits for it; a stop
        # that waited for the reply timeout (30 s) instead would be far past this bound.
        assert time.monotonic() - t0 < 4 * STOP_ANSWER_S
        assert not any(thread.is_alive() for thread in both)
        assert wait_until(lambda: vicra.arm.halted)      # M112 reached the board
        assert fw.received.count("M410") == 1 and "M112" in fw.received
        with pytest.raises(RobotFaultedError, match="M112"):
            robot.move_joints({"shoulder": 0.1})


def while_waiting_for_m400(fw, action) -> tuple[threading.Thread, list[float]]:
    """A thread that runs ``action`` once the board has the move's M400 (the driver is
    waiting for the move then, however slow the machine); ``when`` gets the time."""
    when: list[float] = []

    def run():
        if wait_until(lambda: any(line.endswith("M400") or " M400*" in line
                                  for line in fw.received)):
            when.append(time.monotonic())
            action()

    thread = threading.Thread(target=run)
    thread.start()
    return thread, when


def test_stop_from_another_thread_cuts_a_move_short(vicra):
    probe = ArmProbe(vicra.arm)
    with connected(vicra, arm=probe, firmware={"time_scale": 1.0}) as (fw, robot):
        truth = vicra.joint_positions()
        stopper, stopped_at = while_waiting_for_m400(fw, robot.stop)
        with pytest.raises(RobotStoppedError, match="M400"):
            robot.move_joints({"shoulder": 60 * DEG}, speed=0.1)    # 10 s
        # Designed: within STOP_ANSWER_S of stop(); the move itself would take 10 s.
        assert time.monotonic() - stopped_at[0] < 4 * STOP_ANSWER_S
        stopper.join()
        assert robot.logical_position()["shoulder"] == 0.0           # not believed
    assert not vicra.arm.halted                                      # M410 sufficed
    # As Marlin's M410: the block stopped where it was (the arm got what of it ran).
    assert len(probe.moves()) <= 1
    moved = sum(steps["shoulder"] for steps, _ in probe.moves())
    assert 0 <= moved < 60 * probe.joint("shoulder").steps_per_unit * DEG / 2
    assert vicra.joint_positions()["elbow"] == pytest.approx(truth["elbow"], abs=1e-6)


@contextmanager
def board_stops_reading(fw, robot):
    """The board stops reading its port (its serial thread blocks in ``feed``) and the
    host's side of the pseudo-terminal is filled until it takes no more bytes; the
    board reads again on leaving. Newlines fill it: Marlin drops empty lines."""
    board, released, blocked = fw._board, threading.Event(), threading.Event()
    feed = board.feed

    def stalled_feed(data: bytes) -> None:
        blocked.set()
        released.wait(30.0)
        feed(data)

    board.feed = stalled_feed
    fd = robot._serial.fileno()
    try:
        os.write(fd, b"\n")
        assert blocked.wait(10.0)
        # The kernel moves bytes on between its buffers a little after a write, so the
        # port is full once it has had no room for a while.
        while select.select([], [fd], [], 0.3)[1]:
            try:
                while True:
                    os.write(fd, b"\n" * 1024)    # pyserial's port is non-blocking
            except BlockingIOError:
                pass
        yield
    finally:
        released.set()


class NeverDrainingPort:
    """The driver's port, whose ``flush`` (``tcdrain``) waits as on a stalled USB
    endpoint: a pseudo-terminal drains at once, a USB CDC link that is not read never
    does. The bytes themselves go through the real pseudo-terminal."""

    def __init__(self, port):
        self._port = port
        self.drained = threading.Event()

    def __getattr__(self, name):
        return getattr(self._port, name)

    def flush(self):
        self.drained.wait(30.0)


def test_stop_on_a_port_that_takes_no_bytes_returns_within_its_bound(vicra):
    with connected(vicra, timeout_s=30.0) as (fw, robot), board_stops_reading(fw, robot):
        robot._serial = NeverDrainingPort(robot._serial)
        t0 = time.monotonic()
        robot.stop()                                     # logs M410 and M112 unsent
        # Designed: STOP_BOUND_S (M410 until STOP_ANSWER_S, M112 STOP_WRITE_S more). A
        # driver that waits for the port to drain would hang; one that relies on
        # pyserial's write timeout (1 s a write) would take 2 s for M410 and M112.
        assert time.monotonic() - t0 < 3 * STOP_BOUND_S
        with pytest.raises(RobotFaultedError, match="M112"):
            robot.move_joints({"shoulder": 0.1})
        robot._serial.drained.set()


def test_a_line_the_port_does_not_take_is_a_link_error_in_bounded_time(vicra):
    with connected(vicra, timeout_s=30.0) as (fw, robot), board_stops_reading(fw, robot):
        robot._serial = NeverDrainingPort(robot._serial)
        t0 = time.monotonic()
        with pytest.raises(RobotLinkError, match="stalled") as caught:
            robot.move_joints({"shoulder": 1 * DEG})
        # Designed: WRITE_TIMEOUT_S for the line, STOP_BOUND_S at most for the M112 after.
        assert time.monotonic() - t0 < 3 * (WRITE_TIMEOUT_S + STOP_BOUND_S)
        assert caught.value.command.startswith("G1 X1 F")
        robot._serial.drained.set()


class LineCuttingPort:
    """The driver's port, where the first ``G1`` line stops half way: the port takes
    half of it, then no more bytes (each later write of its rest takes none)."""

    def __init__(self, port):
        self._port = port
        self.cut: bytes | None = None

    def __getattr__(self, name):
        return getattr(self._port, name)

    def write(self, data: bytes):
        if self.cut is None and data.startswith(b"N") and b" G1 " in data:
            self.cut = data[:len(data) // 2]
            return self._port.write(self.cut)
        if self.cut is not None and not data.startswith((b"N", b"\n")):
            time.sleep(0.01)                         # the rest of the cut line: no room
            return 0
        return self._port.write(data)


def test_m112_after_a_line_cut_mid_write_is_on_a_line_of_its_own(vicra):
    with connected(vicra, timeout_s=30.0) as (fw, robot):
        robot._serial = port = LineCuttingPort(robot._serial)
        with pytest.raises(RobotLinkError, match="stalled"):
            robot.move_joints({"shoulder": 1 * DEG})
        # Marlin's emergency parser reads byte by byte and starts again at a newline:
        # "N5 G1 XM112" is no M112, "N5 G1 X" then "M112" is.
        assert wait_until(lambda: vicra.arm.halted)
        half = port.cut.decode().strip()
        assert fw.received[-2:] == [half, "M112"]


def stop_once_draining(fw, robot, wait_for_ok: bool):
    """Arm the port so that ``stop()`` runs from another thread at the first look at the
    input after this (the check before the next line goes out): it waits until the
    board has M410, and with ``wait_for_ok`` until M410's ok is in the input too. The
    stop thread is returned."""
    port = robot._serial
    thread = threading.Thread(target=robot.stop)

    class StopWhenDraining:
        def __getattr__(self, name):
            return getattr(port, name)

        @property
        def in_waiting(self):
            if not thread.is_alive() and thread.ident is None:
                thread.start()
                assert wait_until(lambda: "M410" in fw.received)
                if wait_for_ok:
                    assert wait_until(lambda: port.in_waiting > 0)
            return port.in_waiting

    robot._serial = StopWhenDraining()
    return thread


@pytest.mark.parametrize("advanced_ok", [False, True], ids=["ok", "advanced_ok"])
@pytest.mark.parametrize("wait_for_ok", [True, False], ids=["ok_waiting", "ok_on_the_way"])
def test_a_stop_racing_the_next_line_is_a_clean_m410(vicra, wait_for_ok, advanced_ok):
    probe = ArmProbe(vicra.arm)
    with connected(vicra, arm=probe, firmware={"advanced_ok": advanced_ok},
                   timeout_s=30.0) as (fw, robot):
        lines_before = len(fw.received)
        stopper = stop_once_draining(fw, robot, wait_for_ok)
        # stop() comes after move_joints checked for one and before its G1 goes out:
        # M410's ok is then the only one due (waiting in the input, or on its way).
        with pytest.raises(RobotStoppedError, match="not sent"):
            robot.move_joints({"shoulder": 10 * DEG}, speed=2.0)
        stopper.join(10.0)
        assert not stopper.is_alive()
        assert fw.received[lines_before:] == ["M410"]        # no G1 after the M410
        assert isinstance(robot.faulted, RobotStoppedError)  # M410 answered: no M112
        time.sleep(5 * READ_POLL_S)                          # an M112 would be there now
        assert "M112" not in fw.received and not vicra.arm.halted
        assert probe.moves() == []


def test_a_port_that_disappears_mid_move_raises_promptly(vicra):
    with connected(vicra, firmware={"time_scale": 1.0}, timeout_s=5.0) as (fw, robot):
        closer, closing_at = while_waiting_for_m400(fw, fw.close)
        with pytest.raises(RobotLinkError) as caught:
            robot.move_joints({"shoulder": 60 * DEG}, speed=0.1)    # 10 s
        # Designed: the next read (READ_POLL_S) fails once the port is gone; fw.close()
        # joins the board's threads first, so this counts from when closing began. A
        # driver that missed it would wait out M400's allowance (5 s + 2 x 10 s).
        assert time.monotonic() - closing_at[0] < 1.0 + 10 * READ_POLL_S
        closer.join()
        assert caught.value.port == fw.port and caught.value.command == "M400"
        assert fw.port in str(caught.value) and "M400" in str(caught.value)
        with pytest.raises(RobotFaultedError):
            robot.move_joints({"shoulder": 0.1})
    assert isinstance(caught.value, DriverError)


def test_replies_that_never_come_time_out_and_stop_the_arm(vicra):
    timeout_s = 0.3
    with connected(vicra, timeout_s=timeout_s) as (fw, robot):
        fw._send = lambda data: None                                 # the board goes mute
        t0 = time.monotonic()
        with pytest.raises(RobotTimeoutError, match="no answer within") as caught:
            robot.move_joints({"elbow": 1 * DEG}, speed=1.0)
        assert timeout_s <= time.monotonic() - t0 < 5 * timeout_s    # designed: timeout_s
        assert caught.value.command.startswith("G1 Y1 F")
        assert wait_until(lambda: vicra.arm.halted)                  # M112 reached the board


def test_a_silent_port_times_out_at_connection():
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        port = os.ttyname(slave)
        t0 = time.monotonic()
        with pytest.raises(RobotTimeoutError) as caught:
            MarlinRobot(load_rig("vicra"), port, timeout_s=0.3, boot_timeout_s=0.2)
        # Designed: boot_timeout_s for the banner, then timeout_s for M110's answer.
        assert 0.5 <= time.monotonic() - t0 < 5 * 0.5
        assert caught.value.command == "M110 N0" and port in str(caught.value)
    finally:
        os.close(slave)
        os.close(master)


def test_a_missing_port_is_a_link_error():
    with pytest.raises(RobotLinkError, match="cannot open"):
        MarlinRobot(load_rig("vicra"), "/dev/does-not-exist-pointgrasp")


# ----------------------------------------------------------------------------- parsers

REPLIES = [
    ("ok", ReplyKind.OK), ("ok T:20.0 /0.0", ReplyKind.OK), ("Resend: 7", ReplyKind.RESEND),
    ("rs N12", ReplyKind.RESEND), ("echo:busy: processing", ReplyKind.BUSY),
    ("busy: paused for user", ReplyKind.PAUSED),
    ("Error:checksum mismatch, Last Line: 3", ReplyKind.LINE_ERROR),
    ("Error:Line Number is not Last Line Number+1, Last Line: 3", ReplyKind.LINE_ERROR),
    ("Error:No Checksum with line number, Last Line: 3", ReplyKind.LINE_ERROR),
    ("Error:No Line Number with checksum, Last Line: 3", ReplyKind.LINE_ERROR),
    ("Error:Move out of range: X 130.00", ReplyKind.ERROR),    # no Marlin 2.1 says it
    ("Error:Printer halted. kill() called!", ReplyKind.HALTED), ("!! Killed", ReplyKind.HALTED),
    ("Error:Thermal runaway", ReplyKind.ERROR),
    ('echo:Unknown command: "G29"', ReplyKind.UNKNOWN_COMMAND), ("start", ReplyKind.START),
    ("X:1.00 Y:2.00 Z:3.00 E:0.00 Count X:44 Y:89 Z:1200", ReplyKind.POSITION),
    ("okay then", ReplyKind.INFO), ("echo:Marlin 2.1.2.1", ReplyKind.ECHO),
    ("ok N12 P15 B3", ReplyKind.OK), ("ok P14 B2", ReplyKind.OK),
    ("//action:pause", ReplyKind.ECHO), ("Printer stopped due to errors. Fix the error and "
                                         "use M999 to restart.", ReplyKind.HALTED),
    ("\x9b\xffok", ReplyKind.GARBAGE), ("ok\x00", ReplyKind.GARBAGE),
]


def test_reply_classification():
    for text, kind in REPLIES:
        assert classify_reply(text).kind is kind, text
    assert classify_reply("Resend: 7").line == 7 and classify_reply("rs N12").line == 12
    assert classify_reply("Resend: x").line is None


def test_checksums_match_what_marlin_computes():
    assert numbered_line(3, "G1 X3") == b"N3 G1 X3*" + str(gcode_checksum("N3 G1 X3")).encode() \
        + b"\n"
    assert format_number(-0.00001) == "0" and format_number(90.00000000000001) == "90"
    assert format_number(-12.5) == "-12.5" and format_number(1e-4) == "0.0001"


def chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    return [data[a:b] for a, b in zip(points, points[1:], strict=False)]


reply_lines = st.lists(st.one_of(st.sampled_from([t for t, _ in REPLIES]),
                                 st.text(alphabet=st.characters(min_codepoint=32,
                                                                max_codepoint=255),
                                         max_size=60)), max_size=12)


@settings(max_examples=300, deadline=None)
@given(lines=reply_lines, terminators=st.lists(st.sampled_from(["\n", "\r\n", "\r", "\n\n"]),
                                               min_size=12, max_size=12),
       cuts=st.lists(st.integers(0, 2000), max_size=10))
def test_parser_gives_the_same_lines_for_any_split_or_merge_of_reads(lines, terminators, cuts):
    stream = "".join(line + end for line, end in zip(lines, terminators, strict=False))
    data = stream.encode("latin-1")
    whole = MarlinReplyParser().feed(data)
    parser = MarlinReplyParser()
    pieces = [reply for piece in chunks(data, cuts) for reply in parser.feed(piece)]
    assert pieces == whole
    assert [r.text for r in whole] == [line.strip() for line in lines if line.strip()]
    for reply in whole:
        assert reply == classify_reply(reply.text)


@settings(max_examples=300, deadline=None)
@given(noise=st.binary(max_size=3000), cuts=st.lists(st.integers(0, 3000), max_size=10))
def test_parser_survives_garbage_and_finds_the_next_ok(noise, cuts):
    parser = MarlinReplyParser()
    replies = [r for piece in chunks(noise + b"\nok\n", cuts) for r in parser.feed(piece)]
    assert replies[-1].kind is ReplyKind.OK
    for reply in replies:
        assert "\n" not in reply.text and "\r" not in reply.text
        assert 0 < len(reply.text) <= MAX_REPLY_LINE


@settings(max_examples=300, deadline=None)
@given(number=st.integers(0, 10**7),
       command=st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126,
                                              exclude_characters="*;"), min_size=1,
                       max_size=60).map(str.strip).filter(bool),
       position=st.integers(0, 10**4), bit=st.integers(0, 7))
def test_any_one_bit_error_changes_the_checksum(number, command, position, bit):
    line = numbered_line(number, command)
    body, given_sum = line[:-1].rsplit(b"*", 1)
    assert int(given_sum) == gcode_checksum(body.decode("latin-1"))
    corrupted = bytearray(body)
    corrupted[position % len(body)] ^= 1 << bit
    assert gcode_checksum(corrupted.decode("latin-1")) != int(given_sum)


@settings(max_examples=300, deadline=None)
@given(value=st.floats(-1e5, 1e5, allow_nan=False))
def test_format_number_round_trips_within_its_precision(value):
    text = format_number(value)
    assert "e" not in text.lower() and text != "-0" and len(text) <= 12
    assert float(text) == pytest.approx(value, abs=5.1e-5)


class CorruptionBench:
    """A board and a driver for the examples of the corruption property.

    Every example starts from the same state, shoulder at 0 and line numbers from the
    example (``M110``), so that hypothesis can replay and shrink a failing one. After
    an example that did not finish (the driver faulted, or a move is left undone), the
    next one gets a fresh simulated arm, board and driver.
    """

    def __init__(self):
        self._stack = ExitStack()
        self.robot: MarlinRobot | None = None
        self.port: FlakyPort | None = None
        self.clean = False

    def start(self, first_line: int) -> tuple[MarlinRobot, FlakyPort]:
        if not self.clean:
            self.close()
            sim = SimRig(load_rig("vicra"), seed=0, profile="ideal")
            _, self.robot = self._stack.enter_context(connected(sim, max_resends=8))
            self.port = self.robot._serial = FlakyPort(self.robot._serial, [])
        self.clean = False
        self.robot._command(f"M110 N{first_line - 1}")    # Marlin takes M110's own N
        self.robot._next_line = first_line
        self.port.plan, self.port.flipped, self.port.harmless = [], 0, 0
        return self.robot, self.port

    def close(self) -> None:
        self._stack.close()
        self._stack = ExitStack()


@pytest.fixture(scope="module")
def corruption_bench():
    bench = CorruptionBench()
    try:
        yield bench
    finally:
        bench.close()


# Derandomized: every run tries the same 40 examples (the draws are seeded).
@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(plan=st.lists(st.one_of(st.none(), st.integers(0, 8 * 40)), max_size=6),
       size=st.integers(-20, 20).filter(bool), first_line=st.integers(1, 10**6))
def test_corrupted_lines_are_resent_until_the_move_is_exact(corruption_bench, plan, size,
                                                            first_line):
    robot, port = corruption_bench.start(first_line)
    resends = robot.stats.resends
    port.plan = list(plan)
    robot.move_joints({"shoulder": size * DEG}, speed=2.0)
    port.plan = []
    assert robot.faulted is None
    assert robot.logical_position()["shoulder"] == pytest.approx(size * DEG)
    assert robot.firmware_position()["shoulder"] == pytest.approx(size * DEG, abs=1e-9)
    assert robot.stats.resends - resends == port.flipped
    event(f"{port.flipped} corrupted lines, {port.harmless} harmless")
    robot.move_joints({"shoulder": -size * DEG}, speed=2.0)    # back to where examples start
    corruption_bench.clean = True


def test_a_checksum_marlin_still_reads_right_is_not_a_corrupted_line(vicra):
    # A line whose checksum is 0: its digit turned into a blank still reads as 0 (strtol),
    # so Marlin takes the line as sent, asks for nothing again and the move runs once.
    probe = ArmProbe(vicra.arm)
    with connected(vicra, arm=probe) as (_, robot):
        number = robot._next_line
        size = next(s for s in range(1, 40) if gcode_checksum(f"N{number} G1 X{s} F7200") == 0)
        wire = numbered_line(number, f"G1 X{size} F7200")
        robot._serial = FlakyPort(robot._serial, [8 * (len(wire) - 2) + 4])   # '0' -> ' '
        robot.move_joints({"shoulder": size * DEG}, speed=2.0)
        assert robot._serial.written[0] == wire[:-2] + b" \n"
        assert (robot._serial.flipped, robot._serial.harmless) == (0, 1)
        assert robot.stats.resends == 0 and len(probe.moves()) == 1
        assert robot.firmware_position()["shoulder"] == pytest.approx(size * DEG, abs=1e-9)


# ----------------------------------------------------------------------------- injected faults

MOVE = {"shoulder": 10 * DEG}

# fault -> (the error, what its message names); every one is a RobotProtocolError or
# a timeout, and each is followed by M112.
FAULTS = {
    "stray_ok": (UnexplainedReplyError, "unexplained"),
    "lost_ok": (RobotTimeoutError, "no answer within"),
    "dropped_move": (StepCountError, r"shoulder \+0 steps, \+444\.\.\+445 commanded"),
    "restart": (FirmwareRestartError, "restarted"),
    "garbage": (UnexplainedReplyError, "line noise"),
    "silent": (RobotTimeoutError, "no answer within"),
}


@pytest.mark.parametrize("advanced_ok", [False, True], ids=["ok", "advanced_ok"])
@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_an_injected_fault_is_typed_stops_the_arm_and_is_not_believed(vicra, fault,
                                                                       advanced_ok):
    error, words = FAULTS[fault]
    # timeout_s: long enough that no good reply is late on a loaded machine, and the
    # faults that are timeouts (lost_ok, silent) cost 1 s each.
    with connected(vicra, firmware={"advanced_ok": advanced_ok}, timeout_s=1.0) as (fw,
                                                                                   robot):
        robot.move_joints(MOVE, speed=2.0)               # a good move first
        believed = robot.logical_position()
        assert robot._advanced_ok is advanced_ok
        fw.inject(fault)
        with pytest.raises(error, match=words) as caught:
            robot.move_joints(MOVE, speed=2.0)
        assert fw.port in str(caught.value)
        assert robot.logical_position() == believed      # the faulted move is not believed
        if fault != "silent":
            assert wait_until(lambda: "M112" in fw.received)
        else:
            assert robot._serial.out_waiting == 0 and wait_until(lambda: vicra.arm.halted)
        with pytest.raises(RobotFaultedError):
            robot.move_joints(MOVE)


def test_inject_refuses_an_unknown_fault(vicra):
    with FakeMarlin(vicra.arm, time_scale=0, boot_delay_s=0.05) as fw:
        with pytest.raises(ValueError, match="unknown fault"):
            fw.inject("gremlins")


@pytest.mark.parametrize("advanced_ok", [False, True], ids=["ok", "advanced_ok"])
def test_the_strict_fake_marlin_moves_the_arm_exactly(vicra, advanced_ok):
    probe = ArmProbe(vicra.arm)
    spu = {j.name: j.steps_per_unit * (math.pi / 180 if j.unit == "rad" else 1e-3)
           for j in vicra.rig.joints}
    moves = [{"shoulder": 0.05 * DEG}, {"elbow": -7.3 * DEG, "z": -0.0123},
             {"shoulder": 12.34 * DEG, "elbow": 1.01 * DEG}, {"z": 0.0004}]
    with connected(vicra, arm=probe, firmware={"advanced_ok": advanced_ok}) as (_, robot):
        start = dict(robot._counts)
        robot.set_position({"shoulder": 5 * DEG})        # G92: Count does not change
        commanded = {name: 0 for name in robot.joint_names}
        for move in moves * 3:
            before = dict(robot._counts)
            robot.move_joints(move, speed=2.0)
            for name in robot.joint_names:
                commanded[name] += robot._counts[name] - before[name]
        counts = robot._read_counts()
        native = {n: start[n] / spu[n] + sum(m.get(n, 0.0) for m in moves * 3) * (
            math.degrees(1.0) if n != "z" else 1000.0) for n in robot.joint_names}
        for name in robot.joint_names:
            assert counts[name] - start[name] == commanded[name]
            assert commanded[name] == round(native[name] * spu[name]) - start[name]
            assert sum(steps[name] for steps, _ in probe.moves()) == commanded[name]
        assert robot.faulted is None


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=200))
def test_any_bytes_classify_without_crashing(data):
    for reply in MarlinReplyParser().feed(data + b"\n"):
        assert isinstance(reply.kind, ReplyKind)
        if reply.kind is ReplyKind.OK and reply.advanced:
            assert reply.planner_free >= 0 and reply.buffer_free >= 0


@settings(max_examples=300, deadline=None)
@given(number=st.one_of(st.none(), st.integers(-5, 10**7)), planner=st.integers(0, 255),
       buffer=st.integers(0, 255))
def test_advanced_ok_shapes_parse_n_p_b(number, planner, buffer):
    text = "ok" + (f" N{number}" if number is not None else "") + f" P{planner} B{buffer}"
    reply = classify_reply(text)
    assert reply.kind is ReplyKind.OK and reply.advanced
    assert (reply.line, reply.planner_free, reply.buffer_free) == (number, planner, buffer)
    assert not classify_reply("ok").advanced and classify_reply("ok").line is None
