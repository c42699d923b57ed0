"""The MuJoCo world of a simulated rig: table, objects, markers, the arm and its gripper.

The world frame is the robot frame R of the rig file (z up along the first axis,
origin where it meets the table's nominal plane). The model is generated from a
:class:`~drivers.rigs.spec.RigSpec`; ArUco markers are textures made with OpenCV.
Rendering is offscreen (``MUJOCO_GL=egl`` unless set otherwise), colour and the
z-buffer read back from one pass.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import cv2
import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from drivers.rigs import TARGET_MARKER_SIZE, TARGET_MARKERS_MAX, RigSpec
from drivers.scene import Footprint, SceneObject, free_spot, scatter
from drivers.sim.profile import RigErrors

TIMESTEP_S = 0.002
TABLE_COLOR = (0.62, 0.52, 0.42)
OBJECT_COLORS = [(0.80, 0.25, 0.18), (0.18, 0.45, 0.80), (0.90, 0.78, 0.15),
                 (0.25, 0.65, 0.30), (0.60, 0.28, 0.65), (0.95, 0.50, 0.12)]
MARKER_BORDER_CELLS = 1      # white quiet zone around the black border, in marker cells
SPOT_TRIES = 200             # random spots tried for each object or marker of a layout


@dataclass(frozen=True)
class TargetMarker:
    """An ArUco marker lying on the table (a target for servoing or placing)."""

    id: int
    xy: tuple[float, float]
    yaw: float = 0.0
    size: float = TARGET_MARKER_SIZE


SIZE_CLASSES = {"small": (0.30, 0.45), "medium": (0.45, 0.62), "large": (0.62, 0.78)}
"""Graspable width of objects as fractions of the gripper's opening, per size class."""


def random_object(rng: np.random.Generator, rig: RigSpec,
                  size_class: str | None = None) -> SceneObject:
    """A random box or cylinder whose narrow side fits the gripper, not yet placed."""
    size_class = size_class or str(rng.choice(list(SIZE_CLASSES)))
    low, high = SIZE_CLASSES[size_class]
    width = rng.uniform(low, high) * rig.gripper_max_width
    height = rng.uniform(0.5, 1.0) * rig.finger_length * 1.6
    if rng.random() < 0.35:
        return SceneObject("cylinder", (0.0, 0.0), (width, width, height))
    length = rng.uniform(1.0, 1.6) * width
    return SceneObject("box", (0.0, 0.0), (width, length, height), float(rng.uniform(0, np.pi)))


def random_layout(rng: np.random.Generator, rig: RigSpec, n_objects: int, n_targets: int,
                  ) -> tuple[list[SceneObject], list[TargetMarker]]:
    """Objects and target markers at random, apart, inside the rig's workspace.

    Each object is drawn once and dropped when :data:`SPOT_TRIES` spots all collide;
    the markers are placed after the objects, clear of them.
    """
    if n_targets > TARGET_MARKERS_MAX:
        raise ValueError(f"at most {TARGET_MARKERS_MAX} target markers, got {n_targets}")

    def workspace_xy(r: np.random.Generator) -> np.ndarray:
        radius = r.uniform(*rig.workspace_radius)
        angle = r.uniform(*rig.workspace_angle)
        return np.array([radius * math.cos(angle), radius * math.sin(angle)])

    placed: list[Footprint] = []
    objects = scatter(rng, n_objects, lambda r: random_object(r, rig), workspace_xy, placed,
                      draws=n_objects, spot_tries=SPOT_TRIES)
    targets: list[TargetMarker] = []
    for k in range(n_targets):
        xy = free_spot(rng, workspace_xy, TARGET_MARKER_SIZE * 0.75, placed, SPOT_TRIES)
        if xy is not None:
            targets.append(TargetMarker(rig.marker.id + 1 + k, (float(xy[0]), float(xy[1])),
                                        float(rng.uniform(0, 2 * np.pi))))
    return objects, targets


