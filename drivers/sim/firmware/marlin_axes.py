"""The fake Marlin's axes over the simulated joints, and the blocks its planner runs.

======  =================  =====  ===========================================
axis    joint              unit   motor steps per unit
======  =================  =====  ===========================================
X       ``arm.joints[0]``  deg    ``steps_per_unit`` x pi / 180 (VICRA: shoulder)
Y       ``arm.joints[1]``  deg    ``steps_per_unit`` x pi / 180 (VICRA: elbow)
Z       ``arm.joints[2]``  mm     ``steps_per_unit`` / 1000 (VICRA: z)
======  =================  =====  ===========================================

Any joint in rad is an axis in degrees, any joint in m an axis in mm. A block
lasts the Euclidean length of the move in mixed units (deg and mm, as Marlin
computes it) over the feed rate, stretched so no axis exceeds its maximum feed
rate (:func:`block_duration`). :func:`banner`, :func:`feedrate_report` and
:func:`firmware_info` print what the board reports, as Marlin 2.1.2.1 words it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from drivers.sim.arm import SimArm

DEFAULT_FEEDRATE = 25.0         # units/s: Marlin's 1500 units/min at power-up
SERVO_MAX_DEG = 180             # a hobby servo's travel (deg)
SERVO_US = (544, 2400)          # Marlin's Servo.h pulse at 0 and 180 deg (us)
MAX_FEEDRATE_FACTOR = 3.0       # default M203 over the joint's pull-out speed


@dataclass(frozen=True)
class MarlinAxis:
    """One Marlin axis over one simulated joint, in Marlin's logical units (deg or mm)."""

    letter: str
    joint: str
    unit: str                    # "deg" or "mm"
    steps_per_unit: float        # motor steps per deg or per mm
    lo: float                    # soft endstops (deg or mm)
    hi: float
    start: float                 # logical position at boot (deg or mm)
    max_feedrate: float          # default M203 (units/s)


@dataclass(frozen=True)
class Block:
    """A planner block: signed motor steps per axis over a duration (simulated s)."""

    steps: tuple[int, ...]
    duration_s: float


def marlin_axes(arm: SimArm) -> tuple[MarlinAxis, ...]:
    """X, Y, Z over ``arm.joints`` in order: radians become degrees, metres millimetres.

    Raises
    ------
    ValueError
        The arm has no joint or more than three, or a joint in neither rad nor m.
    """
    if not 1 <= len(arm.joints) <= 3:
        raise ValueError(f"FakeMarlin drives 1 to 3 joints, the arm has {len(arm.joints)}")
    axes = []
    for letter, name in zip("XYZ", arm.joints, strict=False):
        spec = arm.joint(name)
        if spec.unit == "rad":
            unit, per_unit = "deg", math.pi / 180.0   # rad per deg
        elif spec.unit == "m":
            unit, per_unit = "mm", 1e-3               # m per mm
        else:
            raise ValueError(f"joint {name}: unit {spec.unit!r} is neither 'rad' nor 'm'")
        lo, hi = spec.limits
        axes.append(MarlinAxis(
            letter=letter, joint=name, unit=unit,
            steps_per_unit=spec.steps_per_unit * per_unit,
            # the limits as Configuration.h writes them (X_MIN_POS -120, not -119.99...)
            lo=round(lo / per_unit, 9), hi=round(hi / per_unit, 9), start=spec.start / per_unit,
            max_feedrate=MAX_FEEDRATE_FACTOR * spec.max_speed / per_unit))
    return tuple(axes)


def block_duration(axes: Sequence[MarlinAxis], steps: Sequence[int], feedrate: float,
                   max_feedrate: Sequence[float]) -> float:
    """Seconds a block takes: length in mixed units over the feed rate, axis caps kept.

    Parameters
    ----------
    axes : sequence of MarlinAxis
    steps : sequence of int
        Signed motor steps per axis.
    feedrate : float
        The modal feed rate (units/s).
    max_feedrate : sequence of float
        Each axis's cap (M203, units/s).
    """
    deltas = [s / a.steps_per_unit for s, a in zip(steps, axes, strict=True)]
    duration = math.sqrt(sum(d * d for d in deltas)) / feedrate
    for delta, cap in zip(deltas, max_feedrate, strict=True):
        duration = max(duration, abs(delta) / cap)
    return duration


