"""Grasp runs on a SCARA rig: calibrate, perceive, servo, grasp, lift, check, carry, place.

A :class:`GraspRun` drives any open rig (the simulated one or hardware through the
drivers) with the camera as its only sensor. For each object on the table it parks
the arm out of the camera's view, perceives the scene, plans a top grasp (paper 002,
section 4), servoes the marker above the grasp point (eqs 3-8, with the backlash the
camera measured compensated on each reversal), turns the tool by q4
(eq 14), opens to the planned width plus a margin, descends, closes and lifts. Vision
then checks that the object left its place on the table (one retry when it did not),
and the object is carried to a free target marker and released; the next perception
checks that it arrived.

Everything is kept in the run folder as it happens: the frames (dataset layout),
overlays of what was detected, the calibration and a log.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from calibration.scara import AxisCalibration, CalibrationError
from calibration.store import CalibrationRecord, write_calibration
from drivers.dataset import DatasetWriter
from drivers.errors import DriverError, OutOfReachError
from drivers.files import OwnedFolder
from drivers.frames import RGBDFrame
from drivers.rigs.kinematics import scara_tool_angle
from drivers.rigs.spec import TARGET_MARKER_SIZE, TARGET_MARKERS_MAX, RigSpec
from drivers.robots.base import JointLimitError
from pointgrasp.control.backlash import BacklashCompensator
from pointgrasp.control.scara import servo_scara
from pointgrasp.control.servo import ServoError, ServoParams
from pointgrasp.errors import ParameterError, PerceptionError, PointgraspError
from pointgrasp.markers.detection import MarkerDetector, MarkerFrame
from pointgrasp.markers.overlay import draw_markers
from pointgrasp.perception.cloud import organized_cloud
from pointgrasp.perception.overlay import draw_overlay, write_image
from pointgrasp.perception.patches import PatchParams
from pointgrasp.perception.scene import DetectedObject, PerceptionParams, Scene, perceive
from pointgrasp.tasks.calibrate import (
    axis_from_record,
    bring_into_view,
    calibrate_rig,
    check_stored,
    corrected_camera,
    estimate_backlash,
    rezero_height,
)
from pointgrasp.tasks.rigs import OpenRig
from pointgrasp.tasks.signals import signals_deferred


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


# Small objects at the far edge of the table (a 32 mm cube or a 34 mm cylinder 1.2 m away)
# make side patches of 5-25 grid pixels, which the general default of 25 drops.
RUN_PERCEPTION = PerceptionParams(patches=PatchParams(min_patch_pixels=5))


def json_ready(value):
    """``value`` with NaN and infinities as None: JSON has no NaN."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


MIN_CHECK_POINTS = 20    # object points in view below which the lift cannot be checked


class RunError(PointgraspError):
    """The run cannot start: it has no calibration yet."""


@dataclass(frozen=True)
class RunParams:
    """How a grasp run moves (lengths in m, angles in rad).

    Attributes
    ----------
    tolerance : float
        Servo tolerance on the marker position.
    max_iterations : int
        Servo moves per approach.
    clearance : float
        Height of the fingertips above the tallest object while moving over the table.
    grip_depth : float
        Share of the finger length that reaches down the object's side.
    min_tip_height : float
        The fingertips never go lower than this above the table.
    opening_margin : float
        The gripper opens this much wider than the planned grasp width.
    place_gap : float
        Height of the held object's base above the table when it is released.
    park_margin : float
        For perception the arm folds behind the camera, the shoulder this short of its
        limit.
    max_object_height : float
        Taller "objects", and those not standing on the table, are parts of the arm or
        the room, not things to grasp.
    lifted_fraction : float
        The object has left the table when fewer than this share of the points it had
        remain in its former volume.
    retries : int
        Further attempts at an object that vision saw still on the table.
    reach_margin : float
        Kept from the elbow's limits when judging what is in reach: the firmware's joint
        belief is off by the unknown start.
    max_grasp_error : float
        A servo that ends further than this from the approach point (vision) is not
        grasped from.
    """

    tolerance: float = 0.001
    max_iterations: int = 10
    clearance: float = 0.03
    grip_depth: float = 0.75
    min_tip_height: float = 0.006
    opening_margin: float = 0.015
    place_gap: float = 0.004
    park_margin: float = math.radians(4.0)
    max_object_height: float = 0.25
    lifted_fraction: float = 0.3
    retries: int = 1
    reach_margin: float = math.radians(10.0)
    max_grasp_error: float = 0.004


