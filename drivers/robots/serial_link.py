"""What the serial robot drivers share: typed errors, joint bookkeeping, the port.

:class:`~drivers.robots.marlin.MarlinRobot` (VICRA on RAMPS 1.4 / Marlin) and
:class:`~drivers.robots.dobot.DobotRobot` (Dobot Arm V1.0 / open-dobot) both keep a
*logical* joint position on the host, counted from the pose the arm is in when
the driver connects (the rig's ``start`` unless told otherwise), exactly as the
firmware counts it. Steppers lose steps, so the logical position is only what
the firmware believes; vision re-zeroes it with ``set_position``.

Every error carries the port and the last command sent (``error.port``,
``error.command``) and says both in its message. A fault (a timeout, a lost
link, a reply that makes no sense, an error the firmware reports) stops the arm
where the protocol can and leaves the driver *faulted*: every later call raises
:class:`RobotFaultedError` until a new driver connects.
"""

from __future__ import annotations

import logging
import math
import select
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING

from drivers.errors import DriverError
from drivers.robots.base import JointLimitError

if TYPE_CHECKING:
    import serial

    from drivers.rigs import JointSpec, RigSpec

__all__ = [
    "FirmwareError", "FirmwareHaltedError", "RobotError",
    "RobotFaultedError", "RobotLimitError", "RobotLinkError", "RobotProtocolError",
    "RobotStoppedError", "RobotTimeoutError", "SerialArm", "StepCountError",
    "UnexplainedReplyError", "FirmwareRestartError",
]

_log = logging.getLogger(__name__)

MAX_SPEED_FRACTION = 2.0   # the Robot protocol's speed: (0, 2] of each joint's max_speed


# ----------------------------------------------------------------------------- errors

class RobotError(DriverError):
    """A serial robot failed. The message names the port and the last command.

    Attributes
    ----------
    port : str
        The serial port (e.g. ``/dev/ttyACM0``).
    command : str or None
        The last command sent or about to be sent, as text (G-code, or an open-dobot
        command name with its arguments).
    """

    def __init__(self, message: str, *, port: str, command: str | None = None):
        self.port = port
        self.command = command
        self.reason = message
        text = f"{port}: {message}"
        if command:
            text += f" (last command: {command})"
        super().__init__(text)


class RobotTimeoutError(RobotError, TimeoutError):
    """A reply did not come in time, or a move did not finish in time."""


class RobotLinkError(RobotError):
    """The port could not be opened, or it vanished or failed while in use."""


class RobotProtocolError(RobotError):
    """A reply made no sense: garbled, out of sequence, or from a board that reset."""


class UnexplainedReplyError(RobotProtocolError):
    """A reply that no line sent explains: a stray ``ok``, one for another line, noise."""


class FirmwareRestartError(RobotProtocolError):
    """The board restarted mid-session (its boot banner came): its position is lost."""


class StepCountError(RobotProtocolError):
    """The board's step counters did not change by the steps commanded: a move was lost."""


class FirmwareError(RobotError):
    """The firmware reported an error, or did not know a command it should know."""


class FirmwareHaltedError(FirmwareError):
    """The board is emergency-stopped (M112, a kill): reconnect (reset it) to go on."""


class RobotStoppedError(RobotError):
    """A move was cut short by :meth:`stop` (from another thread)."""


class RobotFaultedError(RobotError):
    """The driver stopped the arm after an earlier fault and refuses further commands."""


class RobotLimitError(RobotError, JointLimitError):
    """A move was refused before anything was sent: it would leave a joint's limits."""


# ----------------------------------------------------------------------------- helpers

def outside(value: float, lo: float, hi: float) -> bool:
    """Whether ``value`` leaves ``[lo, hi]`` by more than rounding (relative 1e-9)."""
    tolerance = 1e-9 * max(1.0, abs(lo), abs(hi))
    return not lo - tolerance <= value <= hi + tolerance


def check_durations(**durations: float) -> None:
    """Refuse a duration (s) that is not a finite number >= 0; the keyword names it.

    Raises
    ------
    ValueError
        For the first such duration, in the order given.
    """
    for name, value in durations.items():
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a non-negative number, got {value}")


