"""The fake Marlin and open-dobot firmwares, driven through pyserial like real boards.

Every test runs the real :class:`~drivers.sim.arm.SimArm` (profile "ideal") behind a
pseudo-terminal. :class:`ArmProbe` passes each call through to it and keeps a record,
so tests can check the exact steps and durations firmware asked for.
"""

from __future__ import annotations

import math
import time
from contextlib import contextmanager

import pytest
import serial
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from drivers.sim import SimRig, load_rig
from drivers.sim.firmware import (
    BLOCK_BUFFER_SIZE,
    DOBOT_QUEUE_SIZE,
    FakeMarlin,
    FakeOpenDobot,
    OpenDobotCommand,
    crc16_ccitt,
)
from tests.drivers.arm_probe import ArmProbe

KILLED = "Error:Printer halted. kill() called!"
# A reply's wait: only a hang reaches it (the simulated arm's physics run on the wall
# clock, slowly on a loaded machine); tests of silence pass their own, short timeout.
REPLY_TIMEOUT_S = 30.0


@pytest.fixture
def vicra():
    return SimRig(load_rig("vicra"), seed=0, profile="ideal")


@pytest.fixture
def dobot():
    return SimRig(load_rig("dobot"), seed=0, profile="ideal")


def steps_per_logical_unit(arm, joint: str) -> float:
    """Motor steps per Marlin unit: per degree for a rotary joint, per mm for a linear one."""
    spec = arm.joint(joint)
    return spec.steps_per_unit * (math.pi / 180 if spec.unit == "rad" else 1e-3)


def start_logical(arm, joint: str) -> float:
    spec = arm.joint(joint)
    return math.degrees(spec.start) if spec.unit == "rad" else spec.start * 1000


def power_up_logical(arm, joint: str) -> float:
    """Where Marlin believes a joint is at power-up: its lower limit (``X_MIN_POS`` ...)."""
    low = arm.joint(joint).limits[0]
    return round(math.degrees(low) if arm.joint(joint).unit == "rad" else low * 1000, 9)


def count_at(arm, joint: str, logical: float) -> int:
    """M114's Count at a logical position, once the host declared the start pose (G92):
    the native position is the power-up one plus the way travelled from the start."""
    native = power_up_logical(arm, joint) + logical - start_logical(arm, joint)
    return round(native * steps_per_logical_unit(arm, joint))


# ----------------------------------------------------------------------------- Marlin host

def with_checksum(number: int, command: str) -> str:
    line = f"N{number} {command}"
    checksum = 0
    for char in line.encode():
        checksum ^= char
    return f"{line}*{checksum}"


class MarlinHost:
    """A minimal G-code host over pyserial."""

    def __init__(self, port: str, timeout: float = REPLY_TIMEOUT_S):
        self.serial = serial.Serial(port, 115200, timeout=timeout)

    def close(self) -> None:
        self.serial.close()

    def line(self, timeout: float | None = None) -> str:
        if timeout is not None:
            self.serial.timeout = timeout
        raw = self.serial.readline()
        self.serial.timeout = REPLY_TIMEOUT_S
        if not raw.endswith(b"\n"):
            raise TimeoutError(f"no complete line, got {raw!r}")
        return raw.decode("latin-1").rstrip("\n")

    def banner(self) -> list[str]:
        lines = [self.line()]
        while not lines[-1].startswith("echo:  M206"):      # Marlin 2.1's last banner line
            lines.append(self.line())
        return lines

    def send(self, text: str | bytes) -> None:
        self.serial.write(text if isinstance(text, bytes) else text.encode() + b"\n")

    def reply(self, timeout: float | None = None) -> list[str]:
        """Lines up to the next ``ok``, without it."""
        lines = []
        while (line := self.line(timeout)) != "ok":
            lines.append(line)
        return lines

    def command(self, text: str) -> list[str]:
        self.send(text)
        return self.reply()

    def m114(self) -> tuple[dict[str, float], dict[str, int]]:
        (report,) = self.command("M114")
        position_text, count_text = report.split(" Count ")
        position = {k: float(v) for k, v in (w.split(":") for w in position_text.split())}
        counts = {k: int(v) for k, v in (w.split(":") for w in count_text.split())}
        return position, counts