def marker_texture(dictionary: str, marker_id: int, cell_px: int = 24) -> np.ndarray:
    """ArUco marker image with a white quiet zone, shape (S, S, 3), uint8 RGB."""
    aruco = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    cells = aruco.markerSize + 2
    image = cv2.aruco.generateImageMarker(aruco, marker_id, cells * cell_px)
    pad = MARKER_BORDER_CELLS * cell_px
    image = cv2.copyMakeBorder(image, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    return np.repeat(image[:, :, None], 3, axis=2)


def marker_sheet_size(dictionary: str, size: float) -> float:
    """Side (m) of the sheet carrying a marker of black-square side ``size`` (m)."""
    cells = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)).markerSize + 2
    return size * (cells + 2 * MARKER_BORDER_CELLS) / cells


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image[:, :, ::-1])
    assert ok
    return data.tobytes()


def _quat_z(angle: float) -> str:
    """MJCF quaternion (w, x, y, z) of a turn by ``angle`` (rad) about z, 9 decimals."""
    quat = Rotation.from_euler("z", angle).as_quat(scalar_first=True)
    return " ".join(f"{v:.9f}" for v in quat)


def _fmt(values) -> str:
    return " ".join(f"{v:.9g}" for v in values)


def table_rotation(errors: RigErrors) -> Rotation:
    """``R_robot_table``: the tilt of the table top against the robot frame."""
    axis = np.array([math.cos(errors.table_tilt_axis), math.sin(errors.table_tilt_axis), 0.0])
    return Rotation.from_rotvec(axis * errors.table_tilt)


def table_normal(errors: RigErrors) -> np.ndarray:
    """Unit normal (up) of the table top in the robot frame, shape (3,)."""
    return table_rotation(errors).as_matrix()[:, 2]


def lying_quat(errors: RigErrors, yaw: float) -> np.ndarray:
    """MuJoCo quaternion (w, x, y, z) of a sheet lying on the table turned by ``yaw`` (rad)."""
    R_robot_sheet = table_rotation(errors) * Rotation.from_euler("z", yaw)
    return R_robot_sheet.as_quat(canonical=True, scalar_first=True)


def table_point(rig: RigSpec, errors: RigErrors, xy: tuple[float, float]) -> np.ndarray:
    """Point of the (tilted) table top above or below robot-frame ``xy`` (m), shape (3,)."""
    normal = table_normal(errors)
    center = np.array([sum(rig.workspace_radius) / 2, 0.0, 0.0])
    p = np.array([xy[0], xy[1], 0.0])
    p[2] = -normal[:2] @ (p[:2] - center[:2]) / normal[2]
    return p


