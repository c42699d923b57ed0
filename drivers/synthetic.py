"""Synthetic tabletop RGB-D frames with known ground truth.

A small ray caster renders a finite table (with a floor below it) carrying
boxes and upright cylinders (:class:`~drivers.scene.SceneObject`, the simulator's
too), seen by a pinhole RGB-D camera. The depth model
imitates a structured-light sensor such as the Orbbec Astra S: noise that
grows with distance (Nguyen et al. 2012, sigma_z = 1.2 mm + 1.9 mm (z - 0.4 m)^2),
disparity quantisation, holes at depth edges, random drop-outs and an
optional RGB-depth misregistration. The colour image is shaded, noisy and
slightly blurred.

Ground truth (plane, object boxes) is returned beside the frame, never
inside it: perception sees only the :class:`~drivers.frames.RGBDFrame`.

Frames: ``table`` has its origin on the table top, z up; ``cam`` is the
camera's optical frame (x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from drivers.frames import Intrinsics, RGBDFrame
from drivers.scene import SceneObject, scatter

ASTRA_INTRINSICS = Intrinsics.from_fov(640, 480, 60.0)
ASTRA_RANGE_M = (0.35, 2.5)


@dataclass(frozen=True)
class DepthNoise:
    """Depth sensor model (all lengths in m).

    ``sigma_z = sigma_0 + sigma_quadratic * (z - z_ref)^2`` per pixel, then
    quantisation of the disparity ``f b / z`` to ``1 / subpixel`` px.
    """

    sigma_0: float = 0.0012
    sigma_quadratic: float = 0.0019
    z_ref: float = 0.4
    baseline: float = 0.075
    disparity_subpixel: float = 8.0
    edge_jump: float = 0.02
    edge_hole_probability: float = 0.5
    dropout_probability: float = 0.002
    misregistration_px: tuple[int, int] = (0, 0)
    z_range: tuple[float, float] = ASTRA_RANGE_M

    def sigma(self, z: np.ndarray) -> np.ndarray:
        """Standard deviation of a depth reading at depth ``z`` (m)."""
        return self.sigma_0 + self.sigma_quadratic * (np.asarray(z) - self.z_ref) ** 2


NOISELESS = DepthNoise(sigma_0=0.0, sigma_quadratic=0.0, disparity_subpixel=0.0,
                       edge_hole_probability=0.0, dropout_probability=0.0)


@dataclass
class TabletopScene:
    """A table with objects, seen from a camera pose.

    Parameters
    ----------
    T_cam_table : ndarray, shape (4, 4)
        Maps table-frame points into the camera frame.
    objects : list of SceneObject
    table_size : tuple of float
        Table top extents along table x and y (m), centred on the origin.
    floor_depth : float
        Distance of the floor below the table top (m).
    """

    T_cam_table: np.ndarray
    objects: list[SceneObject] = field(default_factory=list)
    table_size: tuple[float, float] = (1.2, 0.9)
    floor_depth: float = 0.75
    table_color: tuple[int, int, int] = (170, 140, 110)
    floor_color: tuple[int, int, int] = (90, 90, 100)

    def truth(self) -> dict:
        """Ground truth in the camera frame (m), JSON-serialisable.

        ``plane`` follows the perception contract: ``normal . p + offset = 0``
        with the normal pointing toward the camera. Each object gives its
        box centroid, size, rotation ``R_cam_object`` (columns: object x, y, z)
        and yaw in the table frame.
        """
        R, t = self.T_cam_table[:3, :3], self.T_cam_table[:3, 3]
        normal = R[:, 2]
        offset = -float(normal @ t)
        if offset < 0:
            normal, offset = -normal, -offset
        objects = []
        for obj in self.objects:
            objects.append({
                "kind": obj.shape,
                "center": (R @ obj.center_table + t).tolist(),
                "size": list(obj.size),
                "rotation": (R @ obj.R_table_object).tolist(),
                "yaw_table_deg": float(np.degrees(obj.yaw)),
                "base_z": obj.base_z,
            })
        return {"plane": {"normal": normal.tolist(), "offset": offset},
                "T_cam_table": self.T_cam_table.tolist(), "objects": objects}


def look_at(eye_table: np.ndarray, target_table: np.ndarray) -> np.ndarray:
    """Camera pose ``T_cam_table`` for a camera at ``eye`` looking at ``target``.

    Parameters
    ----------
    eye_table, target_table : array_like, shape (3,)
        Points in the table frame (m); the view must not be straight down.
    """
    eye, target = np.asarray(eye_table, float), np.asarray(target_table, float)
    z_cam = target - eye
    z_cam /= np.linalg.norm(z_cam)
    x_cam = np.cross(z_cam, [0.0, 0.0, 1.0])
    x_cam /= np.linalg.norm(x_cam)
    y_cam = np.cross(z_cam, x_cam)
    T_table_cam = np.eye(4)
    T_table_cam[:3, :3] = np.stack([x_cam, y_cam, z_cam], axis=1)
    T_table_cam[:3, 3] = eye
    return np.linalg.inv(T_table_cam)


def _intersect_box(o, d, obj: SceneObject):
    """Ray parameters and table-frame normals where rays hit a box (inf = miss)."""
    R = obj.R_table_object
    lo = (o - obj.center_table) @ R          # ray origin in the box frame
    ld = d @ R
    half = np.asarray(obj.size) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - lo) / ld
        t2 = (half - lo) / ld
    t_near = np.minimum(t1, t2)
    t_far = np.maximum(t1, t2)
    t_near = np.where(np.isnan(t_near), -np.inf, t_near)
    t_far = np.where(np.isnan(t_far), np.inf, t_far)
    t_enter = t_near.max(axis=1)
    t_exit = t_far.min(axis=1)
    hit = (t_exit >= t_enter) & (t_enter > 0)
    axis = t_near.argmax(axis=1)
    normal_local = np.zeros_like(ld)
    rows = np.arange(len(ld))
    normal_local[rows, axis] = -np.sign(ld[rows, axis])
    return np.where(hit, t_enter, np.inf), normal_local @ R.T


def _intersect_cylinder(o, d, obj: SceneObject):
    radius, height = obj.size[0] / 2, obj.size[2]
    cx, cy = obj.xy
    ox, oy, oz = o[:, 0] - cx, o[:, 1] - cy, o[:, 2] - obj.base_z
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    a = dx**2 + dy**2
    b = 2 * (ox * dx + oy * dy)
    c = ox**2 + oy**2 - radius**2
    disc = b**2 - 4 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / (2 * a)
        z_side = oz + t_side * dz
        side_ok = (disc >= 0) & (t_side > 0) & (z_side >= 0) & (z_side <= height)
        t_cap = (height - oz) / dz
        rx, ry = ox + t_cap * dx, oy + t_cap * dy
        cap_ok = (t_cap > 0) & (rx**2 + ry**2 <= radius**2)
    t_side = np.where(side_ok, t_side, np.inf)
    t_cap = np.where(cap_ok, t_cap, np.inf)
    use_cap = t_cap < t_side
    t = np.minimum(t_side, t_cap)
    with np.errstate(invalid="ignore"):
        n_side = np.stack([ox + t_side * dx, oy + t_side * dy, np.zeros_like(ox)], axis=1)
        n_side /= np.maximum(np.linalg.norm(n_side, axis=1, keepdims=True), 1e-12)
    normal = np.where(use_cap[:, None], np.array([0.0, 0.0, 1.0]), n_side)
    return t, normal


def render(scene: TabletopScene, intrinsics: Intrinsics = ASTRA_INTRINSICS,
           noise: DepthNoise = DepthNoise(), rng: np.random.Generator | None = None,
           frame_id: str = "0", timestamp: float = 0.0) -> RGBDFrame:
    """Render one RGB-D frame of ``scene``.

    Returns
    -------
    RGBDFrame
        Colour (H, W, 3) uint8 and depth (H, W) float32 metres registered to it.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    k = intrinsics
    v, u = np.mgrid[0:k.height, 0:k.width]
    d_cam = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    T_table_cam = np.linalg.inv(scene.T_cam_table)
    R, eye = T_table_cam[:3, :3], T_table_cam[:3, 3]
    d = d_cam @ R.T                         # ray directions in the table frame; t = depth z
    o = np.broadcast_to(eye, d.shape)
    n_pix = len(d)

    # Table top (finite) and the floor below it.
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = -eye[2] / d[:, 2]
        t_floor = (-scene.floor_depth - eye[2]) / d[:, 2]
    hit_xy = eye[:2] + t_table[:, None] * d[:, :2]
    on_table = (t_table > 0) & (np.abs(hit_xy[:, 0]) <= scene.table_size[0] / 2) & \
               (np.abs(hit_xy[:, 1]) <= scene.table_size[1] / 2)
    t_best = np.where(on_table, t_table, np.where(t_floor > 0, t_floor, np.inf))
    label = np.where(on_table, 0, -1)
    normals = np.tile([0.0, 0.0, 1.0], (n_pix, 1))
    for index, obj in enumerate(scene.objects, start=1):
        if obj.shape == "box":
            t, n = _intersect_box(o, d, obj)
        elif obj.shape == "cylinder":
            t, n = _intersect_cylinder(o, d, obj)
        else:
            raise ValueError(f"unknown object shape {obj.shape!r}")
        closer = t < t_best
        t_best = np.where(closer, t, t_best)
        label = np.where(closer, index, label)
        normals[closer] = n[closer]

    depth_true = np.where(np.isfinite(t_best), t_best, 0.0).reshape(k.height, k.width)
    color = _shade(scene, label, normals, d, k, rng)
    depth = apply_depth_noise(depth_true, noise, k, rng)
    return RGBDFrame(color, depth, k, timestamp, frame_id)


