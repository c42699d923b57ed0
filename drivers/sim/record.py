"""Simulated captures: frames of random rig scenes in the dataset layout, with truth.json.

Each frame is a fresh scene (seeded by the run's seed and the frame index) of the one
rig the seed draws (its camera and table errors, as ``calibrate --rig sim`` and ``run
--rig sim`` with that seed have them): a few objects and target markers on the table
and the arm in a random pose whose marker the camera sees, so perception and batch
processing run on simulated captures with known truth.

``truth.json``::

    {"rig": NAME, "seed": S,
     "camera": {"fx", "fy", "cx", "cy", "width", "height", "distortion": [...]},
     "errors": {...},
     "frames": {ID: {"plane", "objects", "markers"}}}

``camera`` is the true camera (px; ``distortion`` OpenCV's ``k1 k2 p1 p2 k3``, ``[]``
for a pinhole lens) where ``camera.json`` holds the nominal one; ``errors`` every
systematic error drawn (:class:`~drivers.sim.profile.RigErrors`); a frame's truth is
:meth:`SimRig.truth <drivers.sim.rig.SimRig.truth>`, in the camera frame (m).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from drivers.dataset import DatasetWriter
from drivers.errors import DriverError
from drivers.frames import Intrinsics
from drivers.rigs import RigSpec
from drivers.rigs.kinematics import marker_position, tool_tip
from drivers.sim.camera import true_intrinsics
from drivers.sim.profile import ErrorProfile, RigErrors
from drivers.sim.rig import SimRig

POSE_TRIES = 50
MIN_MARKER_PX = 300      # a marker this large in the image is detected reliably


def marker_geoms(sim: SimRig) -> list[str]:
    return ["end_marker"] + [f"target{t.id}" for t in sim.targets]


def random_pose(sim: SimRig, rng: np.random.Generator) -> dict[str, float]:
    """A relative move (from where the firmware believes the arm is) to a random pose that
    keeps the marker in view and the tool up high.

    Drawn in the firmware's logical joint space (within the soft limits) and
    checked with the rig's nominal geometry; objects stay clear because the tool
    stays above the tallest one, and a SCARA's arm swings to one side.
    """
    rig, cam = sim.rig, sim.rig.camera
    T_cam_robot = sim.T_cam_robot
    k = Intrinsics(cam.focal_px, cam.focal_px, (cam.width - 1) / 2, (cam.height - 1) / 2,
                   cam.width, cam.height)
    tallest = max((o.size[2] for o in sim.objects), default=0.0)
    start = rig.start
    for _ in range(POSE_TRIES):
        q = dict(start)
        for joint in rig.joints:
            lo, hi = joint.limits
            if rig.kind == "scara" and joint.name == "z":
                lo, hi = max(lo, tallest + 0.05), min(hi, tallest + 0.2)
            if rig.kind == "scara" and joint.name == "shoulder":
                # The arm to one side, so that it hides little of the objects.
                side = rng.choice([-1.0, 1.0])
                lo, hi = sorted((side * math.radians(50), side * math.radians(85)))
            if rig.kind == "dobot" and joint.name != "base":
                lo = max(lo, joint.start - math.radians(8))
                hi = min(hi, joint.start + math.radians(8))
            if lo < hi:
                q[joint.name] = float(rng.uniform(lo, hi))
        if tool_tip(rig, q)[2] < tallest + 0.03:
            continue
        marker = T_cam_robot[:3, :3] @ marker_position(rig, q) + T_cam_robot[:3, 3]
        u, v = k.project(marker[None])[0]
        margin = 40
        if (cam.range[0] + 0.05 < marker[2] < cam.range[1] - 0.1
                and margin < u < cam.width - margin and margin < v < cam.height - margin):
            current = sim.robot.logical
            return {name: q[name] - current[name] for name in q}
    return {name: 0.0 for name in start}


def camera_truth(k: Intrinsics) -> dict:
    """``truth.json``'s ``camera``: the true intrinsics ``k`` as JSON types."""
    return {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width,
            "height": k.height, "distortion": list(k.distortion)}


def record_sim(out: Path, rig: RigSpec, seed: int, frames: int,
               profile: ErrorProfile | str = "realistic", objects: int = 3, targets: int = 1,
               progress: Callable[[int], None] | None = None) -> dict:
    """Record ``frames`` simulated frames into the dataset folder ``out``.

    Writes ``out/camera.json``, ``color/``, ``depth/`` and ``out/truth.json``
    (rewritten after every frame, so an interrupted run keeps what it recorded).

    Returns
    -------
    dict
        The contents of ``truth.json`` (the module's docstring says what it holds).
    """
    out = Path(out)
    truth: dict[str, dict] = {}
    profile = ErrorProfile.named(profile) if isinstance(profile, str) else profile
    errors = RigErrors.for_seed(profile, seed)       # every frame's: one rig
    document = {"rig": rig.name, "seed": seed, "camera": camera_truth(true_intrinsics(rig, errors)),
                "errors": errors.to_dict(), "frames": truth}
    writer = None
    for index in range(frames):
        scene = int(np.random.SeedSequence([seed, index]).generate_state(1)[0])
        sim = SimRig(rig, seed=seed, profile=profile, objects=objects, targets=targets,
                     scene_seed=scene)
        try:
            rng = np.random.default_rng([seed, index, 1])
            sim.robot.move_joints(random_pose(sim, rng), speed=0.4)
            for _ in range(POSE_TRIES):
                if max(sim.visible_pixels()[g] for g in marker_geoms(sim)) >= MIN_MARKER_PX:
                    break
                sim.robot.move_joints(random_pose(sim, rng), speed=0.4)
            else:
                raise DriverError(f"frame {index}: no pose of the {rig.name} arm shows a marker "
                                  f"to the camera; check the rig file's camera pose")
            frame = sim.camera.read()
            frame_id = f"{index:06d}"
            if writer is None:
                writer = DatasetWriter(out, frame.intrinsics, depth_scale=1000.0)
            writer.write(replace(frame, id=frame_id))
            truth[frame_id] = sim.truth()
            writer.owner.write_json(out / "truth.json", document)
        finally:
            sim.close()
        if progress is not None:
            progress(1)
    return document
