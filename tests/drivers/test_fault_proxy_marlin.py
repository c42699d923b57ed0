"""MarlinRobot through a fault-injecting proxy, on the fake Marlin and on the real one.

Issue 9's defences, proven against the firmware users flash: a
:class:`~tests.drivers.fault_proxy.FaultProxy` sits between the real
:class:`~drivers.robots.marlin.MarlinRobot` and either our fake Marlin
(:class:`~drivers.sim.firmware.FakeMarlin` on a SimRig) or Marlin 2.1.2.1 itself on a
simulated RAMPS 1.4 (:func:`drivers.sim.boards.marlin_board`, built from the rig's own
settings; those tests skip when the firmware bundle or a Debian package is absent).
For every fault the driver either recovers exactly (the step count at the pins is the
one commanded) or stops with a typed error naming it; it never believes a position
the board did not reach.

Nothing here waits on the boards' speed beyond the driver's documented timeouts:
every wait is on a condition with a deadline.
"""

from __future__ import annotations

import math
import os
import re
import time
import tty
from contextlib import ExitStack

import pytest

from drivers.robots.marlin import MarlinRobot
from drivers.robots.marlin_link import READ_POLL_S
from drivers.robots.serial_link import (
    RobotFaultedError,
    RobotLinkError,
    RobotProtocolError,
    RobotTimeoutError,
    UnexplainedReplyError,
)
from drivers.sim import SimRig, load_rig
from drivers.sim.firmware import FakeMarlin
from tests.drivers.arm_probe import ArmProbe
from tests.drivers.fault_proxy import BOARD, HOST, FaultProxy

DEG = math.pi / 180
SMALL = {"shoulder": 5 * DEG}      # 5 x 44.444 = 222.2 steps: 222, whatever the start
SMALL_STEPS = {"shoulder": 222, "elbow": 0, "z": 0}
BOOT_SIM_S = 2.5       # board time by which Marlin 2.1 has booted (its banner ends < 1 s)
WAIT_S = 60.0          # deadline of a condition that should come true at once
CLOSE_BOUND_S = 1.0 + 10 * READ_POLL_S    # a vanished port noticed by then (loaded host)
# Every move here is short: the timeout only has to outlast a loaded host (the tests of
# timeouts shorten it once connected, so the handshake is never what times out).
OPTIONS = {"timeout_s": 30.0, "boot_timeout_s": 0.5, "banner_quiet_s": 0.05,
           "servo_wait_s": 0.0}
FAKE, REAL = "fake", "real"
ALL = [(FAKE, False), (FAKE, True), (REAL, False), (REAL, True)]
MAIN = [(FAKE, False), (FAKE, True), (REAL, True)]    # the project's default: ADVANCED_OK
ADVANCED = [(FAKE, True), (REAL, True)]


def _ids(param) -> str:
    kind, advanced_ok = param
    return f"{kind}-{'advanced' if advanced_ok else 'plain'}"


class Bench:
    """A Marlin board (the fake or the real firmware) behind a FaultProxy.

    ``pins()`` gives the STEP pulses made so far per joint (signed by direction): the
    real board's counts at its pins, or the steps the fake asked of the simulated arm.
    """

    def __init__(self, kind: str, advanced_ok: bool, rig, proxy: FaultProxy, pins):
        self.kind = kind
        self.advanced_ok = advanced_ok
        self.rig = rig
        self.proxy = proxy
        self.pins = pins

    def connect(self, timeout_s: float | None = None, **options) -> MarlinRobot:
        """A MarlinRobot through the proxy; ``timeout_s`` (s) applies once connected."""
        robot = MarlinRobot(self.rig, self.proxy.port, **{**OPTIONS, **options})
        if timeout_s is not None:
            robot.timeout_s = timeout_s
        return robot

    def halted(self) -> bool:
        """Whether the driver's M112 reached the board and the board says it is halted."""
        return self.proxy.wait_for(lambda p: p.seen(HOST, rb"^M112\n")
                                   and p.seen(BOARD, r"kill\(\) called"), WAIT_S)

    def pins_settle(self, expected: dict[str, int]) -> bool:
        """Wait until the pins show ``expected`` (the real board writes its status every
        0.1 s); a wrong count is then seen as a timeout of WAIT_S, never as a pass."""
        deadline = time.monotonic() + (WAIT_S if self.kind == REAL else 0.0)
        while self.pins() != expected and time.monotonic() < deadline:
            time.sleep(0.05)
        return self.pins() == expected


