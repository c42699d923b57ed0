"""The Marlin configuration for an arm, derived from its rig file.

:func:`marlin_settings` gives the settings that the table in
:mod:`drivers.robots.marlin_protocol` documents (the contract the driver relies
on); :func:`render_settings` writes them in the firmware bundle's settings
format (``NAME VALUE``, ``+NAME``, ``-NAME``, ``#`` comments), which its
``build.sh`` applies to Marlin 2.1's ``Configuration.h`` / ``Configuration_adv.h``,
and :func:`render_header` as the ``#define`` lines a user pastes into those
files by hand. ``pointgrasp marlin-config --rig vicra`` prints either.

Marlin has no joints, only axes: the rig's three joints, in rig order, are
X, Y and Z (:data:`~drivers.robots.marlin_protocol.AXIS_LETTERS`), in the
rig's units (deg or mm), so Marlin's "mm" below are the joint's units.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from drivers.rigs import JointSpec, RigError, RigSpec

__all__ = [
    "ACCEL_TIME_S", "FEEDRATE_FACTOR", "MarlinSetting", "marlin_settings", "render_header",
    "render_settings",
]

FEEDRATE_FACTOR = 3.0   # max feedrate = 3 x max_speed: above the driver's largest speed (2)
ACCEL_TIME_S = 0.2      # max acceleration reaches max_speed in this time (s)
_AXES = "XYZ"
_MAIN, _ADV = "Configuration.h", "Configuration_adv.h"


class MarlinSetting(NamedTuple):
    """One Marlin option: ``value`` text to set it, ``""`` to enable a flag, None to disable."""

    name: str
    value: str | None
    file: str           # Configuration.h or Configuration_adv.h
    why: str            # a short reason, written as the line's comment


def _num(value: float) -> str:
    """A number as Marlin's sources write it: no trailing zeros (44.444, 400, -120)."""
    text = f"{value:.6f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


def _scale(joint: JointSpec) -> float:
    """Marlin's units per rig unit: deg per rad, mm per m (the rig file holds SI units)."""
    return math.degrees(1.0) if joint.unit == "rad" else 1000.0


def _unit(joint: JointSpec) -> str:
    return "deg" if joint.unit == "rad" else "mm"


def _array(values: list[float]) -> str:
    return "{ " + ", ".join(_num(v) for v in values) + " }"


def _motion(rig: RigSpec) -> list[MarlinSetting]:
    joints = rig.joints
    units = "/".join(_unit(j) for j in joints)
    speed = [FEEDRATE_FACTOR * j.max_speed * _scale(j) for j in joints]
    accel = [round(j.max_speed * _scale(j) / ACCEL_TIME_S) for j in joints]   # integers
    steps = [j.steps_per_unit / _scale(j) for j in joints]
    return [
        MarlinSetting("DEFAULT_AXIS_STEPS_PER_UNIT", _array(steps),
                      _MAIN, f"the rig's steps_per_unit (microsteps per {units})"),
        MarlinSetting("DEFAULT_MAX_FEEDRATE", _array(speed), _MAIN,
                      f"{units} per s: {_num(FEEDRATE_FACTOR)} x max_speed, so Marlin never "
                      "slows the driver's F"),
        MarlinSetting("DEFAULT_MAX_ACCELERATION", _array(accel), _MAIN,
                      f"{units} per s^2: max_speed reached in {_num(ACCEL_TIME_S)} s"),
        MarlinSetting("DEFAULT_ACCELERATION", _num(max(accel)), _MAIN,
                      "capped per axis by the line above"),
        MarlinSetting("DEFAULT_TRAVEL_ACCELERATION", _num(max(accel)), _MAIN,
                      "G1 without E is a travel move"),
    ]


def _limits(rig: RigSpec) -> list[MarlinSetting]:
    out: list[MarlinSetting] = []
    for axis, joint in zip(_AXES, rig.joints, strict=True):
        low, high = (limit * _scale(joint) for limit in joint.limits)
        out += [MarlinSetting(f"{axis}_MIN_POS", _num(low), _MAIN, f"{joint.name}'s limits"),
                MarlinSetting(f"{axis}_MAX_POS", _num(high), _MAIN, f"{joint.name}'s limits")]
    for axis, joint in zip(_AXES[:2], rig.joints[:2], strict=True):
        span = (joint.limits[1] - joint.limits[0]) * _scale(joint)
        out.append(MarlinSetting(f"{axis}_BED_SIZE", _num(span), _MAIN,
                                 "the span of the limits (Marlin checks that it fits)"))
    return out + [
        MarlinSetting("MIN_SOFTWARE_ENDSTOPS", "", _MAIN, "on (they clamp only homed axes)"),
        MarlinSetting("MAX_SOFTWARE_ENDSTOPS", "", _MAIN, "on (they clamp only homed axes)"),
        MarlinSetting("NO_MOTION_BEFORE_HOMING", None, _MAIN,
                      "off: the arm has no endstops and never homes"),
    ]


