"""The simulated rig: MuJoCo physics driven by stepper models, and its ground truth.

:class:`SimRig` owns the world. Its :attr:`~SimRig.arm` is what firmware drives
(integer motor steps, servo angles); :attr:`~SimRig.camera` and
:attr:`~SimRig.robot` are the rig behind the project's ``Camera`` and ``Robot``
protocols. Ground truth (:meth:`SimRig.truth`, :meth:`SimRig.joint_positions`,
...) is for experiments and tests only and never travels through those protocols.
"""

from __future__ import annotations

import math
import threading

import mujoco
import numpy as np

from drivers.frames import Intrinsics
from drivers.rigs import RigSpec
from drivers.scene import SceneObject
from drivers.sim.arm import SimArm
from drivers.sim.camera import LensWarp, SimCamera, true_intrinsics
from drivers.sim.profile import ErrorProfile, RigErrors
from drivers.sim.robot import SimRobot
from drivers.sim.stepper import Stepper, trapezoid
from drivers.sim.world import (
    TIMESTEP_S,
    ModelBuilder,
    Renderer,
    TargetMarker,
    lying_quat,
    random_layout,
    table_normal,
    table_point,
)

SETTLE_S = 0.15          # the controller waits this long after a move for the arm to rest
SERVO_TIME_S = 0.4       # a hobby servo's travel time


