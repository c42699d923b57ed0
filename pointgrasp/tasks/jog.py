"""Jogging: move one joint of a real arm and wait until it is done.

What a user runs first (``pointgrasp jog``) to check the wiring: it connects (the board
resets), moves one joint relative to where the firmware believes it is (degrees, or mm
for a linear joint), sets the tool servo or the gripper to an absolute value, and
disconnects. VICRA (``kind: scara``) goes through
:class:`drivers.robots.marlin.MarlinRobot`, the Dobot through
:class:`drivers.robots.dobot.DobotRobot`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from pointgrasp.errors import UsageError

TOOL, GRIPPER = "tool", "gripper"


@dataclass(frozen=True)
class Jog:
    """What one jog did.

    Attributes
    ----------
    rig, port : str
        The rig's name and the serial port.
    baudrate : int
        The link's baud rate.
    joint : str
        A stepper joint of the rig, :data:`TOOL` or :data:`GRIPPER`.
    value : float
        Steppers: the relative move (deg, mm for a linear joint); tool: the absolute
        servo angle (deg); gripper: the absolute opening (mm).
    unit : str
        ``"deg"`` or ``"mm"``, of ``value``.
    relative : bool
        Whether ``value`` is relative (a stepper) or absolute (tool, gripper).
    speed : float
        Fraction of the joint's configured speed.
    connect_s, move_s : float
        Seconds the connection (the board's reset) and the move took.
    position : dict of str to float
        Where the firmware believes each stepper is afterwards, in ``units``.
    units : dict of str to str
        ``"deg"`` or ``"mm"`` per stepper.
    did : str
        What was done, in words (``"z moved by -20 mm at speed 0.5"``).
    """

    rig: str
    port: str
    baudrate: int
    joint: str
    value: float
    unit: str
    relative: bool
    speed: float
    connect_s: float
    move_s: float
    position: dict[str, float]
    units: dict[str, str]
    did: str

    def to_dict(self) -> dict:
        """The JSON document of ``pointgrasp jog --json`` (times rounded to ms)."""
        return {"rig": self.rig, "port": self.port, "baudrate": self.baudrate,
                "joint": self.joint, "value": self.value, "unit": self.unit,
                "relative": self.relative, "speed": self.speed,
                "connect_s": round(self.connect_s, 3), "move_s": round(self.move_s, 3),
                "position": self.position, "units": self.units}


def _robot_class(kind: str):
    if kind == "scara":
        from drivers.robots.marlin import DEFAULT_BAUDRATE, MarlinRobot

        return MarlinRobot, DEFAULT_BAUDRATE
    from drivers.robots.dobot import DEFAULT_BAUDRATE, DobotRobot

    return DobotRobot, DEFAULT_BAUDRATE


def jog(rig_name: str, port: str, joint: str, value: float, *, speed: float = 0.5,
        baudrate: int | None = None, timeout_s: float | None = None) -> Jog:
    """Connect to the arm on ``port``, move ``joint`` and wait until it is done.

    Parameters
    ----------
    rig_name : str
        vicra, dobot or a rig YAML file.
    port : str
        The serial port, e.g. ``/dev/ttyACM0``.
    joint, value : str, float
        As :class:`Jog` has them: steppers move by ``value`` (deg, mm for a linear
        joint), the tool servo turns to ``value`` deg, the gripper opens to ``value`` mm.
    speed : float
        Fraction of the joint's configured speed (steppers only).
    baudrate : int, optional
        Default: the firmware's (250000 for Marlin, 115200 for open-dobot).
    timeout_s : float, optional
        Seconds a reply may take (default: the driver's).

    Raises
    ------
    pointgrasp.errors.UsageError
        When the joint is not one of the rig's.
    drivers.errors.DriverError
        When the rig file is bad, the move is refused (limits) or the link fails.
    """
    from drivers.rigs import load_rig

    rig = load_rig(rig_name)
    steppers = [j.name for j in rig.joints]
    if joint not in (*steppers, TOOL, GRIPPER):
        raise UsageError(f"rig {rig.name} has no joint {joint!r}; it has "
                         f"{', '.join(steppers)}, {TOOL} and {GRIPPER}")
    robot_class, default_baudrate = _robot_class(rig.kind)
    baudrate = baudrate or default_baudrate
    options = {} if timeout_s is None else {"timeout_s": timeout_s}
    scale = {j.name: (math.degrees(1.0) if j.unit == "rad" else 1000.0) for j in rig.joints}
    units = {j.name: ("deg" if j.unit == "rad" else "mm") for j in rig.joints}
    started = time.monotonic()
    with robot_class(rig, port, baudrate, **options) as robot:
        connected = time.monotonic()
        if joint == TOOL:
            robot.rotate_tool(math.radians(value))
            unit, relative, did = "deg", False, f"tool servo turned to {value:g} deg"
        elif joint == GRIPPER:
            robot.set_gripper(value / 1000.0)
            unit, relative, did = "mm", False, f"gripper opened to {value:g} mm"
        else:
            robot.move_joints({joint: value / scale[joint]}, speed=speed)
            unit, relative = units[joint], True
            did = f"{joint} moved by {value:+g} {unit} at speed {speed:g}"
        done = time.monotonic()
        position = {name: v * scale[name] for name, v in robot.logical_position().items()}
    return Jog(rig=rig.name, port=port, baudrate=baudrate, joint=joint, value=value, unit=unit,
               relative=relative, speed=speed, connect_s=connected - started,
               move_s=done - connected, position=position, units=units, did=did)
