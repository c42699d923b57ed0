"""Parity: raw G-code protocol tests, run against the fake Marlin and the real one.

Each test runs on :class:`~drivers.sim.firmware.FakeMarlin` (paced on the wall clock)
and on the real Marlin 2.1.2.1 on its simulated RAMPS board (:mod:`tests.drivers.
marlin_boards`), with ``ADVANCED_OK`` on, and where the replies depend on it, off.
Where they differ, the fake is wrong: it was made to answer as the real one does.
What the steppers did is read at the real board's pins (its status file) and, for the
fake, from the arm it drives (:class:`ArmProbe`). The real board keeps running between
tests (one per module); a test that needs a power-up board restarts it. Nothing waits
on the board's speed (0.8-3x real time): replies and status rewrites are waited for
with generous timeouts.
"""

from __future__ import annotations

import itertools
import os
import select
import time
from dataclasses import dataclass, field

import pytest

serial = pytest.importorskip("serial")

from drivers.sim import SimRig  # noqa: E402
from drivers.sim.boards import Board  # noqa: E402
from drivers.sim.firmware import FakeMarlin  # noqa: E402
from drivers.sim.firmware.marlin_axes import CAPABILITIES  # noqa: E402
from tests.drivers.arm_probe import ArmProbe  # noqa: E402
from tests.drivers.marlin_boards import (  # noqa: E402
    KILLED,
    RIG,
    SPU,
    TIMEOUT_S,
    settled,
    start_board,
    steps,
    uart_lines,
)

BUSY = "echo:busy: processing"
SHUTDOWN = "echo:M112 Shutdown"
LAST_BANNER_LINE = "echo:  M206 X0.00 Y0.00 Z0.00"     # Marlin 2.1.2.1's settings report
POWER_UP_M114 = "X:-120.00 Y:-140.00 Z:0.00 Count X:-5333 Y:-6222 Z:0"
X_STEPS_PER_S = 10 * SPU["shoulder"]                     # F600 on X: 10 deg/s
QUIET_S = 1.5                                            # a silence that is an answer
_tokens = itertools.count()


def numbered(number: int, text: str) -> str:
    body = f"N{number} {text}"
    checksum = 0
    for byte in body.encode("latin-1"):
        checksum ^= byte
    return f"{body}*{checksum}"


class Host:
    """A bare G-code host on a port: bytes out, lines back (every line, echo: too)."""

    def __init__(self, port: str):
        self.serial = serial.Serial(port, 250000, timeout=0.05)
        self._buffer = b""

    def send(self, text: str | bytes) -> None:
        self.serial.write(text if isinstance(text, bytes) else text.encode("latin-1") + b"\n")

    def lines(self, until=lambda line: False, timeout: float = 2 * TIMEOUT_S) -> list[str]:
        """Lines up to and including the first for which ``until`` holds, or all that
        came within ``timeout`` s."""
        out, deadline = [], time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._buffer += self.serial.read(4096)
            while b"\n" in self._buffer:
                raw, self._buffer = self._buffer.split(b"\n", 1)
                out.append(raw.decode("latin-1").rstrip("\r"))
                if until(out[-1]):
                    return out
        return out

    def reply(self, text: str | bytes | None = None, timeout: float = 2 * TIMEOUT_S) -> list[str]:
        """Send ``text`` (if any); the lines up to and including the next ``ok``."""
        if text is not None:
            self.send(text)
        lines = self.lines(lambda line: line == "ok" or line.startswith("ok "), timeout)
        assert lines and lines[-1].startswith("ok"), f"no ok after {text!r}: {lines}"
        return lines

    def sync(self) -> None:
        """Skip whatever came before: an unknown command's echo marks where replies begin."""
        token = f"SYNC{next(_tokens)}"
        self.send(f"\n{token}")
        self.lines(lambda line: line == f'echo:Unknown command: "{token}"')
        self.lines(lambda line: line.startswith("ok"))

    def close(self) -> None:
        self.serial.close()