def declare_start(host: MarlinHost, arm) -> None:
    """``G92`` to the joints' start, as every host does: the board's belief is then the
    arm's pose (the fake powers up believing the minimum corner, as Marlin does)."""
    words = " ".join(f"{a}{start_logical(arm, j):g}" for a, j in zip("XYZ", arm.joints,
                                                                        strict=False))
    (report,) = host.command(f"G92 {words}")
    assert report.startswith("X:") and " Count " in report


@contextmanager
def marlin(arm, declare: bool = True, **options):
    options.setdefault("time_scale", 0.0)
    options.setdefault("boot_delay_s", 0.05)
    # No keepalive unless a test asks for it: on a loaded machine a command could run
    # past the interval and a busy line would join its reply.
    options.setdefault("keepalive_s", 0.0)
    with FakeMarlin(arm, **options) as fw:
        host = MarlinHost(fw.port)
        try:
            banner = host.banner()
            if declare:
                declare_start(host, arm)
            yield fw, host, banner
        finally:
            host.close()


# ----------------------------------------------------------------------------- Marlin tests

def test_banner_firmware_info_and_feedrates(vicra):
    arm = vicra.arm
    with marlin(arm) as (fw, host, banner):
        assert banner[:3] == ["start", "PowerUp", "Marlin 2.1.2.1"]     # as Marlin 2.1.2.1
        assert all(line.startswith("echo:") for line in banner[3:])
        info = host.command("M115")
        assert info[0].startswith("FIRMWARE_NAME:Marlin ")
        assert "MACHINE_TYPE:3D Printer" in info[0] and "Cap:EMERGENCY_PARSER:1" in info
        caps = [f"{a}{3 * math.degrees(arm.joint(j).max_speed):.2f}"
                for a, j in zip("XY", ("shoulder", "elbow"), strict=True)]
        caps.append(f"Z{3 * arm.joint('z').max_speed * 1000:.2f}")
        assert host.command("M203") == ["  M203 " + " ".join(caps)]    # no heading, no echo
        assert "echo:" + host.command("M203")[0] in banner
        assert fw.boots == 1


def test_m114_reports_the_power_up_belief_in_degrees_and_mm(vicra):
    # As Marlin: at power-up it believes it is at the minimum corner, wherever the arm is.
    arm = vicra.arm
    with marlin(arm, declare=False) as (_, host, _banner):
        position, counts = host.m114()
    for axis, joint in zip("XYZ", arm.joints, strict=True):
        low = power_up_logical(arm, joint)
        assert position[axis] == pytest.approx(low, abs=0.005)
        assert counts[axis] == round(low * steps_per_logical_unit(arm, joint))
    assert set(position) == {"X", "Y", "Z"}                         # EXTRUDERS 0: no E


def test_g1_turns_each_joint_by_the_rounded_step_target(vicra):
    probe = ArmProbe(vicra.arm)
    spl = {j: steps_per_logical_unit(probe, j) for j in probe.joints}
    start = {j: start_logical(probe, j) for j in probe.joints}
    with marlin(probe) as (_, host, _banner):
        assert host.command("G1 X10 Y-20 Z200 F1200") == []
        assert host.command("M400") == []
        position, counts = host.m114()
    target = {"shoulder": 10.0, "elbow": -20.0, "z": 200.0}
    expected = {j: count_at(probe, j, target[j]) - count_at(probe, j, start[j])
                for j in probe.joints}
    ((steps, duration),) = probe.moves()
    assert steps == expected
    length = math.sqrt(sum((expected[j] / spl[j]) ** 2 for j in probe.joints))
    assert duration == pytest.approx(length / 20.0, rel=1e-12)   # F1200 = 20 units/s
    assert counts == {a: count_at(probe, j, target[j]) for a, j in zip("XYZ", probe.joints,
                                                                        strict=True)}
    assert position["X"] == 10.0 and position["Y"] == -20.0 and position["Z"] == 200.0
    truth = vicra.joint_positions()
    assert math.degrees(truth["shoulder"]) == pytest.approx(10.0, abs=0.05)
    assert math.degrees(truth["elbow"]) == pytest.approx(-20.0, abs=0.05)
    assert truth["z"] * 1000 == pytest.approx(200.0, abs=0.05)


