"""Objects standing on a table, and random arrangements of them.

Shared by the ray-cast scenes of :mod:`drivers.synthetic` and the MuJoCo world of
:mod:`drivers.sim`. Each draws its objects from its own distribution (absolute
sizes there, sizes fitted to the rig's gripper here) and places them with
:func:`scatter`, which keeps footprints apart.

Frame: ``table`` has its origin on the table top, z up (the simulator's robot
frame R is one such frame).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

CLEARANCE_M = 0.03       # free gap kept between the footprint circles of placed things

Footprint = tuple[np.ndarray, float]
"""A placed thing: centre (2,) in the table frame (m) and the radius of its footprint circle."""


@dataclass(frozen=True)
class SceneObject:
    """A box or an upright cylinder standing on the table.

    Attributes
    ----------
    shape : {"box", "cylinder"}
    xy : tuple of float
        Centre of the footprint in the table frame (m).
    size : tuple of float
        Box: extents along its own x, y, z (m). Cylinder: (diameter, diameter, height).
    yaw : float
        Rotation about the table normal (rad).
    color : tuple of int
        Base RGB colour in :mod:`drivers.synthetic` (the simulator colours objects by index).
    base_z : float
        Height of the bottom face above the table (m), for stacked objects in
        :mod:`drivers.synthetic` (the simulator drops every object onto the table).
    """

    shape: str
    xy: tuple[float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0
    color: tuple[int, int, int] = (200, 60, 40)
    base_z: float = 0.0

    def __post_init__(self):
        if len(self.xy) != 2 or len(self.size) != 3:
            raise ValueError(f"a SceneObject takes xy (2 values) before size (3 values), got "
                             f"xy={self.xy}, size={self.size}")

    @property
    def center_table(self) -> np.ndarray:
        """Centroid in the table frame (m), shape (3,)."""
        return np.array([self.xy[0], self.xy[1], self.base_z + self.size[2] / 2])

    @property
    def R_table_object(self) -> np.ndarray:
        """Object axes in the table frame, shape (3, 3).

        Written out rather than ``Rotation.from_euler("z", yaw)``, whose last bits differ
        and would change the ground truth that :mod:`drivers.synthetic` has always written.
        """
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    @property
    def footprint_radius(self) -> float:
        """Radius of the circle around the footprint (m)."""
        return float(np.hypot(self.size[0], self.size[1]) / 2)


def free_spot(rng: np.random.Generator, draw_xy: Callable[[np.random.Generator], np.ndarray],
              radius: float, placed: list[Footprint], tries: int) -> np.ndarray | None:
    """A spot clear of everything ``placed``, drawn up to ``tries`` times; it joins ``placed``.

    Parameters
    ----------
    draw_xy : callable
        Draws one candidate centre (2,) in the table frame (m).
    radius : float
        Footprint radius of the thing to place (m).

    Returns
    -------
    ndarray, shape (2,), or None
        The centre found, or None when every try collided.
    """
    for _ in range(tries):
        xy = draw_xy(rng)
        if all(np.linalg.norm(xy - p) > radius + q + CLEARANCE_M for p, q in placed):
            placed.append((xy, radius))
            return xy
    return None


def _at(obj: SceneObject, xy: tuple[float, float], index: int) -> SceneObject:
    return replace(obj, xy=xy)


def scatter(rng: np.random.Generator, n: int,
            draw_object: Callable[[np.random.Generator], SceneObject],
            draw_xy: Callable[[np.random.Generator], np.ndarray], placed: list[Footprint], *,
            draws: int, spot_tries: int,
            place: Callable[[SceneObject, tuple[float, float], int], SceneObject] = _at,
            ) -> list[SceneObject]:
    """Up to ``n`` random objects on the table, their footprints apart.

    Draws an object (``draw_object``, its ``xy`` ignored) up to ``draws`` times and
    looks for a free spot for each (:func:`free_spot`, ``spot_tries`` tries); an
    object without one is dropped. Stops once ``n`` are placed.

    Parameters
    ----------
    placed : list of Footprint
        What is on the table already; the new objects join it.
    place : callable
        ``place(obj, xy, index)`` gives the object as placed at ``xy`` (m), the
        ``index``-th of this call (default: ``obj`` moved to ``xy``).
    """
    objects: list[SceneObject] = []
    for _ in range(draws):
        if len(objects) == n:
            break
        obj = draw_object(rng)
        xy = free_spot(rng, draw_xy, obj.footprint_radius, placed, spot_tries)
        if xy is not None:
            objects.append(place(obj, (float(xy[0]), float(xy[1])), len(objects)))
    return objects
