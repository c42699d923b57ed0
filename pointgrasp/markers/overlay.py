"""Overlays of measured markers over the colour image: outline, axes, fused depth."""

from __future__ import annotations

import cv2
import numpy as np

from drivers.frames import RGBDFrame
from pointgrasp.markers.detection import MarkerFrame


def draw_markers(frame: RGBDFrame, markers: MarkerFrame, axis_length: float = 0.03) -> np.ndarray:
    """The colour image with each measured marker's outline, axes and fused depth, (H, W, 3).

    Fused markers are outlined in green, RGB-only ones in orange; rejected ids are
    listed in red at the top left.
    """
    image = frame.color.copy()
    k = frame.intrinsics
    for marker in markers.markers.values():
        color = (40, 200, 60) if marker.status == "fused" else (255, 150, 0)
        cv2.polylines(image, [np.rint(marker.corners).astype(np.int32)], True, color, 2)
        ends = k.project((marker.position_rgb[:, None] + marker.rotation * axis_length).T)
        origin = k.project(marker.position_rgb[None])[0]
        for end, axis_color in zip(ends, ((255, 0, 0), (0, 255, 0), (0, 0, 255)), strict=True):
            cv2.line(image, tuple(np.rint(origin).astype(int)), tuple(np.rint(end).astype(int)),
                     axis_color, 2)
        label = f"{marker.id}: z {marker.position[2]:.3f} m"
        if marker.depth_z is None:
            label += " (rgb only)"
        corner = np.rint(marker.corners[0]).astype(int)
        cv2.putText(image, label, (int(corner[0]), int(corner[1]) - 6), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, color, 1, cv2.LINE_AA)
    for row, (marker_id, reason) in enumerate(markers.rejected):
        cv2.putText(image, f"marker {marker_id} rejected: {reason}", (8, 18 + 18 * row),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 40, 40), 1, cv2.LINE_AA)
    return image