def test_small_relative_moves_do_not_drift(vicra):
    probe = ArmProbe(vicra.arm)
    spl = steps_per_logical_unit(probe, "shoulder")
    with marlin(probe) as (_, host, _banner):
        host.command("G91")
        for _ in range(100):
            host.send("G1 X0.01 F600")
        for _ in range(100):
            assert host.reply() == []
        host.command("M400")
        position, counts = host.m114()
    assert position["X"] == pytest.approx(1.0, abs=0.005)
    moved = count_at(probe, "shoulder", 1.0) - count_at(probe, "shoulder", 0.0)
    assert moved == round(1.0 * spl)                    # 44, not 100 x round(0.44) = 0
    assert counts["X"] == count_at(probe, "shoulder", 1.0)
    assert sum(steps["shoulder"] for steps, _ in probe.moves()) == moved


def test_no_axis_goes_faster_than_its_max_feedrate(vicra):
    probe = ArmProbe(vicra.arm)
    cap_x = 3 * math.degrees(probe.joint("shoulder").max_speed)
    spl = steps_per_logical_unit(probe, "shoulder")
    with marlin(probe) as (_, host, _banner):
        host.command("G1 X100 F100000")
        host.command("M203 X50")
        host.command("G1 X0")
        host.command("M400")
    (out, first), (back, second) = probe.moves()
    assert out["shoulder"] == round(100 * spl) == -back["shoulder"]
    assert first == pytest.approx(out["shoulder"] / spl / cap_x, rel=1e-12)
    assert second == pytest.approx(out["shoulder"] / spl / 50, rel=1e-12)


def test_relative_mode_and_g92_rezero(vicra):
    arm = vicra.arm
    with marlin(arm) as (_, host, _banner):
        host.command("G91")
        host.command("G1 X5 F3000")
        host.command("G1 X5")
        host.command("G90")
        host.command("M400")
        position, counts = host.m114()
        assert position["X"] == 10.0 and counts["X"] == count_at(arm, "shoulder", 10)
        before = vicra.joint_positions()
        (report,) = host.command("G92 X0 Z100")             # Marlin 2.1 reports after G92
        assert report.startswith("X:0.00 Y:90.00 Z:100.00 Count ")
        position, counts = host.m114()
        assert vicra.joint_positions() == before                 # no motion
        # G92 is a workspace offset, as in Marlin: Count (machine steps) stays.
        assert position["X"] == 0.0 and counts["X"] == count_at(arm, "shoulder", 10)
        assert position["Z"] == 100.0 and counts["Z"] == count_at(arm, "z", 250)
        host.command("G1 X1")
        host.command("M400")
        assert host.m114()[1]["X"] == count_at(arm, "shoulder", 11)


def test_moves_beyond_the_soft_limits_are_taken(vicra):
    # As Marlin on an arm that never homed: its software endstops stop nothing, so the
    # host's own check is the only guard. (Marlin measured: after G92 X0, G1 X300 ran.)
    probe = ArmProbe(vicra.arm)
    hi = math.degrees(probe.joint("shoulder").limits[1])
    with marlin(probe) as (_, host, _banner):
        assert host.command(f"G1 X{hi + 1:.0f}") == []
        host.command("M400")
        assert host.m114()[0]["X"] == pytest.approx(hi + 1, abs=0.005)
    assert len(probe.moves()) == 1


def test_line_numbers_checksums_and_resend(vicra):
    with marlin(vicra.arm) as (_, host, _banner):
        assert host.command("M110 N0") == []
        assert host.command(with_checksum(1, "G1 X1")) == []
        good = with_checksum(2, "G1 X2")
        bad = good[:-1] + str((int(good[-1]) + 1) % 10)
        assert host.command(bad) == ["Error:checksum mismatch, Last Line: 1", "Resend: 2"]
        assert host.command(with_checksum(3, "G1 X3")) == [
            "Error:Line Number is not Last Line Number+1, Last Line: 1", "Resend: 2"]
        assert host.command("N2 G1 X2") == [
            "Error:No Checksum with line number, Last Line: 1", "Resend: 2"]
        assert host.command("G1 X0.5*57") == []      # unnumbered: the checksum is dropped
        host.send(with_checksum(1, "G1 X9"))         # line 1 again: dropped without a word
        with pytest.raises(TimeoutError):
            host.line(timeout=0.5)
        assert host.command(good) == []
        assert host.command(with_checksum(3, "G1 X3") + " ; a comment after the checksum") == []
        assert host.command("M110 N100") == []
        assert host.command(with_checksum(101, "G1 X4")) == []
        assert host.command(with_checksum(7, "M110 N7")) == []  # M110 needs no sequence
        assert host.command(with_checksum(8, "M400")) == []
        assert host.m114()[0]["X"] == 4.0                         # X9 never ran
        assert host.command("M999") == ["Resend: 9"]            # and a bare ok, then
        assert host.reply() == []                                 # M999's own ok