@dataclass
class Target:
    """One board under test, fake or real, and what its steppers did."""

    kind: str
    advanced_ok: bool
    port: str
    board: Board | None = None
    probe: ArmProbe | None = None
    hosts: list[Host] = field(default_factory=list)
    killed: bool = False                  # the real board needs a restart after the test

    def host(self) -> Host:
        """A host on the board, past whatever it printed before (the fake's banner)."""
        host = Host(self.port)
        self.hosts.append(host)
        host.sync()
        return host

    def x_steps(self) -> int:
        """X's STEP count so far: at the real board's pins, or the fake's arm's moves."""
        if self.board is not None:
            return steps(self.board.status())["shoulder"]
        return sum(move["shoulder"] for move, _ in self.probe.moves())

    def settled_x(self) -> int:
        """X's count once the steppers stand (the real one's pins, read twice alike)."""
        if self.board is not None:
            return settled(self.board)["shoulder"]
        return self.x_steps()

    def wait_for_motion(self, start: int) -> None:
        """Until X has moved (the real pins), or for the fake a while into its block (the
        fake's arm gets a block's steps once its time is over, or it is cut)."""
        if self.board is not None:
            self.board.wait_status(lambda s: steps(s)["shoulder"] != start, timeout=20.0)
        else:
            time.sleep(0.5)

    def ok(self, number: int | None = None, planner: int = 15) -> str:
        """The ok Marlin sends for a line: ADVANCED_OK's ``ok [N<n>] P<free> B3`` or bare."""
        if not self.advanced_ok:
            return "ok"
        return f"ok {'' if number is None else f'N{number} '}P{planner} B3"


def _fake(advanced_ok: bool):
    sim = SimRig(RIG, seed=0, profile="ideal")
    probe = ArmProbe(sim.arm)
    with FakeMarlin(probe, time_scale=1.0, reset_on_connect=False, boot_delay_s=0.0,
                    advanced_ok=advanced_ok) as fake:
        yield Target("fake", advanced_ok, fake.port, probe=probe)


def _real(board: Board, advanced_ok: bool, fresh: bool):
    if fresh:
        board.restart()
        _wait_for_boot(board)
    target = Target("real", advanced_ok, board.port, board=board)
    yield target
    for host in target.hosts:
        host.close()
    if target.killed:
        board.restart()
        _wait_for_boot(board)


def _wait_for_boot(board: Board) -> list[str]:
    """The real board's banner, once printed whole (its UART log: the pty may lose it)."""
    deadline = time.monotonic() + TIMEOUT_S
    while LAST_BANNER_LINE not in (lines := uart_lines(board)):
        assert time.monotonic() < deadline, f"no banner in {TIMEOUT_S} s: {lines[-5:]}"
        time.sleep(0.05)
    return lines


@pytest.fixture(scope="module")
def board():
    with start_board(advanced_ok=True, uart_log=True) as running:
        _wait_for_boot(running)
        yield running


@pytest.fixture(scope="module")
def plain_board():
    with start_board(advanced_ok=False, uart_log=True) as running:
        _wait_for_boot(running)
        yield running


def _make(request, kind: str, advanced_ok: bool, fresh: bool):
    if kind == "fake":
        yield from _fake(advanced_ok)
        return
    real = request.getfixturevalue("board" if advanced_ok else "plain_board")
    yield from _real(real, advanced_ok, fresh)


@pytest.fixture(params=["fake", "real"])
def target(request):
    """A running board with ADVANCED_OK, fake or real."""
    yield from _make(request, request.param, True, fresh=False)


@pytest.fixture(params=["fake", "real"])
def fresh(request):
    """A board just powered up, with ADVANCED_OK, fake or real."""
    yield from _make(request, request.param, True, fresh=True)


