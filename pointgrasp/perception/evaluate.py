"""Scoring perception against synthetic ground truth (drivers.synthetic)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pointgrasp.perception.scene import Scene


@dataclass(frozen=True)
class ObjectScore:
    """How one true object was detected.

    Attributes
    ----------
    kind : str
        "box" or "cylinder".
    found : bool
        A detected box centre lies within ``match_distance`` of the true centre.
    center_error : float
        Distance of the matched centre from the truth (m); NaN when not found.
    width_error : float
        Grasp width minus the true extent along the closing direction (m).
    yaw_error_deg : float
        Angle between the grasp vector and the nearest true box side,
        modulo 90 degrees; NaN for cylinders and misses.
    """

    kind: str
    found: bool
    center_error: float
    width_error: float
    yaw_error_deg: float


def score_scene(scene: Scene, truth: dict, match_distance: float = 0.03) -> list[ObjectScore]:
    """Match detected objects to the true ones (nearest centre) and measure the errors.

    Parameters
    ----------
    scene : Scene
    truth : dict
        :meth:`drivers.synthetic.TabletopScene.truth` of the rendered scene.
    """
    centers = np.array([o.box.center for o in scene.objects]).reshape(-1, 3)
    scores = []
    for true in truth["objects"]:
        center = np.asarray(true["center"])
        if len(centers) == 0:
            scores.append(ObjectScore(true["kind"], False, np.nan, np.nan, np.nan))
            continue
        distances = np.linalg.norm(centers - center, axis=1)
        best = int(np.argmin(distances))
        if distances[best] > match_distance:
            scores.append(ObjectScore(true["kind"], False, np.nan, np.nan, np.nan))
            continue
        grasp = scene.objects[best].grasp
        rotation = np.asarray(true["rotation"])          # columns: object x, y, z
        closing = grasp.closing
        if true["kind"] == "cylinder":
            true_width, yaw_error = true["size"][0], np.nan
        else:
            along = np.abs(rotation[:, :2].T @ closing)      # |cos| to object x and y
            true_width = true["size"][int(np.argmax(along))]
            cos_yaw = np.max(np.abs(rotation[:, :2].T @ grasp.direction))
            yaw_error = float(np.degrees(np.arccos(np.clip(cos_yaw, -1, 1))))
        scores.append(ObjectScore(true["kind"], True, float(distances[best]),
                                  float(grasp.width - true_width), yaw_error))
    return scores