class ModelBuilder:
    """Writes the MJCF of one rig with its objects and markers; ``assets`` holds the textures."""

    def __init__(self, rig: RigSpec, errors: RigErrors, objects: list[SceneObject],
                 targets: list[TargetMarker], render_size: tuple[int, int]):
        self.rig, self.errors, self.objects, self.targets = rig, errors, objects, targets
        self.render_size = render_size
        self.assets: dict[str, bytes] = {}
        self.materials: list[str] = []

    def marker_material(self, marker_id: int) -> str:
        name = f"aruco{marker_id}"
        if f"{name}.png" not in self.assets:
            self.assets[f"{name}.png"] = _png(marker_texture(self.rig.marker.dictionary, marker_id))
            self.materials.append(
                f'<texture name="{name}" type="2d" file="{name}.png"/>'
                f'<material name="{name}" texture="{name}" specular="0" shininess="0"/>')
        return name

    def xml(self) -> str:
        rig = self.rig
        arm = self.scara() if rig.kind == "scara" else self.dobot()
        table = self.table()
        scene = "\n".join(self.scene_objects())
        width, height = self.render_size
        cam = rig.camera
        fovy = 2 * math.degrees(math.atan((height / 2) / (cam.focal_px * self.errors.focal_scale)))
        actuators = "\n".join(self.actuators())
        return f"""
<mujoco model="{rig.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP_S}" integrator="implicitfast" cone="elliptic" impratio="10"
          noslip_iterations="4"/>
  <visual>
    <global offwidth="{width}" offheight="{height}"/>
    <quality offsamples="0" shadowsize="0"/>
    <map znear="0.01" zfar="20"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
  </visual>
  <default>
    <geom friction="1.0 0.01 0.001" solref="0.004 1"/>
    <default class="arm"><geom rgba="0.55 0.57 0.6 1" contype="0" conaffinity="0"/></default>
    <default class="finger"><geom friction="1.4 0.02 0.002" condim="6" rgba="0.2 0.2 0.22 1"/>
    </default>
  </default>
  <asset>
    {''.join(self.materials)}
  </asset>
  <worldbody>
    <light pos="0.3 0 2.5" dir="0 0 -1" diffuse="0.55 0.55 0.55" specular="0 0 0"/>
    <camera name="rgbd" pos="0 0 1" fovy="{fovy:.9f}"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="4 4 0.1" rgba="0.35 0.35 0.4 1"/>
    {table}
    {scene}
    {arm}
  </worldbody>
  <equality>
    <!-- the fingers are geared together, as in a parallel gripper: an object held between
         them cannot slide along the closing direction -->
    <joint joint1="finger_left" joint2="finger_right"/>
  </equality>
  <actuator>
    {actuators}
  </actuator>
</mujoco>"""

    def table(self) -> str:
        rig = self.rig
        r_mid = sum(rig.workspace_radius) / 2
        center = np.array([r_mid, 0.0, 0.0])
        quat = table_rotation(self.errors).as_quat(canonical=True, scalar_first=True)
        # The table turns about the workspace centre, so the tilt does not move that point.
        half = (0.55, 0.6, 0.02)
        return (f'<body name="table" pos="{_fmt(center)}" quat="{_fmt(quat)}">'
                f'<geom name="table_top" type="box" pos="0 0 {-half[2]}" size="{_fmt(half)}" '
                f'rgba="{_fmt(TABLE_COLOR)} 1"/></body>')

    def table_point(self, xy: tuple[float, float]) -> np.ndarray:
        return table_point(self.rig, self.errors, xy)

    def scene_objects(self) -> list[str]:
        out = []
        for k, obj in enumerate(self.objects):
            base = self.table_point(obj.xy)
            pos = base + np.array([0.0, 0.0, obj.size[2] / 2 + 0.001])
            color = OBJECT_COLORS[k % len(OBJECT_COLORS)]
            if obj.shape == "box":
                geom = f'type="box" size="{_fmt(np.array(obj.size) / 2)}"'
            else:
                geom = f'type="cylinder" size="{obj.size[0] / 2:.9g} {obj.size[2] / 2:.9g}"'
            out.append(f'<body name="object{k}" pos="{_fmt(pos)}" quat="{_quat_z(obj.yaw)}">'
                       f'<freejoint/><geom name="object{k}" {geom} density="300" '
                       f'rgba="{_fmt(color)} 1"/></body>')
        for marker in self.targets:
            # printed with the arm's marker, so off nominal by the same scale
            sheet = marker_sheet_size(self.rig.marker.dictionary,
                                      marker.size * self.errors.marker_scale) / 2
            pos = self.table_point(marker.xy) + np.array([0.0, 0.0, 0.0002])
            quat = lying_quat(self.errors, marker.yaw)
            out.append(f'<body name="target{marker.id}" pos="{_fmt(pos)}" quat="{_fmt(quat)}">'
                       f'<geom name="target{marker.id}" type="box" size="{sheet:.9g} {sheet:.9g} '
                       f'0.0002" material="{self.marker_material(marker.id)}" contype="0" '
                       f'conaffinity="0"/></body>')
        return out

    def end_marker(self, pos: np.ndarray) -> str:
        """The end-effector marker sheet, its printed size off nominal by the rig's error."""
        size = self.rig.marker.size * self.errors.marker_scale
        sheet = marker_sheet_size(self.rig.marker.dictionary, size) / 2
        return (f'<geom name="end_marker" class="arm" type="box" pos="{_fmt(pos)}" '
                f'size="{sheet:.9g} {sheet:.9g} 0.0005" rgba="1 1 1 1" '
                f'material="{self.marker_material(self.rig.marker.id)}"/>'
                f'<site name="end_marker" pos="{_fmt(pos + [0, 0, 0.0005])}" size="0.002"/>')

    def gripper(self, length: float) -> str:
        """Tool servo, a shaft of ``length`` down to the palm, and two sliding fingers."""
        rig = self.rig
        fl = rig.finger_length
        half_open = rig.gripper_max_width / 2
        t = 0.006   # finger half-thickness
        palm_z = -(length - fl)
        return f"""
        <body name="tool" pos="0 0 0">
          <joint name="tool" type="hinge" axis="0 0 1" range="{_fmt(rig.tool_limits)}"
                 damping="0.05" armature="0.002"/>
          <geom class="arm" type="cylinder" fromto="0 0 0 0 0 {palm_z + 0.01:.9g}" size="0.012"/>
          <geom class="arm" type="box" pos="0 0 {palm_z + 0.005:.9g}"
                size="0.016 {half_open + 2 * t + 0.004:.9g} 0.008"/>
          <site name="tool_tip" pos="0 0 {-length:.9g}" size="0.002"/>
          <body name="finger_left" pos="0 {half_open + t:.9g} {palm_z - fl / 2:.9g}">
            <joint name="finger_left" type="slide" axis="0 -1 0" range="0 {half_open:.9g}"
                   damping="2"/>
            <geom class="finger" type="box" size="0.012 {t} {fl / 2:.9g}" mass="0.03"/>
          </body>
          <body name="finger_right" pos="0 {-half_open - t:.9g} {palm_z - fl / 2:.9g}">
            <joint name="finger_right" type="slide" axis="0 1 0" range="0 {half_open:.9g}"
                   damping="2"/>
            <geom class="finger" type="box" size="0.012 {t} {fl / 2:.9g}" mass="0.03"/>
          </body>
        </body>"""

    def stepper_joint(self, name: str, kind: str, axis: str, armature: float,
                      damping: float) -> str:
        """A stepper-driven joint: mechanical stops a little beyond the soft limits, and a
        total actuator force limited to the motor's holding torque (or force)."""
        joint = self.rig.joint(name)
        margin = math.radians(3) if joint.unit == "rad" else 0.004
        stops = _fmt((joint.limits[0] - margin, joint.limits[1] + margin))
        return (f'<joint name="{name}" type="{kind}" axis="{axis}" range="{stops}" '
                f'actuatorfrcrange="{-joint.holding} {joint.holding}" armature="{armature}" '
                f'damping="{damping}"/>')

    def scara(self) -> str:
        rig = self.rig
        a1, a2 = rig.links["a1"], rig.links["a2"]
        marker_z = rig.marker.height_above_tool_tip - rig.tool_length
        return f"""
    <geom name="column" class="arm" type="cylinder" fromto="-0.06 0 0 -0.06 0 {rig.column_height}"
          size="0.035"/>
    <body name="carriage" pos="0 0 {rig.tool_length}" gravcomp="1">
      {self.stepper_joint("z", "slide", "0 0 1", armature=5.0, damping=0.0)}
      <geom class="arm" type="box" pos="-0.06 0 0.03" size="0.05 0.05 0.04" mass="1"/>
      <body name="link1" gravcomp="1">
        {self.stepper_joint("shoulder", "hinge", "0 0 1", armature=0.05, damping=0.2)}
        <geom class="arm" type="box" pos="{a1 / 2} 0 -0.025" size="{a1 / 2 + 0.03} 0.03 0.015"
              mass="0.8"/>
        <body name="link2" pos="{a1} 0 0" gravcomp="1">
          {self.stepper_joint("elbow", "hinge", "0 0 1", armature=0.03, damping=0.1)}
          <geom class="arm" type="box" pos="{a2 / 2} 0 0.004" size="{a2 / 2 + 0.03} 0.028 0.012"
                mass="0.6"/>
          <geom class="arm" type="cylinder" fromto="{a2} 0 0.02 {a2} 0 {marker_z - 0.001}"
                size="0.008"/>
          {self.end_marker(np.array([a2, 0.0, marker_z]))}
          <body name="wrist" pos="{a2} 0 0" gravcomp="1">
            {self.gripper(rig.tool_length)}
          </body>
        </body>
      </body>
    </body>"""

    def dobot(self) -> str:
        rig = self.rig
        L = rig.links
        drop = L["tool_drop"]
        marker_z = rig.marker.height_above_tool_tip - drop
        grip_length = min(drop, rig.finger_length + 0.02)
        return f"""
    <geom name="dobot_base" class="arm" type="cylinder" fromto="0 0 0 0 0 {L['base_height'] - 0.03}"
          size="0.07"/>
    <body name="base" pos="0 0 {L['base_height']}" gravcomp="1">
      {self.stepper_joint("base", "hinge", "0 0 1", armature=0.05, damping=0.2)}
      <geom class="arm" type="box" pos="0 0 -0.015" size="0.05 0.05 0.015" mass="0.5"/>
      <body name="rear_arm" gravcomp="1">
        {self.stepper_joint("rear_arm", "hinge", "0 1 0", armature=0.05, damping=0.2)}
        <geom class="arm" type="box" pos="0 0 {L['rear_arm'] / 2}"
              size="0.015 0.02 {L['rear_arm'] / 2}" mass="0.3"/>
        <body name="forearm" pos="0 0 {L['rear_arm']}" gravcomp="1">
          <joint name="forearm_rel" type="hinge" axis="0 1 0" range="-3 3"
                 actuatorfrcrange="{-rig.joint('forearm').holding} {rig.joint('forearm').holding}"
                 armature="0.05" damping="0.2"/>
          <geom class="arm" type="box" pos="{L['forearm'] / 2} 0 0"
                size="{L['forearm'] / 2} 0.015 0.012" mass="0.25"/>
          <body name="effector" pos="{L['forearm']} 0 0" gravcomp="1">
            <joint name="wrist_level" type="hinge" axis="0 1 0" range="-3 3" armature="0.02"
                   damping="0.1"/>
            <geom class="arm" type="box" pos="{L['tool_reach'] / 2} 0 0.005"
                  size="{L['tool_reach'] / 2 + 0.01} 0.02 0.006" mass="0.1"/>
            <geom class="arm" type="cylinder"
                  fromto="{L['tool_reach']} 0 0.01 {L['tool_reach']} 0 {marker_z - 0.001}"
                  size="0.006"/>
            {self.end_marker(np.array([L['tool_reach'], 0.0, marker_z]))}
            <body name="wrist" pos="{L['tool_reach']} 0 {grip_length - drop}" gravcomp="1">
              {self.gripper(grip_length)}
            </body>
          </body>
        </body>
      </body>
    </body>"""

    def actuators(self) -> list[str]:
        rig = self.rig
        out = []
        mj_joints = (("shoulder", 4000.0, 80.0), ("elbow", 3000.0, 50.0), ("z", 2e5, 3000.0))
        if rig.kind == "dobot":
            mj_joints = (("base", 3000.0, 60.0), ("rear_arm", 3000.0, 60.0),
                         ("forearm_rel", 2000.0, 40.0), ("wrist_level", 300.0, 6.0))
        for name, kp, kv in mj_joints:
            out.append(f'<position name="{name}_p" joint="{name}" kp="{kp}" ctrlrange="-100 100"/>')
            out.append(f'<velocity name="{name}_v" joint="{name}" kv="{kv}" ctrlrange="-100 100"/>')
        out.append(f'<position name="tool_p" joint="tool" kp="20" kv="0.6" '
                   f'ctrlrange="{_fmt(rig.tool_limits)}"/>')
        for side in ("left", "right"):
            out.append(f'<position name="finger_{side}_p" joint="finger_{side}" kp="3000" '
                       f'kv="30" forcerange="{-rig.finger_force} {rig.finger_force}" '
                       f'ctrlrange="0 {rig.gripper_max_width / 2:.9g}"/>')
        return out


