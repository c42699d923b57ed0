"""VICRA on an Arduino Mega 2560 with RAMPS 1.4, running Marlin 2.x in joint space.

:class:`MarlinRobot` is the :class:`~drivers.robots.base.Robot` over G-code on a serial
port (pyserial). It opens the port and waits out the board's reset (an Arduino
reboots when the port opens), drops the banner, resets the line numbers with
``M110``, checks ``M115`` for Marlin, sends ``M84 S0`` so the motors keep
holding, declares the connection pose with ``G92`` and switches to relative
moves with ``G91``. It then reads ``M114``'s ``Count`` as the starting point of
the step check.

How it speaks to the board (numbered lines, their ``ok``, resends, faults, the stop)
is told in :mod:`drivers.robots.marlin_link`; the Marlin configuration it expects,
in :mod:`drivers.robots.marlin_protocol`.

Moves: ``move_joints`` checks every target against the rig's soft limits
before sending anything, then sends one ``G1`` (relative, ``G91``) with ``F``
chosen so the slowest joint takes ``|delta| / (speed x max_speed)`` and no
joint goes faster than ``speed x max_speed``, then ``M400`` as the barrier: it
returns once the move is done. ``set_gripper`` and ``rotate_tool`` send
``M280`` and wait ``servo_wait_s`` for the servo to travel (Marlin acts on
``M280`` at once and does not report when the servo is there).

The step check: after each move's ``M400`` the driver sends ``M114`` and requires
``Count`` (machine steps) to equal ``round(native x steps per unit)``, Marlin's
own rounding of its native position (``G92`` shifts only the logical one). The
driver does not know that native position exactly: Marlin powers up believing it
stands at the minimum corner (``X_MIN_POS`` ..., not a whole step), and a board that
was already running stands wherever its last host left it. So the driver keeps,
per joint, the range of native positions that agree with every count seen: one step
wide at connection (``Count`` +-0.5 step), narrowed by each move's count, and moved
by each move's commanded change. A count outside what that range allows (a move
lost or cut short) is a :class:`~drivers.robots.serial_link.StepCountError`; a move
is believed only once its count checks out. The range is widened by 1e-3 step for
the board's 32-bit floats.

Power the arm up in its start pose (the rig's ``start``: VICRA shoulder 0 deg,
elbow 90 deg, z 250 mm) or pass ``position=`` for where it is. The driver
declares that pose with ``G92`` on connection; vision re-zeroes it later with
:meth:`MarlinRobot.set_position`.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING

from drivers.robots.marlin_link import READ_POLL_S, WRITE_TIMEOUT_S, MarlinLink
from drivers.robots.marlin_protocol import (
    AXIS_LETTERS,
    M114_RE,
    SERVO_GRIPPER,
    SERVO_MAX_DEG,
    SERVO_TOOL,
    ReplyKind,
    classify_reply,
    format_number,
)
from drivers.robots.serial_link import (
    FirmwareError,
    RobotLimitError,
    RobotProtocolError,
    StepCountError,
    UnexplainedReplyError,
    check_durations,
    outside,
)

if TYPE_CHECKING:
    from drivers.rigs import RigSpec

__all__ = ["DEFAULT_BAUDRATE", "MarlinRobot"]

DEFAULT_BAUDRATE = 250000       # Configuration.h's BAUDRATE (drivers.robots.marlin_protocol)
FLOAT_SLACK_STEPS = 1e-3        # steps: what the board's 32-bit float sums may differ by


class MarlinRobot(MarlinLink):
    """The VICRA arm on a RAMPS 1.4 running Marlin in joint space (see the module docstring).

    Parameters
    ----------
    rig : RigSpec
        Up to three stepper joints, X, Y, Z in ``rig.joints`` order (VICRA: shoulder,
        elbow, z), plus the tool and gripper servos.
    port : str
        Serial port, e.g. ``/dev/ttyACM0``.
    baudrate : int
        The firmware's ``BAUDRATE``.
    timeout_s : float
        How long any reply may take beyond the work its command waits for (s).
    boot_timeout_s : float
        How long to wait for the ``start`` banner after opening the port (s); a board
        without auto-reset prints none and the driver goes on after this long.
    banner_quiet_s : float
        Silence that ends the banner (s).
    servo_wait_s : float
        Time a servo takes to travel after ``M280`` (s).
    max_resends : int
        How often one line may be sent again before it is a fault.
    position : mapping of str to float, optional
        Joint positions at connection (rad or m), declared with ``G92``; default the
        rig's ``start``.

    Raises
    ------
    RobotLinkError
        When the port cannot be opened.
    RobotError
        When the board does not answer as Marlin (timeout, protocol, firmware errors).

    Examples
    --------
    >>> with MarlinRobot(load_rig("vicra"), "/dev/ttyACM0") as robot:   # doctest: +SKIP
    ...     robot.move_joints({"shoulder": math.radians(10)}, speed=0.5)
    """

    def __init__(self, rig: RigSpec, port: str, baudrate: int = DEFAULT_BAUDRATE,
                 timeout_s: float = 5.0, *, boot_timeout_s: float = 5.0,
                 banner_quiet_s: float = 0.3, servo_wait_s: float = 0.5, max_resends: int = 5,
                 position: Mapping[str, float] | None = None):
        if not 1 <= len(rig.joints) <= len(AXIS_LETTERS):
            raise ValueError(f"Marlin drives 1 to 3 joints (X, Y, Z), rig {rig.name} has "
                             f"{len(rig.joints)}")
        check_durations(timeout_s=timeout_s, boot_timeout_s=boot_timeout_s,
                        banner_quiet_s=banner_quiet_s, servo_wait_s=servo_wait_s)
        super().__init__(rig, port, position, timeout_s=timeout_s,
                         boot_timeout_s=boot_timeout_s, banner_quiet_s=banner_quiet_s,
                         max_resends=max_resends)
        self.baudrate = int(baudrate)
        self.servo_wait_s = float(servo_wait_s)
        self.firmware_name = ""
        self.emergency_parser = False
        self._axis = dict(zip(self.joint_names, AXIS_LETTERS, strict=False))
        # Marlin's units per SI unit: deg per rad, mm per m.
        self._scale = {j.name: (math.degrees(1.0) if j.unit == "rad" else 1000.0)
                       for j in rig.joints}
        self._unit = {j.name: ("deg" if j.unit == "rad" else "mm") for j in rig.joints}
        self._fw = {name: self.logical[name] * self._scale[name] for name in self.joint_names}
        self._max_speed = {j.name: j.max_speed * self._scale[j.name] for j in rig.joints}
        # Machine steps per Marlin unit, computed as the firmware computes them.
        self._spu = {j.name: j.steps_per_unit * (math.pi / 180.0 if j.unit == "rad" else 1e-3)
                     for j in rig.joints}
        # The native positions (Marlin units; G92 leaves them) that agree with every
        # Count seen: (lowest, highest) per joint.
        self._native: dict[str, tuple[float, float]] = {}
        self._counts: dict[str, int] = {}       # M114's Count at the last check
        self._open(READ_POLL_S)

    # --- the Robot protocol ---------------------------------------------------------------
    def move_joints(self, delta: Mapping[str, float], speed: float = 0.5) -> None:
        """Move joints by ``delta`` (rad or m, relative) and wait until the move is done.

        Raises
        ------
        RobotLimitError
            When a target leaves the rig's soft limits; nothing is sent.
        RobotError
            On a fault (the arm is stopped with ``M112`` first).
        """
        self._check_move(delta, speed)
        words, changes, targets = [], {}, {}
        for name in self.joint_names:
            if name not in delta:
                continue
            text = format_number(float(delta[name]) * self._scale[name])
            change = float(text)
            if change != 0.0:
                words.append(f"{self._axis[name]}{text}")
                changes[name] = change
                targets[name] = self._fw[name] + change
        if not changes:
            return
        duration_s = max(abs(c) / (speed * self._max_speed[n]) for n, c in changes.items())
        length = math.sqrt(sum(c * c for c in changes.values()))
        command = f"G1 {' '.join(words)} F{format_number(60.0 * length / duration_s, 3)}"
        for name, target in targets.items():
            self._check_fw_limit(name, target, command)
        native = {n: (lo + changes.get(n, 0.0), hi + changes.get(n, 0.0))
                  for n, (lo, hi) in self._native.items()}
        self._command(command)
        self._command("M400", work_s=duration_s)
        # Believe the move only once the board's step count says it happened.
        self._verify_counts(native, command)
        for name, target in targets.items():
            self._fw[name] = target
            self.logical[name] = target / self._scale[name]

    def rotate_tool(self, angle: float) -> None:
        """Turn the tool servo (``M280 P0``) to ``angle`` (rad, absolute), whole degrees."""
        self._check_usable()
        degrees = round(math.degrees(angle)) if math.isfinite(angle) else angle
        command = f"M280 P{SERVO_TOOL} S{degrees}"
        self._check_tool(angle, command)
        if not 0 <= degrees <= SERVO_MAX_DEG:
            raise self._error(RobotLimitError, f"servo angle {degrees} deg outside "
                              f"0..{SERVO_MAX_DEG}", command=command)
        self._command(command)
        time.sleep(self.servo_wait_s)

    def set_gripper(self, width: float) -> None:
        """Open the gripper (``M280 P1``, S0 closed, S180 fully open) to ``width`` (m)."""
        self._check_usable()
        top = self.rig.gripper_max_width
        angle = round(SERVO_MAX_DEG * width / top) if math.isfinite(width) else width
        command = f"M280 P{SERVO_GRIPPER} S{angle}"
        self._check_gripper(width, command)
        self._command(command)
        time.sleep(self.servo_wait_s)


    # --- beyond the protocol --------------------------------------------------------------
    def set_position(self, q: Mapping[str, float]) -> None:
        """Re-zero: declare that joints are at ``q`` (rad or m) with ``G92``; nothing moves.

        Raises
        ------
        RobotLimitError
            When a position lies outside the joint's soft limits (every move would be
            refused there); nothing is sent.
        """
        self._check_usable()
        self._check_names(q, "set_position")
        words, values = [], {}
        for name in self.joint_names:
            if name in q:
                text = format_number(float(q[name]) * self._scale[name])
                words.append(f"{self._axis[name]}{text}")
                values[name] = float(text)
        if not words:
            return
        command = "G92 " + " ".join(words)
        for name, value in values.items():
            self._check_fw_limit(name, value, command)
        report = self._command(command)
        self._take_g92_counts(report, values)
        for name, value in values.items():
            self._fw[name] = value
            self.logical[name] = value / self._scale[name]

    def firmware_position(self) -> dict[str, float]:
        """The position the firmware reports (``M114``), rad or m per joint."""
        self._check_usable()
        for text in self._command("M114"):
            if classify_reply(text).kind is not ReplyKind.POSITION:
                continue
            report = text.split(" Count ")[0]
            values = dict(M114_RE.findall(report))
            if all(self._axis[name] in values for name in self.joint_names):
                return {name: float(values[self._axis[name]]) / self._scale[name]
                        for name in self.joint_names}
        raise self._fail(self._error(RobotProtocolError, "M114 gave no position report"))

    # --- connection -----------------------------------------------------------------------
    def _connect(self) -> None:
        self._use_nonblocking_writes(WRITE_TIMEOUT_S)
        self._wait_for_boot()
        self._exchange(0, "M110 N0")           # line numbers start again at 1
        self._next_line = 1
        info = self._command("M115")
        name = next((t for t in info if "FIRMWARE_NAME:" in t), "")
        if "marlin" not in name.lower():
            raise self._error(FirmwareError, f"M115 does not report Marlin: {info!r}")
        self.firmware_name = name.split("FIRMWARE_NAME:", 1)[1].split(" SOURCE_CODE_URL")[0]
        self.emergency_parser = any(t.upper().startswith("CAP:EMERGENCY_PARSER:1") for t in info)
        self._command("M84 S0")                 # motors keep holding: no idle timeout
        words = [f"{self._axis[n]}{format_number(self._fw[n])}" for n in self.joint_names]
        self._command("G92 " + " ".join(words))
        self._fw = {n: float(format_number(self._fw[n])) for n in self.joint_names}
        self.logical = {n: self._fw[n] / self._scale[n] for n in self.joint_names}
        self._command("G91")                    # every move is relative
        # The step counts from here on are checked against what is commanded; the native
        # position is known to within the step that Count rounds it to.
        self._counts = self._read_counts()
        self._native = {n: ((c - 0.5) / self._spu[n], (c + 0.5) / self._spu[n])
                        for n, c in self._counts.items()}

    # --- step counts ----------------------------------------------------------------------
    @staticmethod
    def _parse_counts(lines: list[str]) -> dict[str, int] | None:
        """``Count`` per axis letter from the first position report in ``lines``."""
        for text in lines:
            if classify_reply(text).kind is ReplyKind.POSITION:
                counts = M114_RE.findall(text.split(" Count ", 1)[1])
                return {axis: int(float(value)) for axis, value in counts}
        return None

    def _read_counts(self) -> dict[str, int]:
        """M114's ``Count`` (machine steps) per joint."""
        counts = self._parse_counts(self._command("M114")) or {}
        if all(self._axis[n] in counts for n in self.joint_names):
            return {n: counts[self._axis[n]] for n in self.joint_names}
        raise self._fail(self._error(
            UnexplainedReplyError, "M114 was answered without its position report: the "
            "replies are out of step with the lines (an unexplained 'ok' came earlier)"))

    def _take_g92_counts(self, report: list[str], values: dict[str, float]) -> None:
        """G92's position report: a Count that changed means a board without workspace
        offsets (``NO_WORKSPACE_OFFSETS``), whose G92 sets the native position itself."""
        counts = self._parse_counts(report) or {}
        for name, value in values.items():
            count = counts.get(self._axis[name])
            if name in self._counts and count is not None and count != self._counts[name]:
                self._counts[name] = count
                self._native[name] = (value, value)

    def _verify_counts(self, native: dict[str, tuple[float, float]], command: str) -> None:
        """After ``M400``: Count must be one that the native range allows.

        Marlin plans ``round(native x spu)`` minus the steps already planned; every
        native position in the range (widened by :data:`FLOAT_SLACK_STEPS` for the
        board's 32-bit floats) gives one of at most two neighbouring counts. The count
        seen then narrows the range to the positions that give it.
        """
        counts = self._read_counts()
        wrong, narrowed = [], {}
        for name in self.joint_names:
            spu, (lo, hi) = self._spu[name], native[name]
            first = round(lo * spu - FLOAT_SLACK_STEPS)
            last = round(hi * spu + FLOAT_SLACK_STEPS)
            count = counts[name]
            if not first <= count <= last:
                allowed = (f"{first - self._counts[name]:+d}" if first == last else
                           f"{first - self._counts[name]:+d}..{last - self._counts[name]:+d}")
                wrong.append(f"{name} {count - self._counts[name]:+d} steps, {allowed} "
                             "commanded")
                continue
            narrowed[name] = (max(lo, (count - 0.5 - FLOAT_SLACK_STEPS) / spu),
                              min(hi, (count + 0.5 + FLOAT_SLACK_STEPS) / spu))
        if wrong:
            raise self._fail(self._error(
                StepCountError, f"the board's step count (M114 Count) after {command!r} "
                f"disagrees: {'; '.join(wrong)}: the move did not happen as sent",
                command="M114"))
        self._counts = counts
        self._native = narrowed

    def _check_fw_limit(self, name: str, target: float, command: str) -> None:
        """The soft-limit check in Marlin's units, exactly as the firmware sums positions."""
        lo, hi = (v * self._scale[name] for v in self._joints[name].limits)
        if outside(target, lo, hi):
            unit = self._unit[name]
            raise self._error(
                RobotLimitError, f"move refused before sending: {name} would reach "
                f"{target:.2f} {unit}, outside its limits {lo:g}..{hi:g} {unit}", command=command)

