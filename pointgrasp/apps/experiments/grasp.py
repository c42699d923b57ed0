"""Paper 002's grasping experiment (section 5.3, Table 2) on the simulated VICRA
(:func:`grasp_experiment`)."""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from calibration.scara import CalibrationError
from drivers.sim import SimRig, load_rig
from pointgrasp.apps.experiments.common import reaim_camera
from pointgrasp.errors import PerceptionError
from pointgrasp.tasks.rigs import OpenRig
from pointgrasp.tasks.run import GraspRun

PAPER_002_TABLE_2 = {"trials": 56, "successes": 53, "success_rate": 0.9464}
PLACED_WITHIN_MM = 20.0              # from the marker's centre: a placement on the target
UPRIGHT_WITHIN = math.radians(10)    # tilt of an object still standing


def grasp_experiment(trials: int = 60, seed: int = 0, per_set: int = 5,
                     folder=None, progress: Callable[[int], None] | None = None) -> dict:
    """Paper 002's grasping experiment (section 5.3, Table 2) on the simulated VICRA.

    ``trials / per_set`` sets, each a new rig (realistic profile, the camera re-aimed by
    up to 4 degrees) with ``per_set`` random boxes and cylinders and one target marker:
    a calibration, then a grasp run that picks each object and places it on the marker.
    After each placement the object is taken away (as the experimenter would), so the
    marker is free for the next. A trial succeeds when the simulator's truth has the
    object standing upright on the table within 20 mm of the marker's centre.
    """
    rng = np.random.default_rng(seed)
    rig = load_rig("vicra")
    sets = int(math.ceil(trials / per_set))
    done, successes, failures, picks = 0, 0, [], []
    scratch = None if folder is not None else tempfile.TemporaryDirectory(prefix="grasp-")
    root = Path(folder) if folder is not None else Path(scratch.name)
    for set_index in range(sets):
        count = min(per_set, trials - done)
        sim = SimRig(rig, seed=int(rng.integers(2**31)), objects=count, targets=1)
        try:
            reaim_camera(sim, rng, 4.0)
            run, set_failures = _grasp_set(sim, root / f"set{set_index:02d}", set_index)
            successes += len(sim.objects) - len(set_failures)
            failures.extend(set_failures)
            picks.extend(p.to_dict() for p in run.picks)
            done += len(sim.objects)
        finally:
            sim.close()
            if progress is not None:
                progress(count)
    errors = [p["final_error_mm"] for p in picks if p["final_error_mm"] is not None]
    if scratch is not None:
        scratch.cleanup()
    return {"trials": done, "successes": successes,
            "success_rate": round(successes / done, 4) if done else None,
            "failures": failures, "sets": sets, "seed": seed,
            "servo_final_error_mm_mean": round(float(np.mean(errors)), 3) if errors else None,
            "folder": str(root) if scratch is None else None,
            "paper": PAPER_002_TABLE_2}


def _grasp_set(sim: SimRig, folder: Path, set_index: int) -> tuple[GraspRun, list[dict]]:
    """One set: calibrate, pick every object and place it on the target marker, each
    placement judged from the simulator's truth and the object then taken away. Returns
    the run and the failures (reason, set, object shape and size)."""
    start = [c.copy() for c, _ in sim.object_poses_robot()]
    target_xy = np.array(sim.targets[0].xy)
    outcome: dict[int, str] = {}

    def evaluate(pick) -> bool:
        now = sim.object_poses_robot()
        moved = [-1.0 if i in outcome else float(np.linalg.norm(c[:2] - s[:2]))
                 for i, ((c, _), s) in enumerate(zip(now, start, strict=True))]
        k = int(np.argmax(moved))               # the object placed: the one moved most
        center, rotation = now[k]
        off = 1000 * float(np.linalg.norm(center[:2] - target_xy))
        upright = rotation[2, 2] > math.cos(UPRIGHT_WITHIN)
        outcome[k] = ("ok" if off <= PLACED_WITHIN_MM and upright else
                      f"placed {off:.0f} mm from the target" if upright else
                      "fell over when placed")
        sim.remove_object(k)
        return True

    with GraspRun(OpenRig(sim.rig, sim.robot, sim.camera, sim), folder, seed=set_index) as run:
        try:
            run.calibrate()
            run.run(after_place=evaluate)
        except (PerceptionError, CalibrationError) as exc:
            run.stopped = str(exc)
    reasons = {p.object: p.reason for p in run.picks if p.reason}
    failures = []
    for k, obj in enumerate(sim.objects):
        result = outcome.get(k)
        if result == "ok":
            continue
        if result is None:
            # Which pick (if any) tried it: the one nearest its start in the camera.
            result = _unpicked_reason(sim, run, start[k], reasons)
        failures.append({"reason": result, "set": set_index, "object": obj.shape,
                         "size_mm": [round(1000 * v, 1) for v in obj.size]})
    return run, failures


def _unpicked_reason(sim: SimRig, run, start_robot: np.ndarray, reasons: dict) -> str:
    """Why an object that did not reach the target failed: its pick's reason, else that
    perception never offered it."""
    T = sim.T_cam_robot
    start_cam = T[:3, :3] @ start_robot + T[:3, 3]
    for pick in run.picks:
        if np.linalg.norm(np.array(pick.center) - start_cam) < 0.04:
            if pick.reason:
                return pick.reason
            return "not lifted" if not pick.grasped else "lost on the way"
    return run.stopped or "not detected by perception"