@pytest.fixture(params=[("fake", True), ("real", True), ("fake", False), ("real", False)],
                ids=["fake-advanced_ok", "real-advanced_ok", "fake-plain_ok", "real-plain_ok"])
def any_ok(request):
    """A running board with ADVANCED_OK on and off, fake or real."""
    yield from _make(request, *request.param, fresh=False)


# ----------------------------------------------------------------------------- boot, M115

def _raw_banner(port: str) -> list[str]:
    """The fake's banner as its port opens (a plain open: pyserial's open flushes what
    came meanwhile, and the fake boots at once)."""
    fd, data = os.open(port, os.O_RDWR | os.O_NOCTTY), b""
    try:
        deadline = time.monotonic() + TIMEOUT_S
        while LAST_BANNER_LINE.encode() + b"\n" not in data:
            assert time.monotonic() < deadline, f"no banner: {data[-200:]!r}"
            if select.select([fd], [], [], 0.1)[0]:
                data += os.read(fd, 4096)
    finally:
        os.close(fd)
    return data.decode("latin-1").splitlines()


def test_boot_banner(fresh):
    if fresh.kind == "real":
        lines = _wait_for_boot(fresh.board)
        banner = lines[lines.index("start"):lines.index(LAST_BANNER_LINE) + 1]
    else:
        banner = _raw_banner(fresh.port)
    assert banner[:3] == ["start", "PowerUp", "Marlin 2.1.2.1"]    # no echo: on these
    assert banner[3] == "echo: Last Updated: 2023-05-16 | Author: (none, default config)"
    assert all(line.startswith("echo:") for line in banner[3:])
    for line in ("echo:Hardcoded Default Settings Loaded", "echo:  M92 X44.44 Y44.44 Z400.00",
                 "echo:  M203 X180.00 Y180.00 Z120.00"):
        assert line in banner
    assert banner[-1] == LAST_BANNER_LINE
    assert not any("Soft endstops" in line for line in banner)


def test_m115_firmware_name_and_capabilities(target):
    info = target.host().reply("M115")
    name, *caps, ok = info
    # What the driver reads: the name between FIRMWARE_NAME: and SOURCE_CODE_URL, and
    # Cap:EMERGENCY_PARSER:1.
    assert name.startswith("FIRMWARE_NAME:Marlin 2.1.2.1 (")
    assert name.split(") ", 1)[1] == (
        "SOURCE_CODE_URL:github.com/MarlinFirmware/Marlin PROTOCOL_VERSION:1.0 "
        "MACHINE_TYPE:3D Printer EXTRUDER_COUNT:0 UUID:cede2a2f-41a2-4748-9b12-c55c62f367ff")
    assert caps == [f"Cap:{cap}" for cap in CAPABILITIES]
    assert "Cap:EMERGENCY_PARSER:1" in caps
    assert ok == target.ok()


# ----------------------------------------------------------------------------- line numbers

def test_m110_line_numbers_checksums_and_resend(any_ok):
    t, host = any_ok, any_ok.host()
    error = "Error:Line Number is not Last Line Number+1, Last Line: "
    assert host.reply(numbered(0, "M110 N0")) == [t.ok(0)]
    assert host.reply(numbered(5, "M400")) == [f"{error}0", "Resend: 1", "ok"]
    assert host.reply(numbered(1, "M400")) == [t.ok(1)]
    host.send(numbered(1, "M400"))                     # the last line again: dropped
    host.send(numbered(0, "M400"))                     # and the one before it
    assert host.reply(numbered(2, "M400")) == [t.ok(2)]
    bad = numbered(3, "M400")[:-1] + "0"
    assert host.reply(bad) == ["Error:checksum mismatch, Last Line: 2", "Resend: 3", "ok"]
    assert host.reply("N3 M400") == ["Error:No Checksum with line number, Last Line: 2",
                                     "Resend: 3", "ok"]
    assert host.reply(numbered(3, "M400") + " ; a comment after the checksum") == [t.ok(3)]
    assert host.reply("M400*99") == [t.ok()]           # unnumbered: no checksum checked
    assert host.reply("M999") == ["Resend: 4", "ok"]           # asks for the next line,
    assert host.reply() == [t.ok()]                             # then its own ok
    assert host.reply("M999 S1") == [t.ok()]                      # S1: no resend
    assert host.reply(numbered(7, "M110 N7")) == [t.ok(7)]        # M110 needs no sequence
    assert host.reply("M110 N100") == [t.ok()]
    assert host.reply(numbered(101, "M400")) == [t.ok(101)]
    assert host.reply("n102 M400") == ['echo:Unknown command: "n102 M400"', t.ok()]