def display_unit(joint: JointSpec) -> tuple[float, str]:
    """Scale from SI to what people read, and its unit: (180/pi, "deg") or (1000, "mm")."""
    return (math.degrees(1.0), "deg") if joint.unit == "rad" else (1000.0, "mm")


def open_serial(port: str, baudrate: int, read_timeout_s: float) -> serial.Serial:
    """Open ``port`` with pyserial, 8N1, no flow control.

    Raises
    ------
    RobotLinkError
        When the port does not exist, is busy, or cannot be configured.
    """
    import serial

    try:
        return serial.Serial(port, baudrate=baudrate, timeout=read_timeout_s,
                             write_timeout=max(1.0, read_timeout_s))
    except (serial.SerialException, OSError, ValueError) as error:
        raise RobotLinkError(f"cannot open the serial port at {baudrate} baud: {error}",
                             port=port) from None


# ----------------------------------------------------------------------------- base class

def send_whole(port, fd: int | None, data: bytes, deadline: float) -> None:
    """Hand every byte of ``data`` to a non-blocking ``port`` by ``deadline`` (monotonic s).

    ``fd`` is the port's file descriptor, ``select``-ed for room (None: the port has
    none, and pyserial's own write timeout applies). The port is looked at once more
    after the deadline, so a host that was not scheduled for a while does not turn a
    write the port would take into a failure; a port that reports room but takes
    nothing is not spun on.

    Raises
    ------
    serial.SerialTimeoutException
        When bytes are left at the deadline: the link is stalled.
    """
    if fd is None:
        port.write(data)
        return
    while data:
        expired = time.monotonic() >= deadline          # then one last look at the port
        _, writable, _ = select.select([], [fd], [], 0.0 if expired else
                                       max(deadline - time.monotonic(), 0.0))
        taken = port.write(data) if writable else 0
        data = data[taken:]
        if data and not taken:
            if expired:
                import serial

                raise serial.SerialTimeoutException(
                    f"the port took no more bytes in time ({len(data)} left): the link is "
                    f"stalled")
            if writable:                                  # room reported, none taken
                time.sleep(0.005)


