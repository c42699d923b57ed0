"""Nominal kinematics of the two rigs, from their rig descriptions.

Encoder-less arms do not know their joint positions, so these are used only where
a method needs them: paper 001's calibration and IK servoing on the Dobot (with the
firmware's logical joint positions), and in experiments. Forward kinematics is
``RigSpec.tool_tip``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import least_squares

from drivers.rig import RigSpec
from pointgrasp.errors import ParameterError


def scara_ik(rig: RigSpec, tip: np.ndarray, elbow_sign: float = 1.0) -> dict[str, float]:
    """Joint positions (rad, m) that put a SCARA's tool tip at ``tip`` (robot frame, m)."""
    a1, a2 = rig.links["a1"], rig.links["a2"]
    x, y = float(tip[0]), float(tip[1])
    c = (x * x + y * y - a1 * a1 - a2 * a2) / (2 * a1 * a2)
    if abs(c) > 1:
        raise ParameterError(f"({x:.3f}, {y:.3f}) m is out of the arm's reach")
    elbow = math.copysign(math.acos(c), elbow_sign)
    shoulder = math.atan2(y, x) - math.atan2(a2 * math.sin(elbow), a1 + a2 * math.cos(elbow))
    return {"shoulder": shoulder, "elbow": elbow, "z": float(tip[2])}


def dobot_ik(rig: RigSpec, tip: np.ndarray, guess: dict[str, float] | None = None
             ) -> dict[str, float]:
    """Joint positions (rad) that put the Dobot's tool tip at ``tip`` (robot frame, m)."""
    guess = guess or rig.start
    base = math.atan2(tip[1], tip[0])
    reach = math.hypot(tip[0], tip[1])

    def residual(angles):
        q = {"base": base, "rear_arm": angles[0], "forearm": angles[1]}
        point = rig.tool_tip(q)
        return [math.hypot(point[0], point[1]) - reach, point[2] - tip[2]]

    solution = least_squares(residual, [guess["rear_arm"], guess["forearm"]])
    if np.max(np.abs(solution.fun)) > 1e-6:
        raise ParameterError(f"({tip[0]:.3f}, {tip[1]:.3f}, {tip[2]:.3f}) m is out of reach")
    return {"base": base, "rear_arm": float(solution.x[0]), "forearm": float(solution.x[1])}