def _fake_bench(stack: ExitStack, advanced_ok: bool) -> Bench:
    sim = SimRig(load_rig("vicra"), seed=0, profile="ideal")
    probe = ArmProbe(sim.arm)
    fw = stack.enter_context(FakeMarlin(probe, time_scale=1.0, boot_delay_s=0.05,
                                        advanced_ok=advanced_ok))
    proxy = stack.enter_context(FaultProxy(fw.port, seed=19))     # the fake boots now
    # Past its first echo: line only echo lines of the banner can follow, harmless.
    assert proxy.wait_for(lambda p: p.seen(BOARD, rb"^echo:"), WAIT_S)

    def pins() -> dict[str, int]:
        total = dict.fromkeys((j.name for j in sim.rig.joints), 0)
        for steps, _ in probe.moves():
            for name, value in steps.items():
                total[name] += value
        return total

    return Bench(FAKE, advanced_ok, sim.rig, proxy, pins)


def _real_bench(stack: ExitStack, advanced_ok: bool) -> Bench:
    try:
        from drivers.robots.marlin_config import marlin_settings, render_settings
        from drivers.sim.boards import BoardUnavailable, marlin_board
    except ImportError as error:                     # pragma: no cover - other branches
        pytest.skip(f"real Marlin: {error}")
    rig = load_rig("vicra")
    try:
        board = stack.enter_context(
            marlin_board(render_settings(marlin_settings(rig, advanced_ok=advanced_ok))))
    except BoardUnavailable as error:
        pytest.skip(f"real Marlin: {error}")
    proxy = stack.enter_context(FaultProxy(board.port, seed=19))
    # Already running, as a board without auto-reset: connect once it has booted.
    board.wait_status(lambda s: s["sim"] >= BOOT_SIM_S, timeout=WAIT_S)
    letters = dict(zip((j.name for j in rig.joints), "XYZ", strict=True))

    def pins() -> dict[str, int]:
        status = board.status()
        return {name: status[letter]["steps"] for name, letter in letters.items()}

    return Bench(REAL, advanced_ok, rig, proxy, pins)


def _bench(request):
    kind, advanced_ok = request.param
    with ExitStack() as stack:
        bench = (_fake_bench if kind == FAKE else _real_bench)(stack, advanced_ok)
        yield bench
        # Shown with a failure only: what passed the proxy last.
        for passage in bench.proxy.passages()[-30:]:
            print(f"{passage.time:.3f} {passage.direction:5} {passage.data!r} "
                  f"{passage.fault or ''}")


bench_all = pytest.fixture(params=ALL, ids=_ids)(_bench)
bench = pytest.fixture(params=MAIN, ids=_ids)(_bench)
bench_advanced = pytest.fixture(params=ADVANCED, ids=_ids)(_bench)


def _line_number(passage) -> int:
    return int(re.match(rb"N(\d+)", passage.original).group(1))


def _assert_not_believed(robot: MarlinRobot, before: dict[str, float]) -> None:
    """After a fault: the driver kept the last position it checked and refuses to go on."""
    assert robot.faulted is not None
    assert robot.logical_position() == before
    with pytest.raises(RobotFaultedError, match="connect again"):
        robot.move_joints(SMALL, speed=1.0)


# ----------------------------------------------------------------------------- corruption

def test_corrupted_lines_are_resent_and_the_move_is_exact(bench_all):
    proxy = bench_all.proxy
    with bench_all.connect() as robot:
        for command in (rb" G1 ", rb" M400\*", rb" M114\*"):
            proxy.corrupt(match=command)
        robot.move_joints(SMALL, speed=1.0)
        assert robot.stats.resends == 3
        assert robot.logical_position()["shoulder"] == pytest.approx(
            bench_all.rig.start["shoulder"] + 5 * DEG, abs=1e-12)
    assert bench_all.pins_settle(SMALL_STEPS)
    corrupted = proxy.passages(HOST, fault="corrupt")
    assert len(corrupted) == 3
    for passage in corrupted:
        # One bit, inside the command: the line number stayed, the checksum caught it.
        assert sum(bin(a ^ b).count("1") for a, b in zip(passage.data, passage.original,
                                                         strict=True)) == 1
        assert proxy.seen(BOARD, rf"^Resend: {_line_number(passage)}\n")
    assert proxy.seen(BOARD, r"^Error:checksum mismatch")


def test_a_line_refused_more_than_max_resends_is_a_fault_and_stops_the_arm(bench):
    with bench.connect(max_resends=2) as robot:
        before = robot.logical_position()
        bench.proxy.corrupt(match=rb" G1 ", count=3)
        with pytest.raises(RobotProtocolError, match="refused 3 times") as caught:
            robot.move_joints(SMALL, speed=1.0)
        assert caught.value.command.startswith("G1 X5 ")
        assert bench.halted()
        _assert_not_believed(robot, before)
    assert bench.pins_settle(dict.fromkeys(SMALL_STEPS, 0))     # no copy ever ran


