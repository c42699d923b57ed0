"""The procedure that measures sigma_RGB and sigma_d on a rig (paper 002, section 3.1).

It drives the translational joint in equal steps along a vertical line while the
camera watches the end-effector marker, and fits the table plane in the first
frame; the estimates themselves are the pure functions of ``calibration.sensor``.
Works the same on the simulated rig and on hardware (any ``Robot`` and ``Camera``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.sensor import sigma_depth_from_plane, sigma_rgb_from_line
from drivers.frames import Camera
from drivers.robots.base import Robot
from pointgrasp.errors import PerceptionError
from pointgrasp.markers.detection import MarkerDetector, MarkerNoise
from pointgrasp.perception.cloud import organized_cloud
from pointgrasp.perception.plane import segment_supporting_plane


@dataclass(frozen=True)
class NoiseCalibration:
    """Measured sensor noise and the fusion model through it.

    Attributes
    ----------
    sigma_rgb : float
        ArUco's z noise (m) at ``marker_z``.
    sigma_d : float
        Per-pixel depth noise (m) of the table at ``plane_z``.
    marker_z, plane_z : float
        Mean depths (m) at which they were measured.
    positions_rgb : ndarray, shape (N, 3)
        The ArUco centres of the vertical line (camera frame, m).
    noise : MarkerNoise
        Calibrated through both, for the :class:`~pointgrasp.markers.detection.MarkerDetector`.
    """

    sigma_rgb: float
    sigma_d: float
    marker_z: float
    plane_z: float
    positions_rgb: np.ndarray
    noise: MarkerNoise

    def to_dict(self) -> dict:
        return {"sigma_rgb_m": self.sigma_rgb, "sigma_d_m": self.sigma_d,
                "marker_z_m": self.marker_z, "plane_z_m": self.plane_z,
                "positions": len(self.positions_rgb),
                "corner_sigma_px": self.noise.corner_sigma_px}


def calibrate_noise(robot: Robot, camera: Camera, detector: MarkerDetector, marker_id: int,
                    joint: str = "z", steps: int = 12, step: float = 0.02,
                    frames_per_step: int = 1) -> NoiseCalibration:
    """Move the marker up a vertical line and measure sigma_RGB and sigma_d.

    Parameters
    ----------
    robot, camera
        The rig; ``joint`` is its translational joint (m).
    detector : MarkerDetector
        Knows the marker's dictionary and size.
    marker_id : int
        The end-effector marker.
    steps, step : int, float
        Positions along the line and the distance between them (m); the first move
        goes the same way, so the joint's backlash is taken up before measuring.
    frames_per_step : int
        Frames read at each position.

    Raises
    ------
    PerceptionError
        When the marker is not seen in enough frames, or no table plane is found.
    """
    robot.move_joints({joint: step})            # take up the backlash in the + direction
    first = camera.read()
    cloud = organized_cloud(first, stride=2)
    plane = segment_supporting_plane(cloud.valid_points())
    points = cloud.valid_points()[plane.inliers]
    sigma_d = sigma_depth_from_plane(points, plane.normal, plane.offset)
    positions, moved = [], step
    try:
        for index in range(steps):
            if index:
                robot.move_joints({joint: step})
                moved += step
            for _ in range(frames_per_step):
                seen = detector.measure(camera.read()).markers.get(marker_id)
                if seen is not None:
                    positions.append(seen.position_rgb)
    finally:
        robot.move_joints({joint: -moved})      # back to where it started
    if len(positions) < max(5, steps // 2):
        raise PerceptionError(f"marker {marker_id} seen in only {len(positions)} of "
                              f"{steps * frames_per_step} frames along the line")
    positions = np.array(positions)
    sigma_rgb = sigma_rgb_from_line(positions)
    marker_z = float(positions[:, 2].mean())
    plane_z = float(points[:, 2].mean())
    size = detector.sizes.get(marker_id, detector.size)
    k = camera.intrinsics
    # Each is measured at one depth; the model carries them to other depths.
    noise = MarkerNoise.calibrated(sigma_rgb, marker_z, sigma_d, plane_z, k.fx, size)
    return NoiseCalibration(sigma_rgb, sigma_d, marker_z, plane_z, positions, noise)