@dataclass
class Pick:
    """One object's pick: what was planned, how the servo went, and what vision saw.

    ``object`` numbers the objects in the order they were picked (largest first).

    ``final_error_mm`` is the servo's last marker error above the object (vision);
    ``grasped``: vision saw the object leave the table; ``placed``: vision saw it on
    its target marker afterwards.
    """

    object: int
    center: list[float]          # the object's box centre when planned, camera frame (m)
    shape_mm: list[float]
    width_mm: float
    target_marker: int | None
    servo_iterations: int = 0
    final_error_mm: float | None = None
    tool_angle_deg: float | None = None
    attempts: int = 0
    grasped: bool = False
    placed: bool = False
    reason: str = ""

    def to_dict(self) -> dict:
        return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(self).items()}


@dataclass
class _Planned:
    """A grasp in the run's terms: camera-frame points on the table and heights above it."""

    obj: DetectedObject
    table_point: np.ndarray      # the grasp point dropped onto the table, camera frame (m)
    top: float                   # object's top above the table (m)
    grasp_tip: float             # fingertip height when closing (m)
    opening: float               # gripper opening (m)


@dataclass
class _Seen:
    """One look at the parked scene: perception and the target markers on the table."""

    scene: Scene
    objects: list[DetectedObject]
    targets: dict[int, np.ndarray] = field(default_factory=dict)