# ----------------------------------------------------------------------------- lost lines

@pytest.mark.parametrize("lost", ["G1", "M400"])
def test_a_dropped_line_times_out_and_stops_the_arm(bench, lost):
    timeout_s = 2.0
    with bench.connect(timeout_s=timeout_s) as robot:
        before = robot.logical_position()
        bench.proxy.drop(match=rf" {lost}[ *]")
        started = time.monotonic()
        with pytest.raises(RobotTimeoutError, match="no answer within") as caught:
            robot.move_joints(SMALL, speed=1.0)
        assert time.monotonic() - started >= timeout_s      # waited out its allowance
        assert caught.value.command.split()[0] == lost
        assert bench.halted()
        _assert_not_believed(robot, before)
    # A lost G1 never ran; after a lost M400 the move did run, but was not believed.
    assert bench.pins_settle(SMALL_STEPS if lost == "M400" else dict.fromkeys(SMALL_STEPS, 0))


# ----------------------------------------------------------------------------- stray ok

def test_a_stray_ok_between_lines_is_unexplained_and_nothing_is_sent(bench_all):
    proxy = bench_all.proxy
    with bench_all.connect() as robot:
        before = robot.logical_position()
        sent = len(proxy.passages(HOST))
        proxy.stray()
        # The driver looks at what came unasked before each line: wait until it is there.
        deadline = time.monotonic() + WAIT_S
        while not robot._serial.in_waiting and time.monotonic() < deadline:
            time.sleep(0.01)
        with pytest.raises(UnexplainedReplyError, match="no line outstanding"):
            robot.move_joints(SMALL, speed=1.0)
        assert bench_all.halted()
        assert not any(re.match(rb"N\d+ ", p.original) for p in proxy.passages(HOST)[sent:])
        _assert_not_believed(robot, before)
    assert bench_all.pins_settle(dict.fromkeys(SMALL_STEPS, 0))


@pytest.mark.parametrize("after", ["G1", "M400"])
def test_a_stray_ok_for_an_outstanding_line_is_unexplained(bench_all, after):
    # Without ADVANCED_OK a bare ok cannot be told from the board's: the replies fall
    # one behind, and the step check's M114 is answered without its report (or, when
    # the board's own ok came in the same read, it is left over before the next line).
    # With ADVANCED_OK the bare ok has the wrong shape at once.
    message = ("ADVANCED_OK shape" if bench_all.advanced_ok
               else "answered without its position report|no line outstanding")
    with bench_all.connect() as robot:
        before = robot.logical_position()
        bench_all.proxy.stray(after=rf" {after}[ *]")
        with pytest.raises(UnexplainedReplyError, match=message):
            robot.move_joints({"shoulder": 20 * DEG}, speed=1.0)
        assert bench_all.halted()
        _assert_not_believed(robot, before)


@pytest.mark.parametrize("after", ["G1", "M400"])
def test_an_advanced_ok_for_the_outstanding_line_is_caught_at_the_next(bench_advanced, after):
    # The worst stray: exactly what the board would say for that line. The driver takes
    # it; the board's own ok then names a line that is no longer outstanding.
    bench = bench_advanced
    with bench.connect() as robot:
        before = robot.logical_position()
        number = robot._next_line + (0 if after == "G1" else 1)
        bench.proxy.stray(f"ok N{number} P15 B3\n".encode(), after=rf" {after}[ *]")
        # Its ok comes at once, in the same read as the board's own or after it.
        with pytest.raises(UnexplainedReplyError, match=rf"answers line {number}, while "
                           rf"line {number + 1} is outstanding|'ok N{number} P\d+ B\d+' "
                           "with no line outstanding"):
            robot.move_joints({"shoulder": 20 * DEG}, speed=1.0)
        assert bench.halted()
        _assert_not_believed(robot, before)


# ----------------------------------------------------------------------------- delays

def test_replies_delayed_within_the_timeout_are_waited_for(bench):
    delay_s = 0.5
    with bench.connect(timeout_s=3.0) as robot:
        for line in (rb" G1 ", rb" M400\*", rb" M114\*"):
            bench.proxy.delay(delay_s, after=line)
        started = time.monotonic()
        robot.move_joints(SMALL, speed=1.0)
        assert time.monotonic() - started >= 3 * delay_s
        assert len(bench.proxy.passages(BOARD, fault="delay")) == 3
        assert robot.faulted is None
    assert bench.pins_settle(SMALL_STEPS)


