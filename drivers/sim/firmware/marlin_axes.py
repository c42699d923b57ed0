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
rate (:func:`block_duration`). :func:`banner` and :func:`feedrate_report` print
the axes' settings as the board reports them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from drivers.sim.arm import SimArm

DEFAULT_FEEDRATE = 25.0         # units/s: Marlin's 1500 units/min at power-up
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


def feedrate_report(axes: Sequence[MarlinAxis], max_feedrate: Sequence[float]) -> list[str]:
    """The lines M203 prints without arguments: each axis's feed rate cap (units/s)."""
    caps = " ".join(f"{a.letter}{f:.2f}" for a, f in zip(axes, max_feedrate, strict=True))
    return ["echo:; Maximum feedrates (units/s):", f"echo:  M203 {caps}"]


def banner(version: str, axes: Sequence[MarlinAxis], max_feedrate: Sequence[float]) -> list[str]:
    """The lines the board prints at boot: its version and the axes' settings."""
    joints = " ".join(f"{a.letter}={a.joint} ({a.unit})" for a in axes)
    return [
        "start",
        f"echo:{version}",
        "echo: Last Updated: 2023-05-21 | Author: pointgrasp drivers.sim",
        "echo:Hardcoded Default Settings Loaded",
        f"echo:; Joint space, no kinematics: {joints}",
        "echo:; Steps per unit:",
        "echo:  M92 " + " ".join(f"{a.letter}{a.steps_per_unit:.3f}" for a in axes),
        *feedrate_report(axes, max_feedrate),
        "echo:Soft endstops: On  Min: " + " ".join(f"{a.letter}{a.lo:.2f}" for a in axes)
        + "  Max: " + " ".join(f"{a.letter}{a.hi:.2f}" for a in axes),
    ]