class GraspRun:
    """A grasp run on an open SCARA rig, writing its record into ``folder``.

    Parameters
    ----------
    rig : OpenRig
        The rig (``pointgrasp.tasks.rigs.open_rig``); its arm must start with the marker in view.
    folder : path
        The run folder: ``frames/`` (dataset layout), ``overlays/``, ``calibration.json``,
        ``log.txt``, and ``run.json`` when the run ends.
    params : RunParams, optional
    perception : PerceptionParams, optional
        Defaults to ``RUN_PERCEPTION``; the gripper's opening comes from the rig file.
    seed : int
        Seeds perception and calibration.
    progress : callable, optional
        Called with each log line (a progress display).
    """

    def __init__(self, rig: OpenRig, folder: str | Path, params: RunParams | None = None,
                 perception: PerceptionParams | None = None, seed: int = 0, progress=None):
        if rig.spec.kind != "scara":
            raise ParameterError(f"grasp runs drive SCARA rigs; {rig.spec.name} is a "
                                 f"{rig.spec.kind} (its servoing is `experiment dobot`)")
        self.rig, self.spec = rig, rig.spec
        self.camera = rig.camera          # with the calibrated depth bend taken out, later
        self.params = params or RunParams()
        base = perception or RUN_PERCEPTION
        self.perception = replace(base, grasp=replace(
            base.grasp, max_width=self.spec.gripper_max_width,
            clearance=self.params.opening_margin))
        self.seed = seed
        self.progress = progress
        self.folder = Path(folder)
        self.files = OwnedFolder(self.folder)   # what --overwrite may remove later
        self._log = self.files.claim(self.folder / "log.txt").open("a", buffering=1)
        self._frames: DatasetWriter | None = None
        self._frame_count = 0
        target_sizes = {self.spec.marker.id + 1 + k: TARGET_MARKER_SIZE
                        for k in range(TARGET_MARKERS_MAX)}
        self.detector = MarkerDetector(self.spec.marker.dictionary, self.spec.marker.size,
                                       sizes=target_sizes)
        self.calibration: AxisCalibration | None = None
        self.calibration_summary: dict = {}
        self.compensator = BacklashCompensator({j.name: j.backlash for j in self.spec.joints})
        self.picks: list[Pick] = []
        self.stopped = ""
        self._view_pose: dict[str, float] | None = None
        self._used_targets: dict[int, np.ndarray] = {}

    # --- the record --------------------------------------------------------------------------
    def log(self, message: str) -> None:
        line = f"{time.strftime('%H:%M:%S')} {message}"
        self._log.write(line + "\n")
        if self.progress is not None:
            self.progress(message)

    def _capture(self, name: str):
        """Read a frame, store it in ``frames/`` and return it with its id."""
        frame = self.camera.read()
        frame_id = f"{self._frame_count:04d}-{name}"
        self._frame_count += 1
        if self._frames is None:
            from drivers.record import camera_depth_scale

            self._frames = DatasetWriter(self.folder / "frames", frame.intrinsics,
                                         camera_depth_scale(self.rig.camera), owner=self.files)
        frame = replace(frame, id=frame_id)
        self._frames.write(frame)
        return frame

    def report(self) -> dict:
        """``run --json``: the calibration, the picks and why the run stopped (if it did)."""
        return json_ready({"calibration": self.calibration_summary,
                           "picks": [p.to_dict() for p in self.picks],
                           "stopped": {"reason": self.stopped} if self.stopped else None,
                           "folder": str(self.folder)})

    def stop(self, reason: str) -> None:
        """Stop the arm first (best effort), then note why the run ended."""
        self.stopped = self.stopped or reason
        with signals_deferred():
            try:
                self.rig.robot.stop()
            except DriverError:
                pass
            self.log(f"stopped: {self.stopped}; the arm was told to stop")

    def close(self) -> None:
        """Write ``run.json`` (a signal meanwhile waits until it is written) and the log."""
        with signals_deferred():
            self.files.write_json(self.folder / "run.json", self.report())
            self._log.close()

    def __enter__(self) -> GraspRun:
        return self

    def __exit__(self, exc_type, exc, traceback) -> None:
        """Leaving on any exception (a signal, a bad file) stops the arm, then the record
        is written with the reason; the exception goes on."""
        try:
            if exc_type is not None:
                self.stop(str(exc) or exc_type.__name__)
        finally:
            self.close()

    # --- calibration -------------------------------------------------------------------------
    def calibrate(self, stored: str | Path | None = None, method: str = "least_squares") -> None:
        """Load the calibration at ``stored`` if it still holds, else calibrate (and store it
        there too). The calibration used is copied into the run folder."""
        record: CalibrationRecord | None = None
        if stored is not None:
            record, reason = check_stored(stored, self.rig)
            self.log(f"calibration {stored}: {reason}")
        status = "loaded"
        if record is None:
            self.log(f"calibrating ({method})")
            try:
                record, summary = calibrate_rig(self.rig, self.detector, method, self.seed)
            except CalibrationError as exc:
                raise PerceptionError(f"calibration failed: {exc}") from None
            if stored is not None:
                write_calibration(stored, record)
            status = "calibrated"
            self.calibration_summary = summary
        self.calibration = axis_from_record(record)
        self.camera = corrected_camera(self.rig.camera, record)
        write_calibration(self.files.claim(self.folder / "calibration.json"), record)
        self.calibration_summary = {"status": status, "method": record.method,
                                    **self.calibration_summary,
                                    "z_axis": self.calibration.z_axis.tolist(),
                                    "point": self.calibration.point.tolist()}
        self.log(f"calibration {status}: {record.method}")

    # --- moves -------------------------------------------------------------------------------
    def _move(self, delta: dict[str, float]) -> None:
        """A joint move with backlash compensation; refused moves say which limit."""
        self.compensator.move(self.rig.robot, delta)

    def _take_up_backlash(self) -> None:
        """Paper 002: a first move of every joint the positive way, so directions are known."""
        self.compensator.take_up(self.rig.robot, {"shoulder": math.radians(2),
                                                  "elbow": math.radians(2), "z": 0.005})

    def _rezero_height(self) -> None:
        heights = rezero_height(self.rig.robot, self.camera, self.detector, self.spec)
        if heights is not None:
            believed, seen = heights
            self.calibration_summary["z_rezeroed_mm"] = {"believed": 1000 * believed,
                                                         "seen": 1000 * seen}
            self.log(f"z re-zeroed by vision: the firmware believed the fingertips "
                     f"{believed * 1000:.1f} mm up, the camera sees {seen * 1000:.1f} mm")

    def _measure_backlash(self) -> None:
        """Replace the rig file's backlash of the shoulder and elbow by what the camera
        sees (paper 002 configures it; it grows as the gears wear)."""
        measured = estimate_backlash(self.rig.robot, self.camera, self.detector, self.spec,
                                     self.calibration)
        report = {}
        for name, estimate in measured.items():
            self.compensator.backlash[name] = estimate["backlash"]
            report[name] = {"measured": math.degrees(estimate["backlash"]),
                            "sigma": math.degrees(estimate["sigma"]),
                            "rig_file": math.degrees(self.spec.joint(name).backlash)}
        self.calibration_summary["backlash_deg"] = report
        self.log("backlash " + ", ".join(f"{n} {r['measured']:.2f}° (rig file "
                                         f"{r['rig_file']:.2f}°)" for n, r in report.items()))

    def _servo(self, target: np.ndarray):
        elbow_sign = self._elbow_sign()
        return servo_scara(self.rig.robot, self.camera, self.detector, self.spec,
                           self.calibration, target, compensator=self.compensator,
                           elbow_sign=elbow_sign,
                           params=ServoParams(tolerance=self.params.tolerance,
                                              max_iterations=self.params.max_iterations))

    def _elbow_sign(self) -> float:
        logical = getattr(self.rig.robot, "logical", None)
        return math.copysign(1.0, logical["elbow"]) if logical else 1.0

    def _park(self) -> None:
        """Fold the arm out of the camera's view for perception (see :func:`fold_away`),
        remembering where it was."""
        logical = getattr(self.rig.robot, "logical", None)
        if logical is None:           # a robot that keeps no joint belief is not parked
            self._view_pose = None
            return
        move = fold_away(self.spec, logical, self.params.park_margin)
        self._view_pose = {name: -value for name, value in move.items()}
        self._move(move)

    def _unpark(self) -> None:
        if self._view_pose is not None:
            self._move(self._view_pose)
            self._view_pose = None

    # --- vision ------------------------------------------------------------------------------
    def _height(self, points: np.ndarray, scene: Scene) -> np.ndarray:
        return points @ scene.plane.normal + scene.plane.offset

    def look(self, name: str) -> _Seen:
        """Park, read a frame, perceive the objects and the target markers on the table."""
        self._park()
        try:
            frame = self._capture(name)
            scene = perceive(frame, self.perception, seed=self.seed)
            markers = self.detector.measure(frame)
            targets = {i: m.position for i, m in markers.markers.items()
                       if i != self.spec.marker.id}
            objects = [obj for obj in scene.objects if self._graspable(obj, scene)]
            self._overlay(frame, scene, markers)
        finally:
            self._unpark()
        return _Seen(scene, objects, targets)

    def _graspable(self, obj: DetectedObject, scene: Scene) -> bool:
        """Whether a detected object stands on the table and is not too tall to be one."""
        heights = self._height(obj.box.corners(), scene)
        return heights.min() < self.perception.grasp.base_snap and \
            heights.max() < self.params.max_object_height

    def _overlay(self, frame: RGBDFrame, scene: Scene, markers: MarkerFrame) -> None:
        image = draw_overlay(frame, scene)
        marked = draw_markers(replace(frame, color=image), markers)
        write_image(self.files.claim(self.folder / "overlays" / f"{frame.id}.png"), marked)

    def _points_in(self, points: np.ndarray, planned: _Planned, scene: Scene) -> int:
        """How many of ``points`` (N, 3, camera frame) lie in the object's former volume
        (its box, trimmed at the table)."""
        box = planned.obj.box
        local = (points - box.center) @ box.rotation
        inside = np.all(np.abs(local[:, :2]) <= box.size[:2] / 2 * 0.9, axis=1)
        height = self._height(points, scene)
        inside &= (height > 0.015) & (height < planned.top - 0.005)
        return int(np.count_nonzero(inside))

    def _across(self, a: np.ndarray, b: np.ndarray, scene: Scene) -> float:
        """Distance (m) between two camera-frame points along the table."""
        offset = a - b
        return float(np.linalg.norm(offset - (offset @ scene.plane.normal) * scene.plane.normal))

    def _still_on_table(self, planned: _Planned, seen: _Seen) -> bool:
        """Vision: are the object's points still where it stood (after lifting)? The arm
        is parked for the look, else the gripper above the spot hides it."""
        scene = seen.scene
        before = self._points_in(scene.cloud.valid_points(), planned, scene)
        self._park()
        try:
            cloud = organized_cloud(self._capture("check"), self.perception.stride,
                                    self.perception.z_range)
            after = self._points_in(cloud.valid_points(), planned, scene)
        finally:
            self._unpark()
        if before < MIN_CHECK_POINTS:
            # Too little of the object was in view to compare: the check after placing
            # (is it on the target?) is then the only one.
            self.log(f"lift check not possible: {before} points of the object in view")
            return False
        self.log(f"lift check: {after} of {before} points remain where the object stood")
        return after >= self.params.lifted_fraction * before

    # --- planning ----------------------------------------------------------------------------
    def plan(self, obj: DetectedObject, scene: Scene) -> _Planned:
        """Heights and the opening for a grasp of ``obj``; why not, as a ParameterError."""
        grasp, params = obj.grasp, self.params
        if not grasp.feasible:
            raise ParameterError(f"the object is {grasp.width * 1000:.0f} mm across its "
                                 f"narrowest grasp: wider than the gripper opens "
                                 f"({self.spec.gripper_max_width * 1000:.0f} mm less a "
                                 f"{params.opening_margin * 1000:.0f} mm margin)")
        n = scene.plane.normal
        table_point = grasp.position - self._height(grasp.position[None], scene)[0] * n
        self._check_reach(table_point, "the object")
        top = float(self._height(obj.box.corners(), scene).max())
        grasp_tip = max(params.min_tip_height, top - params.grip_depth * self.spec.finger_length)
        opening = grasp.width + params.opening_margin      # feasible: within the gripper
        return _Planned(obj, table_point, top, grasp_tip, opening)

    def reach(self) -> tuple[float, float]:
        """Distances (m) from the shoulder axis the wrist can reach: the elbow's limits,
        less what the firmware's belief may be off by, bound the near side."""
        a1, a2 = self.spec.links["a1"], self.spec.links["a2"]
        lo, hi = self.spec.joint("elbow").limits
        elbow = min(abs(lo), abs(hi)) - self.params.reach_margin
        near = math.sqrt(a1 * a1 + a2 * a2 + 2 * a1 * a2 * math.cos(elbow))
        return near, a1 + a2 - 0.01

    def _check_reach(self, table_point: np.ndarray, what: str) -> None:
        radius = float(np.linalg.norm(self.calibration.radial(table_point)))
        near, far = self.reach()
        if not near <= radius <= far:
            raise ParameterError(f"{what} is {radius * 1000:.0f} mm from the shoulder axis: "
                                 f"outside the workspace ({near * 1000:.0f}-{far * 1000:.0f} "
                                 f"mm)")

    def _marker_target(self, table_point: np.ndarray, tip_height: float) -> np.ndarray:
        """Where the marker must be for the fingertips to be ``tip_height`` above
        ``table_point`` (camera frame, m)."""
        return table_point + (tip_height + self.spec.marker.height_above_tool_tip) * \
            self.calibration.z_axis

    def _z_move(self, change: float) -> None:
        """Move the vertical joint by ``change`` (m), stopping short of the lower limit the
        firmware keeps: its belief of z is off by the unknown start, so a grasp planned
        low may end a little higher than planned."""
        logical = getattr(self.rig.robot, "logical", None)
        if logical is not None and change < 0:
            floor = self.spec.joint("z").limits[0] + 0.001
            if logical["z"] + change < floor:
                self.log(f"z stops {(floor - logical['z'] - change) * 1000:.1f} mm short of "
                         f"the planned height at the firmware's lower limit")
                change = min(0.0, floor - logical["z"])
        self._move({"z": change})

    # --- one pick ----------------------------------------------------------------------------
    def pick(self, index: int, seen: _Seen, planned: _Planned, target_id: int,
             target: np.ndarray, pick: Pick) -> bool:
        """Approach, grasp, lift, check, and when the object left the table carry it to
        the target marker and release it; True when vision saw it leave the table.

        An approach that ends more than ``max_grasp_error`` off (vision) is not grasped
        from: the attempt fails and the run looks again."""
        scene, params = seen.scene, self.params
        tallest = max([self._height(o.box.corners(), scene).max() for o in seen.objects]
                      + [planned.top])
        approach_tip = tallest + params.clearance
        robot = self.rig.robot
        self.log(f"object {index}: servo above it (tip {approach_tip * 1000:.0f} mm up)")
        robot.set_gripper(planned.opening)
        marker_target = self._marker_target(planned.table_point, approach_tip)
        result = self._servo(marker_target)
        pick.servo_iterations += result.iterations
        pick.final_error_mm = 1000 * result.final_error
        if not result.converged:
            if result.final_error > params.max_grasp_error:
                self.log(f"object {index}: {result.reason}: not grasping from "
                         f"{result.final_error * 1000:.1f} mm off")
                return False
            self.log(f"object {index}: {result.reason}; grasping from "
                     f"{result.final_error * 1000:.1f} mm off")
        angle = scara_tool_angle(self.calibration.z_axis, self.calibration.point,
                                 marker_target, planned.obj.grasp.closing,
                                 self.spec.links["a1"], self.spec.links["a2"],
                                 self._elbow_sign(), self.spec.tool_limits)
        pick.tool_angle_deg = math.degrees(angle)
        robot.rotate_tool(angle)                              # eq 14
        self._z_move(planned.grasp_tip - approach_tip)
        robot.set_gripper(0.0)
        carry_tip = tallest + params.clearance + planned.grasp_tip
        self._z_move(carry_tip - planned.grasp_tip)
        if self._still_on_table(planned, seen):
            self.log(f"object {index}: still on the table after lifting")
            robot.set_gripper(self.spec.gripper_max_width)
            self._z_move(approach_tip - carry_tip)
            return False
        self.log(f"object {index}: lifted; carrying it to marker {target_id}")
        place_tip = planned.grasp_tip + params.place_gap
        result = self._servo(self._marker_target(target, carry_tip))
        pick.servo_iterations += result.iterations
        if not result.converged:
            self.log(f"object {index}: {result.reason}; placing from "
                     f"{result.final_error * 1000:.1f} mm off")
        self._z_move(place_tip - carry_tip)
        robot.set_gripper(self.spec.gripper_max_width)
        self._z_move(carry_tip - place_tip)
        robot.rotate_tool(self.spec.tool_limits[0])
        return True

    def _on_target(self, seen: _Seen, target: np.ndarray, height: float) -> bool:
        """Vision: an object of about ``height`` stands on the target marker."""
        for obj in seen.objects:
            top = self._height(obj.box.corners(), seen.scene).max()
            if self._across(obj.box.center, target, seen.scene) < 0.03 and \
                    abs(top - height) < 0.02:
                return True
        return False

    def run(self, after_place=None) -> list[Pick]:
        """Pick every object on the table and place each on a free target marker.

        Parameters
        ----------
        after_place : callable, optional
            Called with each placed :class:`Pick` once vision has checked it; returning
            True says its target marker was cleared for the next object (an experiment
            taking the object away).

        Returns the picks; a robot fault or a stop ends the run early (``stopped`` says
        why) with the robot stopped and everything recorded so far kept.
        """
        if self.calibration is None:
            raise RunError("calibrate (or load a calibration) before running")
        attempted: list[np.ndarray] = []
        index = 0
        last: tuple[Pick, np.ndarray, float] | None = None
        active: Pick | None = None            # the pick under way, which a fault ends
        try:
            bring_into_view(self.rig.robot, self.camera, self.detector,
                            self.spec.marker.id)
            self._rezero_height()
            self._take_up_backlash()
            self._measure_backlash()
            seen = self.look("scene")
            self.log(f"{len(seen.objects)} objects and target markers "
                     f"{sorted(seen.targets)} in view")
            while True:
                if last is not None:
                    pick, target, height = last
                    pick.placed = self._on_target(seen, target, height)
                    self.log(f"object {pick.object}: "
                             f"{'placed' if pick.placed else 'not seen on its target'}")
                    last = None
                    if after_place is not None and after_place(pick):
                        del self._used_targets[pick.target_marker]
                        seen = self.look("scene")
                obj = self._next_object(seen, attempted)
                if obj is None:
                    break
                attempted.append(obj.box.center)
                pick = Pick(index, [round(float(v), 4) for v in obj.box.center],
                            [round(1000 * s, 1) for s in obj.box.size],
                            round(1000 * obj.grasp.width, 1), None)
                self.picks.append(pick)
                index += 1
                free = {}
                for i, p in seen.targets.items():
                    try:
                        self._check_reach(p, f"target marker {i}")
                    except (ParameterError, OutOfReachError) as exc:
                        self.log(str(exc))
                        continue
                    if i not in self._used_targets:
                        free[i] = p
                try:
                    planned = self.plan(obj, seen.scene)
                    if not free:
                        raise ParameterError("no free target marker in reach to place it on")
                except (ParameterError, OutOfReachError) as exc:
                    pick.reason = str(exc)
                    self.log(f"object {pick.object}: skipped: {exc}")
                    continue
                target_id = min(free)
                pick.target_marker = target_id
                active = pick
                seen = self._grasp_with_retry(pick, seen, planned, target_id, free[target_id])
                active = None
                if pick.grasped:
                    self._used_targets[target_id] = free[target_id]
                    last = (pick, free[target_id], planned.top)
                seen = self.look("scene")
        except (ServoError, DriverError, JointLimitError, PerceptionError,
                ParameterError) as exc:
            if active is not None and not active.reason:
                active.reason = str(exc)
            self.stop(str(exc))
        return self.picks

    def _grasp_with_retry(self, pick: Pick, seen: _Seen, planned: _Planned, target_id: int,
                          target: np.ndarray) -> _Seen:
        """Grasp, and when vision sees the object still on the table, look and try again."""
        for attempt in range(1 + self.params.retries):
            pick.attempts = attempt + 1
            if self.pick(pick.object, seen, planned, target_id, target, pick):
                pick.grasped = True
                return seen
            if attempt == self.params.retries:
                break
            seen = self.look("retry")
            again = self._nearest(seen.objects, planned.obj.box.center)
            if again is None:
                pick.reason = "the object was no longer seen after a failed grasp"
                return seen
            try:
                planned = self.plan(again, seen.scene)
            except (ParameterError, OutOfReachError) as exc:
                pick.reason = f"after a failed grasp: {exc}"
                return seen
        pick.reason = f"still on the table after {pick.attempts} attempts"
        return seen

    @staticmethod
    def _nearest(objects: list[DetectedObject], center: np.ndarray, within: float = 0.04):
        best = min(objects, key=lambda o: np.linalg.norm(o.box.center - center), default=None)
        if best is None or np.linalg.norm(best.box.center - center) > within:
            return None
        return best

    def _next_object(self, seen: _Seen, attempted: list[np.ndarray]) -> DetectedObject | None:
        """The largest object not yet attempted and not standing on a used target."""
        for obj in seen.objects:
            if any(np.linalg.norm(obj.box.center - c) < 0.04 for c in attempted):
                continue
            if not any(self._across(obj.box.center, target, seen.scene) < 0.05
                       for target in self._used_targets.values()):
                return obj
        return None