class SimRig:
    """A simulated rig: the arm, its camera and a table with objects and markers.

    Parameters
    ----------
    rig : RigSpec
    seed : int
        The rig: its systematic errors (:meth:`RigErrors.for_seed
        <drivers.sim.profile.RigErrors.for_seed>`, the camera's and the table's), and,
        unless ``scene_seed`` is given, the layout, the unknown start and all noise.
    profile : ErrorProfile or {"realistic", "ideal"}
    objects : int or list of SceneObject
        How many random objects to place, or the objects themselves.
    targets : int or list of TargetMarker
        How many target markers to lay on the table, or the markers themselves.
    scene_seed : int, optional
        Seeds the layout, the unknown start and all noise instead of ``seed``: another
        scene (and session) of the same rig, as each frame of a simulated capture is.
    """

    def __init__(self, rig: RigSpec, seed: int = 0,
                 profile: ErrorProfile | str = "realistic",
                 objects: int | list[SceneObject] = 3, targets: int | list[TargetMarker] = 1,
                 scene_seed: int | None = None):
        self.rig = rig
        self.seed = seed
        self.profile = ErrorProfile.named(profile) if isinstance(profile, str) else profile
        self.lock = threading.RLock()
        self.errors = RigErrors.for_seed(self.profile, seed)
        # The scene's streams: the children of its seed other than the errors' (1).
        streams = np.random.SeedSequence(seed if scene_seed is None else scene_seed).spawn(4)
        layout_rng, start_rng, self.noise_rng = (np.random.default_rng(streams[i])
                                                 for i in (0, 2, 3))
        if isinstance(objects, int) or isinstance(targets, int):
            rand_objects, rand_targets = random_layout(
                layout_rng, rig, objects if isinstance(objects, int) else 0,
                targets if isinstance(targets, int) else 0)
            objects = rand_objects if isinstance(objects, int) else objects
            targets = rand_targets if isinstance(targets, int) else targets
        self.objects, self.targets = list(objects), list(targets)
        self.warp = LensWarp(self.true_intrinsics(), self.errors.principal_offset_px,
                             self.profile.principal_point_error_px)
        self.render_size = self.warp.render_size
        cam = rig.camera
        builder = ModelBuilder(rig, self.errors, self.objects, self.targets, self.render_size)
        self.model = mujoco.MjModel.from_xml_string(builder.xml(), assets=builder.assets)
        self.data = mujoco.MjData(self.model)
        self._ids()
        self.steppers = self._steppers(start_rng)
        self._servo_targets = {"tool": 0.0, "gripper": rig.gripper_max_width}
        self.time_s = 0.0
        self.camera_pan, self.camera_tilt = cam.pan, cam.tilt
        self.set_camera_pose(cam.pan, cam.tilt)
        self._apply_targets(np.zeros(len(self.steppers)))
        mujoco.mj_forward(self.model, self.data)
        self._advance(0.5)   # let objects settle on the table
        self._renderer: Renderer | None = None
        self.arm = SimArm(self)
        self.camera = SimCamera(self)
        self.robot = SimRobot(self.arm)

    # --- construction -------------------------------------------------------------------------
    def _ids(self) -> None:
        m = self.model

        def jid(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)

        def aid(name):
            return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name)

        self.mj_joints = (["shoulder", "elbow", "z"] if self.rig.kind == "scara"
                          else ["base", "rear_arm", "forearm_rel", "wrist_level"])
        self.qadr = {n: m.jnt_qposadr[jid(n)] for n in self.mj_joints + ["tool"]}
        self.dofadr = {n: m.jnt_dofadr[jid(n)] for n in self.mj_joints}
        self.act_p = {n: aid(f"{n}_p") for n in self.mj_joints}
        self.act_v = {n: aid(f"{n}_v") for n in self.mj_joints}
        self.act_tool = aid("tool_p")
        self.act_fingers = [aid("finger_left_p"), aid("finger_right_p")]
        self.cam_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "rgbd")
        self.marker_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "end_marker")
        self.tip_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool_tip")
        self.object_bodies = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"object{k}")
                              for k in range(len(self.objects))]

    def _steppers(self, rng: np.random.Generator) -> list[Stepper]:
        steppers = []
        for joint in self.rig.joints:
            spread = self.rig.initial_spread[joint.unit] if self.profile.unknown_start else 0.0
            position = joint.start + rng.uniform(-spread, spread)
            steppers.append(Stepper(joint, position, backlash=self.profile.backlash,
                                    lost_steps=self.profile.lost_steps, rng=rng))
        for stepper, name in zip(steppers, self.mj_joint_of_stepper(), strict=True):
            if name in self.qadr:
                self.data.qpos[self.qadr[name]] = stepper.output
        if self.rig.kind == "dobot":
            rear, fore = steppers[1].output, steppers[2].output
            self.data.qpos[self.qadr["forearm_rel"]] = fore - rear
            self.data.qpos[self.qadr["wrist_level"]] = -fore
        return steppers

    def mj_joint_of_stepper(self) -> list[str]:
        return ["shoulder", "elbow", "z"] if self.rig.kind == "scara" else \
            ["base", "rear_arm", "forearm_rel"]

    # --- physics ------------------------------------------------------------------------------
    def _targets(self, outputs: list[float]) -> dict[str, float]:
        """MuJoCo joint targets from stepper outputs (the Dobot's parallelogram couples them)."""
        if self.rig.kind == "scara":
            return dict(zip(self.mj_joints, outputs, strict=True))
        base, rear, fore = outputs
        return {"base": base, "rear_arm": rear, "forearm_rel": fore - rear, "wrist_level": -fore}

    def _apply_targets(self, velocities: np.ndarray) -> dict[str, float]:
        targets = self._targets([s.output for s in self.steppers])
        speeds = self._targets(list(velocities))   # the coupling is linear
        for name, value in targets.items():
            self.data.ctrl[self.act_p[name]] = value
            self.data.ctrl[self.act_v[name]] = speeds[name]
        return targets

    def joint_positions(self) -> dict[str, float]:
        """True positions of the stepper joints (rad or m). Ground truth."""
        q = {n: float(self.data.qpos[self.qadr[n]]) for n in self.mj_joints}
        if self.rig.kind == "scara":
            return q
        return {"base": q["base"], "rear_arm": q["rear_arm"],
                "forearm": q["rear_arm"] + q["forearm_rel"]}

    def _advance(self, seconds: float) -> None:
        for _ in range(max(1, int(round(seconds / TIMESTEP_S)))):
            mujoco.mj_step(self.model, self.data)
        self.time_s += seconds

    def run_move(self, steps: dict[str, int], duration_s: float, ramp: float = 0.2,
                 settle: bool = True) -> None:
        """Run a move of ``steps`` (microsteps, every joint) over ``duration_s`` (s); what
        :meth:`SimArm.move_steps <drivers.sim.arm.SimArm.move_steps>` does after its checks."""
        for stepper, name in zip(self.steppers, self.arm.joints, strict=True):
            stepper.begin_move(steps[name], duration_s)
        n = max(1, int(math.ceil(duration_s / TIMESTEP_S)))
        before = np.array([s.output for s in self.steppers])
        for i in range(1, n + 1):
            fraction = trapezoid(i / n, ramp)
            for stepper in self.steppers:
                stepper.advance(fraction)
            after = np.array([s.output for s in self.steppers])
            self._apply_targets((after - before) / TIMESTEP_S)
            before = after
            mujoco.mj_step(self.model, self.data)
            self._check_slip()
        self.time_s += n * TIMESTEP_S
        if settle:
            self._apply_targets(np.zeros(len(self.steppers)))
            self._advance(SETTLE_S)

    def _check_slip(self) -> None:
        """A saturated actuator with a lag over 2 full steps makes that motor slip."""
        actual = self.joint_positions()
        mj_names = self.mj_joint_of_stepper()
        for stepper, name, mj_name in zip(self.steppers, self.arm.joints, mj_names, strict=True):
            dof = self.dofadr[mj_name]
            force = abs(self.data.qfrc_actuator[dof])
            if force >= 0.98 * stepper.spec.holding:
                stepper.slip(actual[name])

    def set_servo(self, name: str, value: float) -> None:
        """Drive servo ``"tool"`` to ``value`` (rad) or ``"gripper"`` to a width (m), and wait
        for the servo's travel time."""
        self._servo_targets[name] = value
        if name == "tool":
            self.data.ctrl[self.act_tool] = value
        else:
            # Fingers close past each other's target: the servo squeezes what it holds.
            for act in self.act_fingers:
                self.data.ctrl[act] = max(0.0, (self.rig.gripper_max_width - value) / 2)
        self._advance(SERVO_TIME_S)

    # --- camera mount ---------------------------------------------------------------------------
    def set_camera_pose(self, pan: float, tilt: float) -> None:
        """Turn the pan-tilt head (rad), as an experiment does between calibrations."""
        with self.lock:
            self.camera_pan, self.camera_tilt = pan, tilt
            T = self.rig.camera.T_robot_cam(pan, tilt)
            # MuJoCo cameras look along -z with y up; OpenCV's look along +z with y down.
            R_mj = T[:3, :3] @ np.diag([1.0, -1.0, -1.0])
            quat = np.empty(4)
            mujoco.mju_mat2Quat(quat, R_mj.flatten())
            self.model.cam_pos[self.cam_id] = T[:3, 3]
            self.model.cam_quat[self.cam_id] = quat
            mujoco.mj_forward(self.model, self.data)

    def place_target(self, marker_id: int, xy: tuple[float, float], yaw: float = 0.0) -> None:
        """Lay target marker ``marker_id`` at ``xy`` (robot frame, m) on the table."""
        with self.lock:
            index = next((k for k, t in enumerate(self.targets) if t.id == marker_id), None)
            if index is None:
                raise KeyError(f"no target marker {marker_id} in this scene")
            body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, f"target{marker_id}")
            # As the model builder lays them: just above the table top.
            self.model.body_pos[body] = table_point(self.rig, self.errors, xy) + [0, 0, 2e-4]
            self.model.body_quat[body] = lying_quat(self.errors, yaw)
            self.targets[index] = TargetMarker(marker_id, (float(xy[0]), float(xy[1])), yaw,
                                               self.targets[index].size)
            mujoco.mj_forward(self.model, self.data)

    def remove_object(self, index: int) -> None:
        """Take object ``index`` off the table, as a person clearing the workspace would:
        it floats far out of view from then on."""
        with self.lock:
            body = self.object_bodies[index]
            joint = self.model.body_jntadr[body]
            qadr, dofadr = self.model.jnt_qposadr[joint], self.model.jnt_dofadr[joint]
            self.data.qpos[qadr:qadr + 7] = [10.0 + index, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0]
            self.data.qvel[dofadr:dofadr + 6] = 0.0
            self.model.body_gravcomp[body] = 1.0
            mujoco.mj_forward(self.model, self.data)

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free colour and depth with the true intrinsics (padded by the principal offset)."""
        with self.lock:
            if self._renderer is None:
                self._renderer = Renderer(self.model, self.render_size)
            return self._renderer.render(self.data)

    def visible_pixels(self) -> dict[str, int]:
        """Pixels of the camera image showing each named geom (objects, markers). Ground truth."""
        with self.lock:
            if self._renderer is None:
                self._renderer = Renderer(self.model, self.render_size)
            ids = self._renderer.geom_ids(self.data)
        if self.warp.maps is not None:     # remap takes no int32: ids are exact in float32
            ids = self.warp.apply(ids.astype(np.float32), nearest=True, fill=-1).astype(int)
        else:
            ids = self.warp.apply(ids)
        counts = np.bincount(ids[ids >= 0].ravel(), minlength=self.model.ngeom)
        names = {}
        for geom in range(self.model.ngeom):
            name = mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, geom)
            if name:
                names[name] = int(counts[geom])
        return names

    def close(self) -> None:
        with self.lock:
            if self._renderer is not None:
                self._renderer.close()
                self._renderer = None

    # --- ground truth -------------------------------------------------------------------------
    @property
    def T_cam_robot(self) -> np.ndarray:
        """Maps robot-frame points into the camera frame, shape (4, 4). Ground truth."""
        return np.linalg.inv(self.rig.camera.T_robot_cam(self.camera_pan, self.camera_tilt))

    def true_intrinsics(self) -> Intrinsics:
        """The camera's true intrinsics, with its lens's distortion (the software is
        given the nominal, pinhole ones)."""
        return true_intrinsics(self.rig, self.errors)

    def marker_center_robot(self) -> np.ndarray:
        """True centre of the end-effector marker in the robot frame (m), shape (3,)."""
        return self.data.site_xpos[self.marker_site].copy()

    def tool_tip_robot(self) -> np.ndarray:
        """True tool tip in the robot frame (m), shape (3,)."""
        return self.data.site_xpos[self.tip_site].copy()

    def table_plane_robot(self) -> tuple[np.ndarray, float]:
        """True table plane in the robot frame: unit normal (up) and offset, n . p + d = 0."""
        normal = table_normal(self.errors)
        center = np.array([sum(self.rig.workspace_radius) / 2, 0.0, 0.0])
        return normal, -float(normal @ center)

    def tool_axis_on_table(self) -> np.ndarray:
        """Where the tool axis meets the table (the papers' laser point), robot frame (m)."""
        normal, offset = self.table_plane_robot()
        tip = self.tool_tip_robot()
        axis = self.data.site_xmat[self.tip_site].reshape(3, 3)[:, 2]
        t = -(normal @ tip + offset) / (normal @ axis)
        return tip + t * axis

    def object_poses_robot(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """True (centre (3,), rotation (3, 3)) of each object in the robot frame."""
        return [(self.data.xpos[b].copy(), self.data.xmat[b].reshape(3, 3).copy())
                for b in self.object_bodies]

    def truth(self) -> dict:
        """What the camera sees, in the camera frame (m); the ``truth.json`` entry of a frame.

        ``plane`` follows ``perceive --json``: ``normal . p + offset = 0``, normal toward
        the camera. Markers give the printed (true) size of the black square. Each
        object and marker carries ``visible_px``, the pixels of the image that show it
        (the arm may hide things).
        """
        with self.lock:      # one consistent state, whatever the firmware thread does
            T = self.T_cam_robot
            R, t = T[:3, :3], T[:3, 3]
            visible = self.visible_pixels()
            normal_r, offset_r = self.table_plane_robot()
            normal = R @ normal_r
            offset = offset_r - float(normal @ t)
            if offset < 0:
                normal, offset = -normal, -offset
            objects = []
            for k, (obj, (center, rotation)) in enumerate(zip(self.objects,
                                                              self.object_poses_robot(),
                                                              strict=True)):
                objects.append({"shape": obj.shape, "center": (R @ center + t).tolist(),
                                "size": list(obj.size), "rotation": (R @ rotation).tolist(),
                                "visible_px": visible[f"object{k}"]})
            markers = [{"id": self.rig.marker.id, "dictionary": self.rig.marker.dictionary,
                        "center": (R @ self.marker_center_robot() + t).tolist(),
                        "size": self.rig.marker.size * self.errors.marker_scale,
                        "on": "arm", "visible_px": visible["end_marker"]}]
            for target in self.targets:
                body = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY,
                                         f"target{target.id}")
                center = self.data.xpos[body] + self.data.xmat[body].reshape(3, 3)[:, 2] * 2e-4
                markers.append({"id": target.id, "dictionary": self.rig.marker.dictionary,
                                "center": (R @ center + t).tolist(),
                                "size": target.size * self.errors.marker_scale,
                                "on": "table", "visible_px": visible[f"target{target.id}"]})
        return {"plane": {"normal": normal.tolist(), "offset": offset}, "objects": objects,
                "markers": markers}

    def lost_steps(self) -> dict[str, int]:
        """Microsteps each motor has lost so far (signed). Ground truth."""
        return {s.spec.name: s.steps_lost for s in self.steppers}