def test_ok_reports_planner_and_buffer_room(any_ok):
    t, host = any_ok, any_ok.host()
    host.reply("G91")
    start = t.x_steps()
    assert host.reply("G1 X5 F300") == [t.ok(planner=14)]        # 1 s: still running
    assert host.reply(numbered(0, "M110 N0")) == [t.ok(0, planner=14)]
    assert host.reply(numbered(1, "M400")) == [t.ok(1)]
    assert host.reply("G1 X-5 F3000") == [t.ok(planner=14)]
    host.reply("M400")
    assert t.settled_x() == start


# ----------------------------------------------------------------------------- moves, M114

def _m114(host) -> tuple[dict[str, float], dict[str, int]]:
    report, _ok = host.reply("M114")
    position, counts = report.split(" Count ")
    return ({k: float(v) for k, v in (w.split(":") for w in position.split())},
            {k: int(v) for k, v in (w.split(":") for w in counts.split())})


def test_power_up_m114_g92_count_relative_moves_and_servos(fresh):
    t, host = fresh, fresh.host()
    assert host.reply("M114") == [POWER_UP_M114, t.ok()]
    assert host.reply("M280 P0") == ["echo: Servo 0: 93", t.ok()]   # the 1500 us default
    assert host.reply("M280 P1") == ["echo: Servo 1: 93", t.ok()]
    # G92 shifts the logical position only (a workspace offset), and reports it.
    assert host.reply("G92 X0 Y90 Z250") == [
        "X:0.00 Y:90.00 Z:250.00 Count X:-5333 Y:-6222 Z:0", t.ok()]
    start = t.x_steps()
    host.reply("G1 X10.5 Y80 Z251.25 F3000")
    host.reply("M400")
    assert host.reply("M114") == ["X:10.50 Y:80.00 Z:251.25 Count X:-4867 Y:-6667 Z:500",
                                  t.ok()]
    assert t.settled_x() - start == -4867 + 5333
    assert host.reply("G91") == [t.ok()]                          # relative from here
    host.reply("G1 X-0.5 Y10 Z-1.25")
    host.reply("G1 X-10")
    host.reply("M400")
    assert host.reply("M114") == ["X:0.00 Y:90.00 Z:250.00 Count X:-5333 Y:-6222 Z:0", t.ok()]
    assert t.settled_x() == start
    host.reply("G90")


def test_moves_past_the_soft_endstops_are_not_refused(target):
    t, host = target, target.host()
    host.reply("G92 X118")                              # X_MAX_POS is 120
    count0, start = _m114(host)[1]["X"], t.x_steps()
    assert host.reply("G1 X125 F3000") == [t.ok(planner=14)]   # never homed: nothing stops it
    host.reply("M400")
    position, counts = _m114(host)
    assert position["X"] == 125.0
    assert t.settled_x() - start == counts["X"] - count0
    assert abs(counts["X"] - count0 - 7 * SPU["shoulder"]) <= 1
    host.reply("G1 X118")
    host.reply("M400")