class SerialArm:
    """Joint bookkeeping, fault state and context management of a serial robot driver.

    Subclasses implement the protocol; this class keeps the logical position (rad
    or m per joint), checks moves against the rig's soft limits, and remembers a
    fault.

    Parameters
    ----------
    rig : RigSpec
        The rig description (``drivers.sim.load_rig``): joints, limits, speeds,
        gripper range.
    port : str
        Serial port, used in every error message.
    position : mapping of str to float, optional
        Where the joints are at connection (rad or m); default the rig's ``start``.
    """

    def __init__(self, rig: RigSpec, port: str, position: Mapping[str, float] | None = None):
        self.rig = rig
        self.port = port
        self.joint_names: tuple[str, ...] = tuple(j.name for j in rig.joints)
        self._joints = {j.name: j for j in rig.joints}
        self.logical: dict[str, float] = {j.name: j.start for j in rig.joints}
        if position is not None:
            self._check_names(position, "position")
            for name, value in position.items():
                self._check_limit(name, float(value), "connect")
                self.logical[name] = float(value)
        self.last_command: str | None = None
        self._fault: RobotError | None = None
        self._closed = False
        self._write_fd: int | None = None       # select()ed for room before each write

    # --- context manager ------------------------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        # Leaving on an exception (a fault of the caller's, a signal mid-move): the arm
        # must not go on with what it has queued.
        try:
            if exc_type is not None:
                self.stop()
        finally:
            self.close()

    def _open(self, read_timeout_s: float) -> None:
        """Open the port and run the driver's ``_connect``; the port is closed again if
        connecting fails."""
        self._serial = open_serial(self.port, self.baudrate, read_timeout_s)
        try:
            self._connect()
        except BaseException:
            self._close_port()
            raise

    def _use_nonblocking_writes(self, fallback_timeout_s: float) -> None:
        """Writes never block (write_timeout 0): :func:`send_whole` waits for room itself,
        until a deadline.

        pyserial's own write timeout also fires after every byte went, when the host was
        not scheduled for that long, which would fault a healthy link; flush()
        (tcdrain) has no timeout at all. So neither is used, except on a port without a
        file descriptor (not POSIX), which keeps pyserial's ``fallback_timeout_s`` (s).
        """
        try:
            self._write_fd = self._serial.fileno()
            self._serial.write_timeout = 0
        except (AttributeError, OSError, ValueError):    # no fileno (not POSIX)
            self._write_fd = None
            self._serial.write_timeout = fallback_timeout_s

    def _close_port(self) -> None:
        try:
            self._serial.close()
        except Exception:
            _log.warning("%s: closing the port failed", self.port, exc_info=True)

    def close(self) -> None:
        """Close the port (idempotent). Moves already finished; nothing is sent."""
        if self._closed:
            return
        self._closed = True
        self._close_port()

    @property
    def faulted(self) -> RobotError | None:
        """The fault that stopped this driver, or None while it is usable."""
        return self._fault

    # --- checks ---------------------------------------------------------------------------
    def _error(self, cls: type[RobotError], message: str, command: str | None = None):
        return cls(message, port=self.port,
                   command=command if command is not None else self.last_command)

    def _check_usable(self) -> None:
        if self._closed:
            raise self._error(RobotLinkError, "the driver is closed")
        if self._fault is not None:
            raise self._error(RobotFaultedError, "the driver stopped the arm after a fault "
                              f"({self._fault.reason}); close it and connect again",
                              command=self._fault.command)

    def _check_names(self, joints: Mapping[str, float], what: str) -> None:
        unknown = set(joints) - set(self.joint_names)
        if unknown:
            raise KeyError(f"{what}: unknown joints {sorted(unknown)} (this arm has "
                           f"{', '.join(self.joint_names)})")
        for name, value in joints.items():
            if not math.isfinite(value):
                raise ValueError(f"{what}: {name} must be a finite number, got {value}")

    def _check_move(self, delta: Mapping[str, float], speed: float) -> None:
        """What every ``move_joints`` checks first: a usable driver, the speed, the names."""
        self._check_usable()
        self._check_speed(speed)
        self._check_names(delta, "move_joints")

    @staticmethod
    def _check_speed(speed: float) -> None:
        if not 0.0 < speed <= MAX_SPEED_FRACTION:
            raise ValueError(f"speed must be in (0, {MAX_SPEED_FRACTION:g}] of the configured "
                             f"speed, got {speed}")

    def _check_limit(self, name: str, target: float, command: str) -> None:
        """Refuse ``target`` (rad or m) for joint ``name`` outside its soft limits."""
        joint = self._joints[name]
        lo, hi = joint.limits
        if outside(target, lo, hi):
            scale, unit = display_unit(joint)
            raise self._error(
                RobotLimitError,
                f"move refused before sending: {name} would reach {target * scale:.2f} {unit}, "
                f"outside its limits {lo * scale:g}..{hi * scale:g} {unit}", command=command)

    def _check_tool(self, angle: float, command: str) -> None:
        lo, hi = self.rig.tool_limits
        if not math.isfinite(angle) or outside(angle, lo, hi):
            raise self._error(
                RobotLimitError, f"tool angle {math.degrees(angle):.1f} deg outside "
                f"{math.degrees(lo):g}..{math.degrees(hi):g} deg", command=command)

    def _check_gripper(self, width: float, command: str) -> None:
        top = self.rig.gripper_max_width
        if not math.isfinite(width) or outside(width, 0.0, top):
            raise self._error(
                RobotLimitError, f"gripper width {width * 1000:.1f} mm outside "
                f"0..{top * 1000:g} mm", command=command)

    def logical_position(self) -> dict[str, float]:
        """What the firmware believes the joints are at (rad or m): not measured."""
        return dict(self.logical)

    # --- faults ---------------------------------------------------------------------------
    def _fail(self, error: RobotError) -> RobotError:
        """Stop the arm as the protocol can, remember the fault; returns ``error`` to raise."""
        if self._fault is None:
            self._fault = error
            try:
                self._emergency_stop_on_fault()
            except Exception:                # the fault itself is what the caller must see
                _log.warning("%s: emergency stop after a fault failed", self.port,
                             exc_info=True)
        return error

    def _emergency_stop_on_fault(self) -> None:  # pragma: no cover - overridden
        """Best-effort emergency stop after a fault; must not raise."""