def test_unknown_commands_comments_and_broken_input(vicra):
    with marlin(vicra.arm) as (_, host, _banner):
        assert host.command("G999") == ['echo:Unknown command: "G999"']
        assert host.command("hello world") == ['echo:Unknown command: "hello world"']
        assert host.command("G1 X2 ; to X2, with a G1 X50 in the comment") == []
        host.send("A" * 500)
        assert host.reply() == [f'echo:Unknown command: "{"A" * 95}"']
        host.send(b"\xff\xfe\x00G1\xc3\x28\n")                 # echoed as sent, up to the NUL
        assert host.reply() == ['echo:Unknown command: "\xff\xfe"']
        assert host.command("g1 x50") == ['echo:Unknown command: "g1 x50"']   # upper case only
        host.send(b";only a comment\n\n\r\n")
        assert host.command("M400") == []
        assert host.m114()[0]["X"] == 2.0


def test_full_planner_withholds_ok_until_a_block_finishes(vicra):
    capacity = BLOCK_BUFFER_SIZE - 1
    block_s = 2.0                                                 # G1 X2 F60
    probe = ArmProbe(vicra.arm)
    with marlin(probe, time_scale=1.0) as (_, host, _banner):
        host.command("G91")
        t0 = time.monotonic()
        for _ in range(capacity):
            assert host.command("G1 X2 F60") == []
        assert time.monotonic() - t0 < block_s                    # not one block waited for
        host.send("G1 X2 F60")
        assert host.reply() == []
        # Its ok came once the first block was done (the board paces blocks on the wall
        # clock, so not before block_s), and before a second one could be.
        assert block_s <= time.monotonic() - t0 < 2 * block_s
        assert len(probe.moves()) == 1


def test_m400_is_a_barrier_for_the_step_counts(vicra):
    arm = vicra.arm
    with marlin(arm, time_scale=1.0) as (_, host, _banner):
        t0 = time.monotonic()
        host.command("G1 X10 F600")                             # 1 s, paced on the wall clock
        position, counts = host.m114()                           # a reply: far less than 1 s
        assert position["X"] == 10.0                             # planned at once
        assert counts["X"] == count_at(arm, "shoulder", 10)      # Marlin 2.1: planner steps
        assert vicra.joint_positions()["shoulder"] == 0.0        # not done yet
        assert host.command("M400") == []
        assert time.monotonic() - t0 >= 1.0                      # M400 waited for the move
        assert host.m114()[1]["X"] == count_at(arm, "shoulder", 10)
        assert math.degrees(vicra.joint_positions()["shoulder"]) == pytest.approx(10, abs=0.05)


def test_keepalive_while_waiting(vicra):
    probe = ArmProbe(vicra.arm)
    with marlin(probe, time_scale=1.0, keepalive_s=2.0) as (_, host, _banner):
        assert host.command("M113") == ["echo:M113 S2"]
        assert host.command("M113 S1") == []
        t0 = time.monotonic()
        busy = host.command("G4 S2")
        elapsed = time.monotonic() - t0
        # One busy line per second while the dwell lasts: the first at 1 s, well inside
        # it; the k-th cannot come before k s, however late the board runs.
        assert busy and set(busy) == {"echo:busy: processing"}
        assert len(busy) <= elapsed
        assert 2.0 <= elapsed < 3 * 2.0
        assert host.command("G4 P200") == []                     # shorter than a second
    assert probe.moves() == [({"shoulder": 0, "elbow": 0, "z": 0}, 2.0),
                             ({"shoulder": 0, "elbow": 0, "z": 0}, 0.2)]


def test_m280_drives_tool_and_gripper_servos(vicra):
    probe = ArmProbe(vicra.arm)
    width = probe.rig.gripper_max_width
    with marlin(probe) as (_, host, _banner):
        assert host.command("M280 P1") == ["echo: Servo 1: 93"]        # the 1500 us default
        for command in ("M280 P0 S90", "M280 P1 S0", "M280 P1 S90", "M280 P1 S300",
                        "M280 P0 S-20", "M280 P0 S2400"):      # S-20 detaches; 2400 us
            assert host.command(command) == []
        assert host.command("M280 P1") == ["echo: Servo 1: 180"]
        assert host.command("M280 P0") == ["echo: Servo 0: 180"]
        assert host.command("M280 P2 S10") == ["Error:Servo 2 out of range"]
        assert host.command("M280 S10") == []
    assert probe.calls == [("set_tool", math.pi / 2), ("set_gripper", 0.0),
                           ("set_gripper", width / 2), ("set_gripper", width),
                           ("set_tool", probe.rig.tool_limits[1])]


