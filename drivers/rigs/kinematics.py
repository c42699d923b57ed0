"""Nominal forward and inverse kinematics of the two rigs, from their rig descriptions.

Encoder-less arms do not know their joint positions, so these are used only where
a method needs them: paper 001's calibration and IK servoing on the Dobot (with the
firmware's logical joint positions), the simulator, and experiments. Joint positions
``q`` map joint names to rad (m for the SCARA's ``z``); points are in the robot frame (m).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import least_squares

from drivers.errors import OutOfReachError
from drivers.rigs.spec import RigSpec


def tool_tip(rig: RigSpec, q: dict[str, float]) -> np.ndarray:
    """Nominal tool tip in the robot frame (m), shape (3,), at joint positions ``q``."""
    L = rig.links
    if rig.kind == "scara":
        s, e = q["shoulder"], q["elbow"]
        return np.array([L["a1"] * math.cos(s) + L["a2"] * math.cos(s + e),
                         L["a1"] * math.sin(s) + L["a2"] * math.sin(s + e), q["z"]])
    base, rear, fore = q["base"], q["rear_arm"], q["forearm"]
    reach = L["rear_arm"] * math.sin(rear) + L["forearm"] * math.cos(fore) + L["tool_reach"]
    height = (L["base_height"] + L["rear_arm"] * math.cos(rear) - L["forearm"] * math.sin(fore)
              - L["tool_drop"])
    return np.array([reach * math.cos(base), reach * math.sin(base), height])


def marker_position(rig: RigSpec, q: dict[str, float]) -> np.ndarray:
    """Nominal marker centre in the robot frame (m), shape (3,), at joint positions ``q``."""
    return tool_tip(rig, q) + np.array([0.0, 0.0, rig.marker.height_above_tool_tip])


def elbow_from_radius(radius: float, a1: float, a2: float, sign: float) -> float:
    """The elbow angle q3 (rad) that puts the wrist ``radius`` (m) from the shoulder axis,
    on the side ``sign`` (+1/-1); an OutOfReachError when the arm cannot reach it."""
    c = (radius * radius - a1 * a1 - a2 * a2) / (2 * a1 * a2)
    if abs(c) > 1 + 1e-9:
        raise OutOfReachError(f"a point {radius * 1000:.0f} mm from the shoulder axis is out of "
                             f"the arm's reach ({abs(a1 - a2) * 1000:.0f}-"
                             f"{(a1 + a2) * 1000:.0f} mm)")
    return math.copysign(math.acos(max(-1.0, min(1.0, c))), sign)


def scara_ik(rig: RigSpec, tip: np.ndarray, elbow_sign: float = 1.0) -> dict[str, float]:
    """Joint positions (rad, m) that put a SCARA's tool tip at ``tip`` (robot frame, m)."""
    a1, a2 = rig.links["a1"], rig.links["a2"]
    x, y = float(tip[0]), float(tip[1])
    c = (x * x + y * y - a1 * a1 - a2 * a2) / (2 * a1 * a2)
    if abs(c) > 1:
        raise OutOfReachError(f"({x:.3f}, {y:.3f}) m is out of the arm's reach")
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
        point = tool_tip(rig, q)
        return [math.hypot(point[0], point[1]) - reach, point[2] - tip[2]]

    solution = least_squares(residual, [guess["rear_arm"], guess["forearm"]])
    if np.max(np.abs(solution.fun)) > 1e-6:
        raise OutOfReachError(f"({tip[0]:.3f}, {tip[1]:.3f}, {tip[2]:.3f}) m is out of reach")
    return {"base": base, "rear_arm": float(solution.x[0]), "forearm": float(solution.x[1])}


def scara_tool_angle(z_axis: np.ndarray, axis_point: np.ndarray, marker: np.ndarray,
                     closing: np.ndarray, a1: float, a2: float, elbow_sign: float,
                     limits: tuple[float, float] = (0.0, math.pi)) -> float:
    """Paper 002's eq 14: the tool rotation q4 (rad) that closes the fingers along ``closing``.

    The elbow A lies ``a1`` from the shoulder axis and ``a2`` from the marker M (which
    sits on the joint-4 axis); ``x_M`` runs from A to M along link 2. At q4 = 0 the
    fingers close along ``y_M = z_R x x_M``, so q4 is the angle from ``y_M`` to the
    closing direction, taken in ``limits`` (a closing direction has no sign).

    Parameters
    ----------
    z_axis, axis_point : ndarray, shape (3,)
        Calibrated shoulder axis (unit, up) and a point on it, camera frame (m).
    marker : ndarray, shape (3,)
        Marker centre where the tool will turn, camera frame (m).
    closing : ndarray, shape (3,)
        Direction the fingers must close along (camera frame).
    a1, a2 : float
        Link lengths (m).
    elbow_sign : float
        The side the elbow bends to (+1: the wrist is counter-clockwise of link 1).
    """
    offset = marker - axis_point
    radial = offset - (offset @ z_axis) * z_axis
    radius = float(np.linalg.norm(radial))
    elbow = elbow_from_radius(radius, a1, a2, elbow_sign)
    alpha = math.atan2(a2 * math.sin(elbow), a1 + a2 * math.cos(elbow))   # link 1 to the wrist
    # Link 1 is the radial direction turned back by alpha; link 2 (A to M, x_M) is link 1
    # turned on by the elbow angle.
    turn = elbow - alpha
    r_hat = radial / radius
    x_m = math.cos(turn) * r_hat + math.sin(turn) * np.cross(z_axis, r_hat)
    y_m = np.cross(z_axis, x_m)
    u = closing - (closing @ z_axis) * z_axis
    angle = math.atan2(float(np.cross(y_m, u) @ z_axis), float(y_m @ u)) % math.pi
    low, high = limits
    if angle < low:
        angle += math.pi
    if angle > high:
        raise OutOfReachError(f"the tool cannot turn to {math.degrees(angle):.0f} deg (limits "
                             f"{math.degrees(low):.0f}-{math.degrees(high):.0f} deg)")
    return angle