def _gl_context(width: int, height: int):
    """An offscreen GL context of the backend MUJOCO_GL names (EGL unless told otherwise).

    Chosen here rather than through ``mujoco.GLContext``, which is fixed when mujoco is
    first imported and may have been imported by someone else without a display.
    """
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend == "glfw":
        from mujoco.glfw import GLContext
    else:
        from mujoco.egl import GLContext
    return GLContext(width, height)


class Renderer:
    """Offscreen colour + depth of the model's ``rgbd`` camera in one render pass.

    Parameters
    ----------
    model : mujoco.MjModel
    size : tuple of int
        (width, height) of the rendered image (px).
    """

    def __init__(self, model: mujoco.MjModel, size: tuple[int, int]):
        self.model = model
        self.width, self.height = size
        self.context = _gl_context(self.width, self.height)
        self.context.make_current()
        self.gl = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.gl)
        self.scene = mujoco.MjvScene(model, maxgeom=2000)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            self.scene.flags[flag] = 0
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self.camera.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "rgbd")
        self.viewport = mujoco.MjrRect(0, 0, self.width, self.height)
        self._rgb = np.empty((self.height, self.width, 3), np.uint8)
        self._zbuffer = np.empty((self.height, self.width), np.float32)
        extent = model.stat.extent
        self.near, self.far = model.vis.map.znear * extent, model.vis.map.zfar * extent

    def render(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Colour (H, W, 3) uint8 RGB and depth along the optical axis (H, W) float32 m."""
        self.context.make_current()
        mujoco.mjv_updateScene(self.model, data, self.option, mujoco.MjvPerturb(), self.camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        mujoco.mjr_render(self.viewport, self.scene, self.gl)
        mujoco.mjr_readPixels(self._rgb, self._zbuffer, self.viewport, self.gl)
        # OpenGL rows run bottom-up; the z-buffer is non-linear in depth.
        rgb = self._rgb[::-1].copy()
        z = self._zbuffer[::-1]
        depth = self.near / (1.0 - z * (1.0 - self.near / self.far))
        depth[z >= 1.0] = 0.0
        return rgb, depth.astype(np.float32)

    def geom_ids(self, data: mujoco.MjData) -> np.ndarray:
        """Model geom id seen at each pixel (H, W) int32, -1 where no geom is seen."""
        self.context.make_current()
        mujoco.mjv_updateScene(self.model, data, self.option, mujoco.MjvPerturb(), self.camera,
                               mujoco.mjtCatBit.mjCAT_ALL, self.scene)
        self.scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        self.scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            mujoco.mjr_render(self.viewport, self.scene, self.gl)
            mujoco.mjr_readPixels(self._rgb, None, self.viewport, self.gl)
        finally:
            self.scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
            self.scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
        rgb = self._rgb[::-1].astype(np.int64)
        # The colour encodes (index of the scene's visual geom) + 1; map that to model geoms.
        segment = rgb[..., 0] + (rgb[..., 1] << 8) + (rgb[..., 2] << 16) - 1
        lookup = np.full(self.scene.ngeom + 1, -1, np.int32)
        for index in range(self.scene.ngeom):
            geom = self.scene.geoms[index]
            if geom.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lookup[index] = geom.objid
        segment[(segment < 0) | (segment >= self.scene.ngeom)] = self.scene.ngeom
        return lookup[segment]

    def close(self) -> None:
        """Free the GL resources in this renderer's own context. Left to the garbage
        collector, they would be freed in whichever context is current then, deleting
        another renderer's framebuffers (its frames then freeze)."""
        if self.gl is None:
            return
        self.context.make_current()
        self.gl.free()
        self.context.free()
        self.gl = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:          # interpreter shutdown: GL may already be gone
            pass
