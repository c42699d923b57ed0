"""One pick on the arm: approach, descend, close, lift, verify, place.

The servo brings the marker above the grasp point (paper 002, eqs 3-8, with the
backlash the camera measured compensated on each reversal), the tool turns by q4
(eq 14), the gripper opens to the planned width plus a margin, descends, closes and
lifts. Vision then checks, from a pose that folds the arm out of the camera's view,
that the object left its place on the table; the object is carried to its target marker
and released, and the next look checks that it arrived.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from drivers.frames import Camera
from drivers.rigs import RigSpec
from pointgrasp.control.backlash import BacklashCompensator
from pointgrasp.control.scara import servo_scara
from pointgrasp.control.servo import ServoParams, ServoResult
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.perception.cloud import organized_cloud
from pointgrasp.perception.scene import Scene, perceive
from pointgrasp.tasks.rigs import OpenRig
from pointgrasp.tasks.run.plan import Planned, Planner, Seen, Tips, across, height_above
from pointgrasp.tasks.run.report import Pick, RunRecord

MIN_CHECK_POINTS = 20    # object points in view below which the lift cannot be checked


def fold_away(rig: RigSpec, logical: dict[str, float], margin: float = math.radians(4.0)
              ) -> dict[str, float]:
    """Joint moves (rad) that fold a SCARA behind its camera, from the joint belief
    ``logical``.

    The shoulder turns to ``margin`` short of its limit on the elbow's side and link 2
    points back (shoulder + elbow = 180 degrees), so no part of the arm is in view or
    hides the table; the elbow keeps its side, so the servo's elbow sign still holds.
    """
    sign = math.copysign(1.0, logical["elbow"])
    shoulder = sign * (max(sign * v for v in rig.joint("shoulder").limits) - margin)
    lo, hi = rig.joint("elbow").limits
    elbow = float(np.clip(sign * math.pi - shoulder, lo + margin, hi - margin))
    return {"shoulder": shoulder - logical["shoulder"], "elbow": elbow - logical["elbow"]}


def points_in(points: np.ndarray, planned: Planned, scene: Scene) -> int:
    """How many of ``points`` (N, 3, camera frame) lie in the object's former volume
    (its box, trimmed at the table)."""
    box = planned.obj.box
    local = (points - box.center) @ box.rotation
    inside = np.all(np.abs(local[:, :2]) <= box.size[:2] / 2 * 0.9, axis=1)
    height = height_above(points, scene)
    inside &= (height > 0.015) & (height < planned.top - 0.005)
    return int(np.count_nonzero(inside))


def on_target(seen: Seen, target: np.ndarray, height: float) -> bool:
    """Vision: an object of about ``height`` (m) stands on the target marker at
    ``target`` (camera frame)."""
    for obj in seen.objects:
        top = height_above(obj.box.corners(), seen.scene).max()
        if across(obj.box.center, target, seen.scene) < 0.03 and abs(top - height) < 0.02:
            return True
    return False


class Picker:
    """The arm's side of a grasp run: its moves, the looks from the parked pose, the pick.

    Parameters
    ----------
    rig : OpenRig
    camera : Camera
        The rig's camera with the calibrated depth bend taken out.
    detector : MarkerDetector
        Finds the arm's marker and the target markers.
    compensator : BacklashCompensator
        Every joint move goes through it.
    planner : Planner
        The run's plan (and its parameters, perception and calibration).
    record : RunRecord
        Where frames, overlays and log lines go.
    seed : int
        Seeds perception.
    """

    def __init__(self, rig: OpenRig, camera: Camera, detector: MarkerDetector,
                 compensator: BacklashCompensator, planner: Planner, record: RunRecord,
                 seed: int):
        self.robot, self.spec = rig.robot, rig.spec
        self.camera, self.detector, self.compensator = camera, detector, compensator
        self.planner, self.params = planner, planner.params
        self.record, self.seed = record, seed

    # --- moves ---------------------------------------------------------------------------
    def move(self, delta: dict[str, float]) -> None:
        """A joint move with backlash compensation; refused moves say which limit."""
        self.compensator.move(self.robot, delta)

    def take_up_backlash(self) -> None:
        """Paper 002: a first move of every joint the positive way, so directions are known."""
        self.compensator.take_up(self.robot, {"shoulder": math.radians(2),
                                              "elbow": math.radians(2), "z": 0.005})

    def z_move(self, change: float) -> None:
        """Move the vertical joint by ``change`` (m), stopping short of the lower limit the
        firmware keeps: its belief of z is off by the unknown start, so a grasp planned
        low may end a little higher than planned."""
        logical = getattr(self.robot, "logical", None)
        if logical is not None and change < 0:
            floor = self.spec.joint("z").limits[0] + 0.001
            if logical["z"] + change < floor:
                self.record.log(f"z stops {(floor - logical['z'] - change) * 1000:.1f} mm "
                                f"short of the planned height at the firmware's lower limit")
                change = min(0.0, floor - logical["z"])
        self.move({"z": change})

    def servo(self, target: np.ndarray) -> ServoResult:
        """Servo the marker to ``target`` (camera frame, m)."""
        elbow_sign = self.elbow_sign()
        return servo_scara(self.robot, self.camera, self.detector, self.spec,
                           self.planner.calibration, target, compensator=self.compensator,
                           elbow_sign=elbow_sign,
                           params=ServoParams(tolerance=self.params.tolerance,
                                              max_iterations=self.params.max_iterations))

    def elbow_sign(self) -> float:
        logical = getattr(self.robot, "logical", None)
        return math.copysign(1.0, logical["elbow"]) if logical else 1.0

    @contextmanager
    def parked(self) -> Iterator[None]:
        """The arm folded out of the camera's view (see :func:`fold_away`), and back
        where it was afterwards. A robot that keeps no joint belief is not parked."""
        logical = getattr(self.robot, "logical", None)
        if logical is None:
            yield
            return
        move = fold_away(self.spec, logical, self.params.park_margin)
        back = {name: -value for name, value in move.items()}
        self.move(move)
        try:
            yield
        finally:
            self.move(back)

    # --- vision --------------------------------------------------------------------------
    def look(self, name: str) -> Seen:
        """Park, read a frame, perceive the objects and the target markers on the table."""
        with self.parked():
            frame = self.record.store(self.camera.read(), name)
            scene = perceive(frame, self.planner.perception, seed=self.seed)
            markers = self.detector.measure(frame)
            targets = {i: m.position for i, m in markers.markers.items()
                       if i != self.spec.marker.id}
            objects = [obj for obj in scene.objects if self.planner.graspable(obj, scene)]
            self.record.overlay(frame, scene, markers)
        return Seen(scene, objects, targets)

    def still_on_table(self, planned: Planned, seen: Seen) -> bool:
        """Vision: are the object's points still where it stood (after lifting)? The arm
        is parked for the look, else the gripper above the spot hides it."""
        scene, perception = seen.scene, self.planner.perception
        before = points_in(scene.cloud.valid_points(), planned, scene)
        with self.parked():
            cloud = organized_cloud(self.record.store(self.camera.read(), "check"),
                                    perception.stride, perception.z_range)
            after = points_in(cloud.valid_points(), planned, scene)
        if before < MIN_CHECK_POINTS:
            # Too little of the object was in view to compare: the check after placing
            # (is it on the target?) is then the only one.
            self.record.log(f"lift check not possible: {before} points of the object in view")
            return False
        self.record.log(f"lift check: {after} of {before} points remain where the object "
                        f"stood")
        return after >= self.params.lifted_fraction * before

    # --- one pick ------------------------------------------------------------------------
    def pick_and_place(self, pick: Pick, seen: Seen, planned: Planned, target_id: int,
                       target: np.ndarray) -> bool:
        """Approach, grasp, lift, check, and when the object left the table carry it to
        the target marker ``target_id`` at ``target`` (camera frame) and release it; True
        when vision saw it leave the table. ``pick`` records how it went.

        An approach that ends more than ``max_grasp_error`` off (vision) is not grasped
        from: the attempt fails and the run looks again."""
        tips = self.planner.tips(seen, planned)
        marker_target = self._approach(pick, planned, tips.approach)
        if marker_target is None:
            return False
        self._grasp(pick, planned, marker_target, tips)
        if self.still_on_table(planned, seen):
            self.record.log(f"object {pick.object}: still on the table after lifting")
            self.robot.set_gripper(self.spec.gripper_max_width)
            self.z_move(tips.approach - tips.carry)
            return False
        self.record.log(f"object {pick.object}: lifted; carrying it to marker {target_id}")
        self._place(pick, target, tips)
        return True

    def _approach(self, pick: Pick, planned: Planned, tip: float) -> np.ndarray | None:
        """Open and servo the marker above the grasp point, the fingertips ``tip`` (m) up;
        the marker's target, or None when the servo ended too far off to grasp."""
        self.record.log(f"object {pick.object}: servo above it (tip {tip * 1000:.0f} mm up)")
        self.robot.set_gripper(planned.opening)
        marker_target = self.planner.marker_target(planned.table_point, tip)
        result = self.servo(marker_target)
        pick.servo_iterations += result.iterations
        pick.final_error_mm = 1000 * result.final_error
        if not result.converged:
            off = f"{result.final_error * 1000:.1f} mm off"
            if result.final_error > self.params.max_grasp_error:
                self.record.log(f"object {pick.object}: {result.reason}: not grasping from {off}")
                return None
            self.record.log(f"object {pick.object}: {result.reason}; grasping from {off}")
        return marker_target

    def _grasp(self, pick: Pick, planned: Planned, marker_target: np.ndarray, tips: Tips
               ) -> None:
        """Turn the tool (eq 14), descend, close and lift to the carrying height."""
        angle = self.planner.tool_angle(marker_target, planned, self.elbow_sign())
        pick.tool_angle_deg = math.degrees(angle)
        self.robot.rotate_tool(angle)
        self.z_move(planned.grasp_tip - tips.approach)
        self.robot.set_gripper(0.0)
        self.z_move(tips.carry - planned.grasp_tip)

    def _place(self, pick: Pick, target: np.ndarray, tips: Tips) -> None:
        """Carry the held object above ``target``, lower it, release it, rise and turn the
        tool back."""
        result = self.servo(self.planner.marker_target(target, tips.carry))
        pick.servo_iterations += result.iterations
        if not result.converged:
            self.record.log(f"object {pick.object}: {result.reason}; placing from "
                            f"{result.final_error * 1000:.1f} mm off")
        self.z_move(tips.place - tips.carry)
        self.robot.set_gripper(self.spec.gripper_max_width)
        self.z_move(tips.carry - tips.place)
        self.robot.rotate_tool(self.spec.tool_limits[0])