def _shade(scene, label, normals, d, k, rng) -> np.ndarray:
    palette = np.array([scene.floor_color, scene.table_color] +
                       [obj.color for obj in scene.objects], dtype=float)
    base = palette[label + 1]
    light = np.array([0.3, -0.4, 0.87])
    light /= np.linalg.norm(light)
    lambert = np.clip(normals @ light, 0.0, 1.0)
    color = base * (0.45 + 0.55 * lambert)[:, None]
    color = color.reshape(k.height, k.width, 3)
    color = cv2.GaussianBlur(color, (3, 3), 0.7)
    color += rng.normal(0.0, 3.0, color.shape)
    return np.clip(np.rint(color), 0, 255).astype(np.uint8)


def apply_depth_noise(depth_true: np.ndarray, noise: DepthNoise, k: Intrinsics,
                      rng: np.random.Generator) -> np.ndarray:
    """A depth sensor's reading of the true depth ``depth_true`` (H, W) float32 m.

    Noise growing with depth, disparity quantisation, holes at depth edges and
    dropouts, readings outside the range removed (0), then the misregistration shift.
    """
    z = depth_true.copy()
    valid = (z >= noise.z_range[0]) & (z <= noise.z_range[1])
    z = z + rng.normal(size=z.shape) * noise.sigma(z)
    if noise.disparity_subpixel > 0:
        fb = k.fx * noise.baseline
        with np.errstate(divide="ignore"):
            disparity = np.round(fb / z * noise.disparity_subpixel) / noise.disparity_subpixel
            z = fb / disparity
    # Holes where the true depth jumps between neighbours (the projector's shadow, mixed pixels).
    jump = np.zeros(z.shape, bool)
    jump[:, 1:] |= np.abs(np.diff(depth_true, axis=1)) > noise.edge_jump
    jump[1:, :] |= np.abs(np.diff(depth_true, axis=0)) > noise.edge_jump
    jump = cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    holes = jump & (rng.random(z.shape) < noise.edge_hole_probability)
    holes |= rng.random(z.shape) < noise.dropout_probability
    z = np.where(valid & ~holes & np.isfinite(z), z, 0.0)
    dx, dy = noise.misregistration_px
    if dx or dy:
        z = np.roll(z, (dy, dx), axis=(0, 1))
    return z.astype(np.float32)