def test_motor_enable_and_disable_are_accepted(vicra):
    probe = ArmProbe(vicra.arm)
    with marlin(probe) as (_, host, _banner):
        for command in ("M17", "M18", "M84", "M84 S0", "M84 X"):
            assert host.command(command) == []
    assert probe.calls == []


def test_m112_acts_at_once_even_behind_a_full_planner(vicra):
    probe = ArmProbe(vicra.arm)
    block_s = 4.0                                                # G1 X4 F60
    total = round(4 * steps_per_logical_unit(probe, "shoulder"))
    with marlin(probe, time_scale=1.0) as (_, host, _banner):
        host.command("G91")
        t0 = time.monotonic()
        for _ in range(BLOCK_BUFFER_SIZE - 1):
            host.command("G1 X4 F60")
        host.send("G1 X4 F60")                                   # waits for room: no ok
        time.sleep(0.2)
        host.send("M112")
        assert host.line() == "echo:M112 Shutdown"
        assert host.line() == KILLED
        assert time.monotonic() - t0 < block_s    # at once: a queued M112 would wait
        host.send("M114")
        host.send("G1 X5")
        with pytest.raises(TimeoutError):
            host.line(timeout=1.2)                  # a killed Marlin says nothing, ever
    # As Marlin's kill(): the steppers ran on for 0.6 s after the message, then stopped
    # for good, inside the first block (the arm got what of it ran).
    ((steps, duration),) = probe.moves()
    assert 0.2 + 0.6 <= duration < block_s
    # Within a step of the share of the block that ran: the cut lands between two steps.
    assert abs(steps["shoulder"] - total * duration / block_s) <= 1
    assert steps["elbow"] == steps["z"] == 0
    assert ("halt",) in probe.calls and probe.halted


def test_an_arm_halted_elsewhere_kills_the_board(vicra):
    with marlin(vicra.arm) as (_, host, _banner):
        vicra.arm.halt()
        host.send("G1 X5")                       # queued (its ok may come first), then refused
        lines = [host.line()]
        while lines[-1] != KILLED:
            lines.append(host.line())
        assert lines in (["ok", KILLED], [KILLED])
        host.send("M114")
        with pytest.raises(TimeoutError):
            host.line(timeout=1.0)                  # killed: silent


def test_reconnect_reboots_and_without_auto_reset_keeps_state(vicra):
    arm = vicra.arm
    with FakeMarlin(arm, time_scale=0, boot_delay_s=0.05) as fw:
        host = MarlinHost(fw.port)
        host.banner()
        host.command("M110 N0")
        host.command(with_checksum(1, "G92 X7"))
        host.close()
        host = MarlinHost(fw.port)
        assert host.banner()[0] == "start"
        assert host.command(with_checksum(1, "M400")) == []      # line numbers start again
        assert host.m114()[0]["X"] == power_up_logical(arm, "shoulder")   # G92 forgotten
        host.close()
        assert fw.boots == 2
    with FakeMarlin(arm, time_scale=0, boot_delay_s=0.05, reset_on_connect=False) as fw:
        host = MarlinHost(fw.port)
        host.banner()
        host.command("G92 X7")
        host.close()
        host = MarlinHost(fw.port)
        assert host.m114()[0]["X"] == 7.0                        # no banner, same belief
        host.close()
        assert fw.boots == 1


