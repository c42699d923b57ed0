"""Overlays of what perception found, drawn over the colour image (like paper 002, Fig. 4)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from drivers.files import write_atomically
from drivers.frames import Intrinsics, RGBDFrame
from pointgrasp.perception.scene import Scene

# Edges of a box between the corner indices of Box.corners() (bits: x, y, z).
_BOX_EDGES = [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7),
              (0, 4), (1, 5), (2, 6), (3, 7)]
_PALETTE = np.array([(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200),
                     (245, 130, 48), (145, 30, 180), (70, 240, 240), (240, 50, 230),
                     (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40)],
                    dtype=np.uint8)


def _pixels(points: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    return np.rint(intrinsics.project(points)).astype(np.int32)


def _upsample(grid: np.ndarray, stride: int, shape: tuple[int, int]) -> np.ndarray:
    """A grid image (every ``stride``-th pixel) blown up to the full image ``shape``."""
    return np.repeat(np.repeat(grid, stride, axis=0), stride, axis=1)[:shape[0], :shape[1]]


def draw_overlay(frame: RGBDFrame, scene: Scene) -> np.ndarray:
    """The colour image with the table tinted, objects coloured, boxes and grasps drawn.

    Returns
    -------
    ndarray, shape (H, W, 3), uint8
        RGB image.
    """
    k = frame.intrinsics
    image = frame.color.copy()
    stride = scene.cloud.stride
    tint = np.zeros_like(image)
    weight = np.zeros(image.shape[:2], np.float32)
    table = _upsample(scene.plane_mask(), stride, image.shape[:2])
    tint[table] = (40, 90, 255)
    weight[table] = 0.25
    labels = _upsample(scene.object_labels(), stride, image.shape[:2])
    for index in range(len(scene.objects)):
        mask = labels == index
        tint[mask] = _PALETTE[index % len(_PALETTE)]
        weight[mask] = 0.45
    image = (image * (1 - weight[..., None]) + tint * weight[..., None]).astype(np.uint8)
    for index, obj in enumerate(scene.objects):
        color = tuple(int(c) for c in _PALETTE[index % len(_PALETTE)])
        corners = _pixels(obj.box.corners(), k)
        for a, b in _BOX_EDGES:
            cv2.line(image, tuple(corners[a]), tuple(corners[b]), color, 2, cv2.LINE_AA)
        grasp = obj.grasp
        half = grasp.closing * grasp.width / 2
        fingers = _pixels(np.stack([grasp.position - half, grasp.position + half]), k)
        finger_color = (255, 255, 255) if grasp.feasible else (255, 0, 0)
        cv2.line(image, tuple(fingers[0]), tuple(fingers[1]), finger_color, 2, cv2.LINE_AA)
        for point in fingers:
            cv2.circle(image, tuple(point), 4, finger_color, -1, cv2.LINE_AA)
        label_at = tuple(_pixels(grasp.position[None], k)[0] + np.array([6, -6]))
        cv2.putText(image, f"{index}: {grasp.width * 1000:.0f} mm", label_at,
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(image, f"{index}: {grasp.width * 1000:.0f} mm", label_at,
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return image


def write_overlay(path: str | Path, frame: RGBDFrame, scene: Scene) -> Path:
    """Draw the overlay of ``scene`` and write it as a PNG."""
    return write_image(path, draw_overlay(frame, scene))


def write_image(path: str | Path, image_rgb: np.ndarray) -> Path:
    """Write an RGB image (H, W, 3) uint8 as a PNG atomically, creating the folder."""
    path = Path(path)
    ok, png = cv2.imencode(".png", cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise OSError(f"could not encode {path}")
    write_atomically(path, png.tobytes())
    return path