def test_m114_during_a_move_reports_the_planned_position(target):
    host = target.host()
    host.reply("G92 X0")
    count0 = _m114(host)[1]["X"]
    host.reply("G1 X20 F600")                           # 2 s
    position, counts = _m114(host)
    assert position["X"] == 20.0 and counts["X"] == count0 + round(20 * SPU["shoulder"])
    host.reply("G1 X0 F6000")
    host.reply("M400")


# ----------------------------------------------------------------------------- waits

def assert_busy(target: Target, lines: list[str], count: int, waited_s: float) -> None:
    """``count`` busy lines (every 2 s of the board's time), then the ok. The fake's
    blocks end once the arm's physics ran them, after their time on the wall clock:
    on a loaded machine its waits can outlast one more 2 s, never more than the wall
    time they took."""
    assert lines[-1] == target.ok() and set(lines[:-1]) <= {BUSY}, lines
    if target.kind == "real":
        assert len(lines) - 1 == count, lines
    else:
        assert count <= len(lines) - 1 <= max(count, waited_s // 2), (lines, waited_s)


def test_busy_every_2_s_during_a_long_m400(target):
    t, host = target, target.host()
    host.reply("G91")
    start = t.x_steps()
    host.reply("G1 X50 F600")                           # 5 s: busy at 2 and 4 s
    waited = time.monotonic()
    lines = host.reply("M400")
    assert_busy(t, lines, 2, time.monotonic() - waited)
    assert abs(t.settled_x() - start - 50 * SPU["shoulder"]) <= 1
    host.reply("G1 X-50 F6000")
    host.reply("M400")


def test_g4_waits_for_the_moves_then_dwells(target):
    t, host = target, target.host()
    host.reply("G91")
    start = t.x_steps()
    host.reply("G1 X30 F600")                           # 3 s
    waited = time.monotonic()
    lines = host.reply("G4 P100")                       # it waits for the move: busy at 2 s
    assert_busy(t, lines, 1, time.monotonic() - waited)
    assert abs(t.settled_x() - start - 30 * SPU["shoulder"]) <= 1
    waited = time.monotonic()
    lines = host.reply("G4 S3")                         # busy at 2 s of the 3
    assert_busy(t, lines, 1, time.monotonic() - waited)
    assert host.reply("G4 P0") == [t.ok()]
    host.reply("G1 X-30 F6000")
    host.reply("M400")


# ----------------------------------------------------------------------------- other commands

def test_m280_servo_replies(target):
    t, host = target, target.host()
    for command, angle in (("M280 P0 S90", 90), ("M280 P1 S300", 180),
                           ("M280 P1 S1000", 44),       # from 544 the S is in us
                           ("M280 P1 S-1", 44),         # detached: it stays
                           ("M280 P0 S45.7", 45), ("M280 P0 S0", 0)):
        assert host.reply(command) == [t.ok()]
        assert host.reply(f"M280 P{command[6]}") == [f"echo: Servo {command[6]}: {angle}",
                                                     t.ok()]
    assert host.reply("M280 P2 S10") == ["Error:Servo 2 out of range", t.ok()]
    assert host.reply("M280 S10") == [t.ok()]           # no P: nothing


def test_m203_reports_and_sets_the_feedrate_caps(target):
    t, host = target, target.host()
    assert host.reply("M203") == ["  M203 X180.00 Y180.00 Z120.00", t.ok()]
    assert host.reply("M203 Y50.5") == [t.ok()]
    assert host.reply("M203") == ["  M203 X180.00 Y50.50 Z120.00", t.ok()]
    host.reply("M203 Y180")


def test_unknown_commands_and_odd_bytes(target):
    t, host = target, target.host()
    for sent, echoed in (("G999", "G999"), ("hello world", "hello world"),
                         ("m114", "m114"),                       # upper case only
                         (b"M11\x084\n", "M14"),                 # backspace
                         (b"\x00abc\n", ""),                     # a NUL ends the text
                         (b"\xff\xfe\x00G1\n", "\xff\xfe")):     # bytes as sent
        assert host.reply(sent) == [f'echo:Unknown command: "{echoed}"', t.ok()]
    assert host.reply("T0") == [t.ok()]                 # no tools: accepted
    assert host.reply("M17") == [t.ok()]
    assert host.reply("M84 S0") == [t.ok()]


def test_empty_and_comment_lines_get_no_reply(target):
    t, host = target, target.host()
    host.send(b"\n\r\n; only a comment\n\x08\n")
    assert host.lines(timeout=QUIET_S) == []
    host.reply("G92 X3")
    assert host.reply("G92 X7 ; Y9 in a comment")[-1] == t.ok()
    assert host.reply(b"G92 Y4 \\; Z8\n")[-1] == t.ok()   # an escaped ';' is no comment
    position = _m114(host)[0]
    assert position["X"] == 7.0 and position["Y"] == 4.0 and position["Z"] == 8.0


def test_a_very_long_line_is_cut_at_95_characters(target):
    t, host = target, target.host()
    host.reply("G92 X1 Y2")
    host.reply("G92 X5" + " " * 90 + "Y7")              # Y7 lies past the cut
    assert _m114(host)[0]["X"] == 5.0 and _m114(host)[0]["Y"] == 2.0
    assert host.reply("A" * 500) == [f'echo:Unknown command: "{"A" * 95}"', t.ok()]
    host.reply("M110 N0")
    assert host.reply(numbered(1, "G92 X9" + " " * 95)) == [   # the checksum was cut off
        "Error:No Checksum with line number, Last Line: 0", "Resend: 1", "ok"]


# ----------------------------------------------------------------------------- stops

def test_m410_stops_a_move_where_it_is(target):
    t, host = target, target.host()
    host.reply("G92 X0")
    count0 = _m114(host)[1]["X"]
    start = t.x_steps()
    host.reply("G1 X100 F600")                          # 10 s
    t.wait_for_motion(start)
    assert host.reply("M410") == [t.ok()]
    done = t.settled_x() - start
    assert 0 < done < 100 * SPU["shoulder"] - 100
    position, counts = _m114(host)                       # where the steppers stopped
    assert counts["X"] - count0 == done
    assert position["X"] == pytest.approx(done / SPU["shoulder"], abs=0.02)
    host.reply("G91")
    host.reply("G1 X1")                                 # it goes on from there
    host.reply("M400")
    assert t.settled_x() - start == done + round(SPU["shoulder"])
    host.reply("G90")


def test_m112_during_a_move_kills_and_the_board_goes_silent(fresh):
    t, host = fresh, fresh.host()
    host.reply("G91")
    start = t.x_steps()
    moved_at = time.monotonic()
    host.reply("G1 X100 F600")                          # 10 s
    host.send("M400")
    t.wait_for_motion(start)
    before, sent_at = t.x_steps(), time.monotonic()
    t.killed = True
    host.send("M114\nM112\nM114")                       # behind M400, around the M112
    lines = [line for line in host.lines(lambda line: line == KILLED, TIMEOUT_S)
             if line != BUSY]
    assert lines == [SHUTDOWN, KILLED]
    host.send(numbered(1, "M114"))
    assert host.lines(timeout=QUIET_S) == []           # killed: nothing more, ever
    if t.kind == "real":                                 # the drivers go off, 0.85 s on
        t.board.wait_status(lambda s: s["X"]["en"] == 1, timeout=20.0)
    else:
        assert t.probe.halted
    # kill() lets the steppers run 0.6 s on (so that its message gets out), then stops.
    overrun = t.settled_x() - start - (before - start if t.kind == "real"
                                       else (sent_at - moved_at) * X_STEPS_PER_S)
    assert 0.5 * X_STEPS_PER_S <= overrun < 2.5 * X_STEPS_PER_S
    assert t.settled_x() - start < 100 * SPU["shoulder"] - 100