def servo_angle(value: int) -> float | None:
    """M280's S as Marlin's Servo.h takes it: an angle (deg, 0..180) below 544, a pulse
    width in microseconds from there (clamped to 544..2400); None (detach) below 0."""
    if value < 0:
        return None
    if value < SERVO_US[0]:
        return float(min(value, SERVO_MAX_DEG))
    return (min(value, SERVO_US[1]) - SERVO_US[0]) * SERVO_MAX_DEG / (SERVO_US[1] - SERVO_US[0])


def feedrate_report(axes: Sequence[MarlinAxis], max_feedrate: Sequence[float]) -> str:
    """The line M203 prints without arguments (units/s); Marlin prints no heading."""
    return "  M203 " + " ".join(f"{a.letter}{f:.2f}" for a, f in zip(axes, max_feedrate,
                                                                       strict=True))


def banner(version: str, axes: Sequence[MarlinAxis], max_feedrate: Sequence[float]) -> list[str]:
    """The lines the board prints at boot, in Marlin 2.1.2.1's order and format: its
    version (no ``echo:``), then the settings report up to the home offset."""
    joints = " ".join(f"{a.letter}={a.joint} ({a.unit})" for a in axes)
    name, _, build = version.partition(" (")
    return [
        "start",
        "PowerUp",
        name,
        "echo: Last Updated: 2023-05-16 | Author: (none, default config)",
        f"echo: Compiled: {build.rstrip(')')}",
        "echo:Hardcoded Default Settings Loaded",
        f"echo:; Joint space, no kinematics: {joints}",
        "echo:; Steps per unit:",
        "echo:  M92 " + " ".join(f"{a.letter}{a.steps_per_unit:.2f}" for a in axes),
        "echo:; Max feedrates (units/s):",
        "echo:" + feedrate_report(axes, max_feedrate),
        "echo:; Home offset:",
        "echo:  M206 " + " ".join(f"{a.letter}0.00" for a in axes),
    ]


# M115 after FIRMWARE_NAME: Marlin 2.1.2.1's capabilities as the VICRA build reports them.
CAPABILITIES = (
    "SERIAL_XON_XOFF:0", "BINARY_FILE_TRANSFER:0", "EEPROM:0", "VOLUMETRIC:0",
    "AUTOREPORT_POS:0", "AUTOREPORT_TEMP:0", "PROGRESS:0", "PRINT_JOB:1", "AUTOLEVEL:0",
    "RUNOUT:0", "Z_PROBE:0", "LEVELING_DATA:0", "BUILD_PERCENT:0", "SOFTWARE_POWER:0",
    "TOGGLE_LIGHTS:0", "CASE_LIGHT_BRIGHTNESS:0", "EMERGENCY_PARSER:1", "HOST_ACTION_COMMANDS:0",
    "PROMPT_SUPPORT:0", "SDCARD:0", "REPEAT:0", "SD_WRITE:0", "AUTOREPORT_SD_STATUS:0",
    "LONG_FILENAME:0", "LFN_WRITE:0", "CUSTOM_FIRMWARE_UPLOAD:0", "EXTENDED_M20:0",
    "THERMAL_PROTECTION:1", "MOTION_MODES:0", "ARCS:1", "BABYSTEPPING:0",
    "CHAMBER_TEMPERATURE:0", "COOLER_TEMPERATURE:0", "MEATPACK:0", "CONFIG_EXPORT:0",
)


def firmware_info(version: str) -> list[str]:
    """M115's lines before its ``ok``: FIRMWARE_NAME ... UUID, then one ``Cap:`` a line."""
    return [f"FIRMWARE_NAME:{version} SOURCE_CODE_URL:github.com/MarlinFirmware/Marlin "
            "PROTOCOL_VERSION:1.0 MACHINE_TYPE:3D Printer EXTRUDER_COUNT:0 "
            "UUID:cede2a2f-41a2-4748-9b12-c55c62f367ff",
            *(f"Cap:{cap}" for cap in CAPABILITIES)]