def _machine(rig: RigSpec) -> list[MarlinSetting]:
    dirs = [MarlinSetting(f"INVERT_{axis}_DIR", "false", _MAIN,
                          f"positive {joint.name} = DIR high (flip if it turns the wrong way)")
            for axis, joint in zip(_AXES, rig.joints, strict=True)]
    return [
        MarlinSetting("BAUDRATE", "250000", _MAIN, "the driver's default"),
        MarlinSetting("EXTRUDERS", "0", _MAIN, "no E axis: the joints are X, Y, Z"),
        MarlinSetting("TEMP_SENSOR_0", "0", _MAIN, "no hotend, no heater"),
        MarlinSetting("TEMP_SENSOR_BED", "0", _MAIN, "no heated bed"),
        MarlinSetting("AXIS_RELATIVE_MODES", "{ false, false, false }", _ADV,
                      "one per axis (3 with EXTRUDERS 0)"),
        *dirs,
    ]


def _servos(rig: RigSpec) -> list[MarlinSetting]:
    tool = [math.degrees(limit) for limit in rig.tool_limits]
    grip = rig.gripper_max_width
    return [
        MarlinSetting("NUM_SERVOS", "2", _MAIN,
                      f"servo 0 (D11) = tool, {_num(tool[0])}-{_num(tool[1])} deg; servo 1 (D6) ="
                      f" gripper, 0-180 deg for 0-{_num(grip * 1000.0)} mm"),
        MarlinSetting("SERVO_DELAY", "{ 300, 300 }", _MAIN, "one per servo (ms)"),
    ]


def _host(advanced_ok: bool) -> list[MarlinSetting]:
    return [
        MarlinSetting("EMERGENCY_PARSER", "", _ADV, "M112 acts while a command waits"),
        MarlinSetting("HOST_KEEPALIVE_FEATURE", "", _MAIN, "busy every 2 s (the default)"),
        MarlinSetting("ADVANCED_OK", "" if advanced_ok else None, _ADV,
                      "ok P.. B..; the driver works with it on or off"),
    ]


def marlin_settings(rig: RigSpec, advanced_ok: bool = True) -> list[MarlinSetting]:
    """The Marlin 2.1 configuration for ``rig``, as :mod:`.marlin_protocol` documents it.

    Parameters
    ----------
    rig
        A rig with three joints (Marlin's X, Y, Z in rig order).
    advanced_ok
        Whether to enable ``ADVANCED_OK`` (``ok P15 B3`` replies).

    Raises
    ------
    RigError
        When the rig is not a SCARA or does not have exactly three joints.
    """
    if rig.kind != "scara":
        raise RigError(f"rig {rig.name!r} is a {rig.kind} arm: it does not run Marlin (only "
                       f"a SCARA rig such as vicra does)")
    if len(rig.joints) != len(_AXES):
        raise RigError(f"rig {rig.name!r}: Marlin's configuration needs 3 joints (X, Y, Z), "
                       f"not {len(rig.joints)}")
    return [*_machine(rig), *_motion(rig), *_limits(rig), *_servos(rig), *_host(advanced_ok)]


def render_settings(settings: list[MarlinSetting], title: str = "") -> str:
    """The firmware bundle's settings file (``NAME VALUE``, ``+NAME``, ``-NAME``)."""
    lines = [f"# {title}"] if title else []
    for s in settings:
        text = f"-{s.name}" if s.value is None else f"+{s.name}" if not s.value else \
            f"{s.name} {s.value}"
        lines.append(f"{text:<52} # {s.why}")
    return "\n".join(lines) + "\n"


def render_header(settings: list[MarlinSetting], title: str = "") -> str:
    """``#define`` lines for ``Configuration.h`` and ``Configuration_adv.h``, file by file."""
    lines = [f"// {title}"] if title else []
    for file in (_MAIN, _ADV):
        lines.append(f"// ---- {file}")
        for s in (s for s in settings if s.file == file):
            text = f"//#define {s.name}" if s.value is None else \
                f"#define {s.name} {s.value}".rstrip()
            lines.append(f"{text:<52} // {s.why}")
    return "\n".join(lines) + "\n"