BOX_COLORS = [(200, 60, 40), (40, 120, 200), (230, 200, 40), (60, 170, 80),
              (150, 70, 160), (240, 130, 30), (30, 160, 160), (200, 200, 200)]


def _tabletop_object(rng: np.random.Generator, cylinders: bool) -> SceneObject:
    """A box or (if ``cylinders``) sometimes a cylinder of random size, not yet placed."""
    if cylinders and rng.random() < 0.35:
        diameter = float(rng.uniform(0.05, 0.09))
        return SceneObject("cylinder", (0.0, 0.0),
                           (diameter, diameter, float(rng.uniform(0.06, 0.15))))
    size = (rng.uniform(0.04, 0.12), rng.uniform(0.05, 0.18), rng.uniform(0.03, 0.14))
    return SceneObject("box", (0.0, 0.0), tuple(float(s) for s in size))


def random_tabletop(rng: np.random.Generator, n_objects: int = 4,
                    cylinders: bool = True) -> TabletopScene:
    """A random table scene: camera 0.55-0.8 m above the table, looking down 40-60 degrees.

    Objects stand apart (at least 3 cm between footprints) inside the camera's
    view of the table; up to 500 objects are drawn to place ``n_objects``.
    """
    height = rng.uniform(0.55, 0.8)
    tilt = np.radians(rng.uniform(40.0, 60.0))          # depression angle below horizontal
    distance = height / np.tan(tilt)
    azimuth = rng.uniform(-0.4, 0.4)
    eye = np.array([-distance * np.sin(azimuth), -distance * np.cos(azimuth), height])
    target = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), 0.0])
    T_cam_table = look_at(eye, target)

    def place(obj: SceneObject, xy: tuple[float, float], index: int) -> SceneObject:
        return replace(obj, xy=xy, yaw=float(rng.uniform(0, np.pi)),
                       color=BOX_COLORS[index % len(BOX_COLORS)])

    objects = scatter(rng, n_objects, lambda r: _tabletop_object(r, cylinders),
                      lambda r: r.uniform(-0.17, 0.17, 2), [], draws=500, spot_tries=1,
                      place=place)
    return TabletopScene(T_cam_table, objects)