def cut(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    return [data[a:b] for a, b in zip(points, points[1:], strict=False)]


@pytest.fixture(scope="module")
def marlin_host():
    """One board for every example of the property test (time_scale 0)."""
    sim = SimRig(load_rig("vicra"), seed=0, profile="ideal")
    with marlin(sim.arm) as (_, host, _banner):
        yield host


# Derandomized: the examples share one board, whose state each leaves behind, so a
# failure could not be replayed on its own; every run tries the same 200.
@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(noise=st.binary(max_size=400), cuts=st.lists(st.integers(0, 400), max_size=8),
       token=st.integers(0, 10**6))
def test_marlin_survives_garbage_and_split_writes(marlin_host, noise, cuts, token):
    assume(b"m112" not in noise.lower())
    host = marlin_host
    for piece in cut(noise, cuts):
        host.send(piece)
    for piece in cut(f"\nM114\nSYNC{token}\n".encode(), cuts):
        host.send(piece)
    lines = []
    while lines[-2:] != [f'echo:Unknown command: "SYNC{token}"', "ok"]:
        lines.append(host.line())
    assert lines[-4].startswith("X:") and " Count X:" in lines[-4]
    assert lines[-3] == "ok"


# ----------------------------------------------------------------------------- open-dobot host

STOP_SEQUENCE = 0x0242F000            # the open-dobot driver's FPGA "no steps" value


def reverse_bytes32(value: int) -> int:
    return int.from_bytes(value.to_bytes(4, "big"), "little")


def period_bytes(steps: int) -> bytes:
    """A joint's 4 bytes as the open-dobot driver sends them (stepsToCmdVal, FPGA)."""
    value = STOP_SEQUENCE if steps == 0 else reverse_bytes32(500000 // steps)
    return value.to_bytes(4, "big")


def frame(command: int, payload: bytes = b"") -> bytes:
    body = bytes([command]) + payload
    return body + crc16_ccitt(body).to_bytes(2, "big")


def steps_frame(base: int, rear: int, fore: int, gripper: int = 480, tool: int = 0,
                control: int | None = None) -> bytes:
    """CMD_STEPS as the driver's Steps(): directions from the counter signs by default."""
    if control is None:
        control = (base > 0) | ((rear > 0) << 1) | ((fore < 0) << 2)
    payload = (period_bytes(abs(base)) + period_bytes(abs(rear)) + period_bytes(abs(fore))
               + bytes([control]) + gripper.to_bytes(2, "little") + tool.to_bytes(2, "little"))
    return frame(OpenDobotCommand.STEPS, payload)


class DobotHost:
    """A minimal open-dobot host: one request, one CRC-checked reply."""

    def __init__(self, port: str):
        self.serial = serial.Serial(port, 115200, timeout=1.0)

    def close(self) -> None:
        self.serial.close()

    def request(self, data: bytes, reply_size: int) -> bytes:
        """Send a frame; return the reply payload after checking its chained CRC."""
        self.serial.write(data)
        reply = self.serial.read(reply_size + 2)
        assert len(reply) == reply_size + 2, f"short reply {reply!r}"
        payload = reply[:-2]
        assert crc16_ccitt(payload, crc16_ccitt(data[:-2])) == int.from_bytes(reply[-2:], "big")
        return payload

    def silence(self, data: bytes, wait_s: float = 0.2) -> bytes:
        """Send bytes and return whatever comes back within ``wait_s``."""
        self.serial.write(data)
        self.serial.timeout = wait_s
        reply = self.serial.read(64)
        self.serial.timeout = 1.0
        return reply

    def counters(self) -> tuple[int, int, int]:
        payload = self.request(frame(OpenDobotCommand.GET_COUNTERS), 12)
        return tuple(int.from_bytes(payload[i:i + 4], "big", signed=True) for i in (0, 4, 8))

    def wait_counters(self, expected, timeout: float = 3.0) -> tuple[int, int, int]:
        deadline = time.monotonic() + timeout
        while (got := self.counters()) != expected and time.monotonic() < deadline:
            time.sleep(0.01)
        return got


@contextmanager
def open_dobot(arm, **options):
    options.setdefault("time_scale", 0.0)
    options.setdefault("boot_delay_s", 0.05)
    with FakeOpenDobot(arm, **options) as fw:
        host = DobotHost(fw.port)
        try:
            yield fw, host
        finally:
            host.close()


def start_counters(arm) -> tuple[int, int, int]:
    """The counters at power-up: 0, as 1.2.2's ``motorPosition*`` (the pose is the host's)."""
    return (0, 0, 0)


# ----------------------------------------------------------------------------- open-dobot tests

def test_crc16_ccitt_check_value():
    assert crc16_ccitt(b"123456789") == 0x29B1               # CRC-16/CCITT-FALSE
    assert crc16_ccitt(b"") == 0xFFFF
    assert crc16_ccitt(b"6789", crc16_ccitt(b"12345")) == 0x29B1


def test_ready_board_version_and_accelerometers(dobot):
    with open_dobot(dobot.arm) as (fw, host):
        assert host.request(frame(OpenDobotCommand.READY), 1) == b"\x40"
        assert host.request(frame(OpenDobotCommand.BOARD_VERSION), 1) == b"\x00"   # FPGA
        assert host.request(frame(OpenDobotCommand.GET_ACCELS), 12) == bytes(12)
        assert host.request(frame(OpenDobotCommand.SWITCH_TO_ACCEL_REPORT_MODE), 12) == bytes(12)
        assert fw.boots == 1


def test_steps_slice_moves_the_joints_and_counters(dobot):
    probe = ArmProbe(dobot.arm)
    start = start_counters(probe)
    with open_dobot(probe) as (_, host):
        assert host.counters() == start
        assert host.request(steps_frame(10, -5, -7, gripper=208, tool=512), 1) == b"\x01"
        # Each joint keeps its direction, as the driver sends a move: 1.2.2 counts the
        # last slice of a batch with the directions of the slice before it (a direction
        # change is tested in test_dobot_real's parity suite).
        assert host.request(steps_frame(1200, 0, -1, gripper=208, tool=512), 1) == b"\x01"
        # The period is 500000 // 1200 = 416, and 500000 // 416 = 1201 steps (1201.9): the
        # open-dobot driver's actualSteps.
        expected = (start[0] + 10 + 1201, start[1] - 5, start[2] - 7 - 1)
        assert host.wait_counters(expected) == expected
    assert probe.calls[:4] == [
        ("set_gripper", 0.0), ("set_tool", math.pi / 2),
        ("move_steps", {"base": 10, "rear_arm": -5, "forearm": -7}, 0.020),
        ("move_steps", {"base": 1201, "rear_arm": 0, "forearm": -1}, 0.020)]
    # Then the idle frames: the last slice's servo values with their bytes swapped
    # (writeSpiRest): gripper 208 = 0x00D0 as 0xD000, clamped open; tool 512 as 2.
    assert probe.calls[4:] == [("set_gripper", 0.06),
                               ("set_tool", pytest.approx(math.pi * 2 / 1024))]


def test_bad_crc_is_dropped_without_reply(dobot):
    probe = ArmProbe(dobot.arm)
    with open_dobot(probe) as (_, host):
        good = steps_frame(10, 0, 0)
        bad = good[:-1] + bytes([good[-1] ^ 0x01])
        assert host.silence(bad) == b""
        assert host.silence(frame(OpenDobotCommand.READY)[:-1] + b"\x00") == b""
        assert host.request(frame(OpenDobotCommand.READY), 1) == b"\x40"
        assert host.counters() == start_counters(probe)
    assert probe.moves() == []


def test_full_queue_refuses_steps_until_emergency_stop(dobot):
    # 10 s per slice: ~200 round trips fill the queue long before the running slice
    # ends and frees a slot, even on a loaded machine.
    with open_dobot(dobot.arm, time_scale=500.0) as (fw, host):
        t0 = time.monotonic()
        assert host.request(steps_frame(1, 0, 0), 1) == b"\x01"   # starts running
        deadline = t0 + 10.0
        while fw._board._queue and time.monotonic() < deadline:   # the board took it
            time.sleep(0.01)
        assert not fw._board._queue
        for _ in range(DOBOT_QUEUE_SIZE - 1):
            assert host.request(steps_frame(1, 0, 0), 1) == b"\x01"
        assert host.request(steps_frame(1, 0, 0), 1) == b"\x00"
        assert host.request(frame(OpenDobotCommand.LASER_ON, b"\x01"), 1) == b"\x00"
        # The premise: all of it within the first slice (10 s); typically well under 1 s.
        assert time.monotonic() - t0 < 5.0
        stop = frame(OpenDobotCommand.EMERGENCY_STOP)
        assert host.silence(stop, wait_s=0.3) == stop[-2:]       # the request's CRC echoed
        assert host.request(steps_frame(1, 0, 0), 1) == b"\x01"


def test_emergency_stop_clears_the_queue_and_motion_stops(dobot):
    arm = dobot.arm
    start = start_counters(arm)
    with open_dobot(arm, time_scale=1.0) as (_, host):
        # The direction first: 1.2.2 counts a slice with the byte of the one before it
        # when the host is late with the next (see test_dobot_real's parity suite).
        assert host.request(steps_frame(0, 0, 0, control=0b001), 1) == b"\x01"
        for _ in range(50):
            assert host.request(steps_frame(10, 0, 0), 1) == b"\x01"   # 1 s of slices
        time.sleep(0.25)
        stop = frame(OpenDobotCommand.EMERGENCY_STOP)
        assert host.silence(stop, wait_s=0.1) == stop[-2:]
        stopped, before = host.counters(), None
        while stopped != before:                  # the slices sent are reported 2 frames on
            time.sleep(0.2)
            before, stopped = stopped, host.counters()
    done = stopped[0] - start[0]
    assert done % 10 == 0 and 0 < done < 500
    assert stopped[1:] == start[1:]
    spec = arm.joint("base")
    assert dobot.joint_positions()["base"] == pytest.approx(
        spec.start + done / spec.steps_per_unit, abs=2 / spec.steps_per_unit)


def test_set_and_get_counters_are_signed_32_bit(dobot):
    with open_dobot(dobot.arm) as (_, host):
        values = (-5, 123456, -(2**31))
        request = frame(OpenDobotCommand.SET_COUNTERS,
                        b"".join(v.to_bytes(4, "big", signed=True) for v in values))
        assert host.silence(request) == request[-2:]
        assert host.counters() == values
        host.request(steps_frame(-4, 0, 0), 1)
        assert host.wait_counters((-9, 123456, -(2**31))) == (-9, 123456, -(2**31))


def test_laser_pump_and_valve_switch_through_the_queue(dobot):
    with open_dobot(dobot.arm) as (fw, host):
        for command in (OpenDobotCommand.LASER_ON, OpenDobotCommand.PUMP_ON,
                        OpenDobotCommand.VALVE_ON):
            assert host.request(frame(command, b"\x01"), 1) == b"\x01"
        deadline = time.monotonic() + 2
        while not (fw.laser_on and fw.pump_on and fw.valve_on) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert fw.laser_on and fw.pump_on and fw.valve_on
        assert host.request(frame(OpenDobotCommand.PUMP_ON, b"\x00"), 1) == b"\x01"
        deadline = time.monotonic() + 2
        while fw.pump_on and time.monotonic() < deadline:
            time.sleep(0.01)
        assert fw.laser_on and not fw.pump_on and fw.valve_on


def test_exec_queue_and_calibrate_joint(dobot):
    with open_dobot(dobot.arm) as (_, host):
        assert host.silence(bytes([OpenDobotCommand.EXEC_QUEUE, 0, 0])) == b""
        calibrate = frame(OpenDobotCommand.CALIBRATE_JOINT, bytes(9) + bytes([0x05]))
        assert host.silence(calibrate) == calibrate[-2:]
        illegal = frame(OpenDobotCommand.CALIBRATE_JOINT, bytes(9) + bytes([0x03]))
        assert host.silence(illegal) == b""
        assert host.request(frame(OpenDobotCommand.READY), 1) == b"\x40"


def resync(host: DobotHost) -> None:
    """What a host does after line noise: 20 x 0xFF, then drop whatever came back."""
    host.serial.write(b"\xff" * 20)
    host.serial.timeout = 0.05
    while host.serial.read(256):
        pass
    host.serial.timeout = 1.0


def test_dobot_resynchronises_after_a_partial_frame(dobot):
    with open_dobot(dobot.arm) as (_, host):
        assert host.silence(steps_frame(5, 0, 0)[:9]) == b""
        assert host.silence(frame(OpenDobotCommand.READY)) == b""   # swallowed by the partial
        resync(host)
        assert host.request(frame(OpenDobotCommand.READY), 1) == b"\x40"
        assert host.counters() == start_counters(dobot.arm)


@pytest.fixture(scope="module")
def dobot_host():
    """One board for every example of the property test (time_scale 0)."""
    sim = SimRig(load_rig("dobot"), seed=0, profile="ideal")
    with open_dobot(sim.arm) as (_, host):
        yield host


@settings(max_examples=50, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(noise=st.binary(max_size=300), cuts=st.lists(st.integers(0, 300), max_size=8))
def test_dobot_survives_garbage_and_split_writes(dobot_host, noise, cuts):
    host = dobot_host
    for piece in cut(noise, cuts):
        host.serial.write(piece)
    resync(host)
    ready = frame(OpenDobotCommand.READY)
    for piece in cut(ready, cuts):
        host.serial.write(piece)
    expected_crc = crc16_ccitt(b"\x40", crc16_ccitt(ready[:1]))
    assert host.serial.read(3) == b"\x40" + expected_crc.to_bytes(2, "big")