def test_a_reply_delayed_past_the_timeout_is_a_timeout_and_stops_the_arm(bench):
    timeout_s, delay_s = 1.5, 4.0
    with bench.connect(timeout_s=timeout_s) as robot:
        before = robot.logical_position()
        bench.proxy.delay(delay_s, after=rb" G1 ")
        started = time.monotonic()
        with pytest.raises(RobotTimeoutError, match="no answer within 1.5 s") as caught:
            robot.move_joints(SMALL, speed=1.0)
        elapsed = time.monotonic() - started
        assert timeout_s <= elapsed < delay_s               # not the late ok's arrival
        assert caught.value.command.startswith("G1 ")
        assert bench.halted()
        _assert_not_believed(robot, before)


# ----------------------------------------------------------------------------- the port

def test_the_port_vanishing_mid_move_is_a_link_error_at_once(bench):
    proxy = bench.proxy
    with bench.connect() as robot:
        before = robot.logical_position()
        proxy.close_host(after=rb" M400\*")
        with pytest.raises(RobotLinkError, match="serial link failed") as caught:
            robot.move_joints({"shoulder": 60 * DEG}, speed=0.5)     # 2 s
        noticed = time.monotonic()
        (closed,) = proxy.passages(HOST, fault="close")
        # A driver that missed it would wait out M400's allowance (5 s + 2 x 2 s).
        assert noticed - closed.time < CLOSE_BOUND_S
        assert caught.value.command == "M400"
        assert not os.path.exists(proxy.port)
        _assert_not_believed(robot, before)


def test_a_port_gone_before_the_next_line_is_a_link_error_and_nothing_moves(bench):
    proxy = bench.proxy
    with bench.connect() as robot:
        before = robot.logical_position()
        sent = len(proxy.passages(HOST))
        proxy.close_host()
        assert proxy.wait_for(lambda p: not p.host_open, WAIT_S)
        with pytest.raises(RobotLinkError):
            robot.move_joints(SMALL, speed=1.0)
        assert proxy.passages(HOST)[sent:] == proxy.passages(HOST, fault="close")
        _assert_not_believed(robot, before)
    assert bench.pins_settle(dict.fromkeys(SMALL_STEPS, 0))


# ----------------------------------------------------------------------------- the proxy

class _Board:
    """The test as the board: the far end of a pseudo-terminal the proxy relays."""

    def __init__(self):
        self.fd, slave = os.openpty()
        tty.setraw(slave)
        self.port = os.ttyname(slave)
        os.close(slave)

    def read(self, size: int) -> bytes:
        data, deadline = b"", time.monotonic() + WAIT_S
        while len(data) < size and time.monotonic() < deadline:
            data += os.read(self.fd, size - len(data))
        return data

    def close(self):
        os.close(self.fd)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_proxy_flips_one_bit_of_the_command_as_its_seed_says(seed):
    board = _Board()
    try:
        flips = []
        for _ in range(2):                          # the same seed: the same bit
            with FaultProxy(board.port, seed=seed) as proxy:
                host = os.open(proxy.port, os.O_RDWR | os.O_NOCTTY)
                try:
                    tty.setraw(host)
                    proxy.corrupt(match=rb"G1")
                    line = b"N12 G1 X5 F3600*23\n"
                    os.write(host, b"N11 M114*0\n" + line)
                    assert board.read(11) == b"N11 M114*0\n"      # no match: as sent
                    flips.append(board.read(len(line)))
                finally:
                    os.close(host)
        assert flips[0] == flips[1] != line
        assert flips[0].startswith(b"N12 ") and flips[0].endswith(b"*23\n")
        assert sum(bin(a ^ b).count("1") for a, b in zip(flips[0], line, strict=True)) == 1
    finally:
        board.close()


def test_the_proxy_in_bytes_mode_addresses_bytes_of_the_next_frame():
    board = _Board()
    try:
        with FaultProxy(board.port, mode="bytes") as proxy:
            host = os.open(proxy.port, os.O_RDWR | os.O_NOCTTY)
            try:
                tty.setraw(host)
                proxy.corrupt(index=2, bit=7)
                os.write(host, b"\x01\x02")
                assert board.read(2) == b"\x01\x02"
                os.write(host, b"\x03\x04")                   # the frame's bytes 2 and 3
                assert board.read(2) == b"\x83\x04"
                os.write(board.fd, b"\xaa")                   # a reply: a new frame begins
                assert proxy.wait_for(lambda p: p.passages(BOARD), WAIT_S)
                proxy.drop(size=1)
                os.write(host, b"\x05\x06")
                assert board.read(1) == b"\x06"
                assert proxy.armed() == []
            finally:
                os.close(host)
    finally:
        board.close()
