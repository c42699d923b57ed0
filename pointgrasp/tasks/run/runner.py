"""The grasp run: calibrate, then pick every object and place it on a free target marker.

:class:`GraspRun` composes the stages: a :class:`~.plan.Planner` (what to pick and how),
:class:`~.checks.Checks` (what is not attempted), a :class:`~.pick.Picker` (the arm's
side of each pick) and a :class:`~.report.RunRecord` (the run folder).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from calibration.scara import AxisCalibration, CalibrationError
from calibration.store import CalibrationRecord, write_calibration
from drivers.errors import DriverError, OutOfReachError
from drivers.rigs import TARGET_MARKER_SIZE, TARGET_MARKERS_MAX
from drivers.robots.base import JointLimitError
from pointgrasp.control.backlash import BacklashCompensator
from pointgrasp.control.servo import ServoError
from pointgrasp.errors import ParameterError, PerceptionError, PointgraspError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.perception.scene import DetectedObject, PerceptionParams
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
from pointgrasp.tasks.run.checks import Checks
from pointgrasp.tasks.run.pick import Picker, on_target
from pointgrasp.tasks.run.plan import (
    RUN_PERCEPTION,
    Planned,
    Planner,
    RunParams,
    Seen,
    nearest,
    run_perception,
)
from pointgrasp.tasks.run.report import Pick, RunRecord, run_report
from pointgrasp.tasks.signals import signals_deferred

# What ends a run early, with the arm stopped and the record kept.
RUN_FAULTS = (ServoError, DriverError, JointLimitError, PerceptionError, ParameterError)


class RunError(PointgraspError):
    """The run cannot start: it has no calibration yet."""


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
        self.perception = run_perception(perception or RUN_PERCEPTION, self.spec, self.params)
        self.seed = seed
        self.folder = Path(folder)
        self.record = RunRecord(self.folder, rig.camera, progress)
        target_sizes = {self.spec.marker.id + 1 + k: TARGET_MARKER_SIZE
                        for k in range(TARGET_MARKERS_MAX)}
        self.detector = MarkerDetector(self.spec.marker.dictionary, self.spec.marker.size,
                                       sizes=target_sizes)
        self.calibration: AxisCalibration | None = None
        self.calibration_summary: dict = {}
        self.compensator = BacklashCompensator({j.name: j.backlash for j in self.spec.joints})
        self.picks: list[Pick] = []
        self.stopped = ""
        self._used_targets: dict[int, np.ndarray] = {}
        self._under_way: Pick | None = None        # the pick a fault ends
        # The stages, composed once the calibration is known (:meth:`run`).
        self._planner: Planner | None = None
        self._checks: Checks | None = None
        self._picker: Picker | None = None

    # --- the record ------------------------------------------------------------------------
    def log(self, message: str) -> None:
        """A line in ``log.txt`` and to the progress display."""
        self.record.log(message)

    def report(self) -> dict:
        """``run --json``: the calibration, the picks and why the run stopped (if it did)."""
        return run_report(self.calibration_summary, self.picks, self.stopped, self.folder)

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
            self.record.close(self.report())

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

    # --- calibration -----------------------------------------------------------------------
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
        self.record.write_calibration(record)
        self.calibration_summary = {"status": status, "method": record.method,
                                    **self.calibration_summary,
                                    "z_axis": self.calibration.z_axis.tolist(),
                                    "point": self.calibration.point.tolist()}
        self.log(f"calibration {status}: {record.method}")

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

    # --- the run ---------------------------------------------------------------------------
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
        self._planner = Planner(self.spec, self.params, self.perception, self.calibration)
        self._checks = Checks(self._planner, self.log)
        self._picker = Picker(self.rig, self.camera, self.detector, self.compensator,
                              self._planner, self.record, self.seed)
        self._under_way = None
        try:
            self._prepare()
            self._pick_all(after_place)
        except RUN_FAULTS as exc:
            if self._under_way is not None and not self._under_way.reason:
                self._under_way.reason = str(exc)
            self.stop(str(exc))
        return self.picks

    def _prepare(self) -> None:
        """The marker in view, z re-zeroed by vision, the backlash taken up and measured."""
        bring_into_view(self.rig.robot, self.camera, self.detector, self.spec.marker.id)
        self._rezero_height()
        self._picker.take_up_backlash()
        self._measure_backlash()

    def _pick_all(self, after_place) -> None:
        """Pick the objects largest first, each looked at anew after the one before."""
        seen = self._picker.look("scene")
        self.log(f"{len(seen.objects)} objects and target markers "
                 f"{sorted(seen.targets)} in view")
        attempted: list[np.ndarray] = []
        while (obj := self._planner.next_object(seen, attempted, self._used_targets)) \
                is not None:
            attempted.append(obj.box.center)
            pick = Pick.of(len(self.picks), obj)
            self.picks.append(pick)
            chosen = self._choose(pick, obj, seen)
            if chosen is None:
                continue                    # skipped: nothing moved, the look still holds
            planned, target_id, target = chosen
            pick.target_marker = target_id
            self._under_way = pick
            self._grasp_with_retry(pick, seen, planned, target_id, target)
            self._under_way = None
            if pick.grasped:
                self._used_targets[target_id] = target
            seen = self._picker.look("scene")
            if pick.grasped:
                seen = self._check_placed(pick, target, planned.top, seen, after_place)

    def _choose(self, pick: Pick, obj: DetectedObject, seen: Seen
                ) -> tuple[Planned, int, np.ndarray] | None:
        """The plan and the target marker (id, position) for ``obj``; None when it is
        skipped, with the reason in ``pick``."""
        free = self._checks.free_targets(seen.targets, self._used_targets)
        try:
            planned = self._checks.grasp(self._planner.plan(obj, seen.scene))
            target_id = self._checks.target(free)
        except (ParameterError, OutOfReachError) as exc:
            pick.reason = str(exc)
            self.log(f"object {pick.object}: skipped: {exc}")
            return None
        return planned, target_id, free[target_id]

    def _grasp_with_retry(self, pick: Pick, seen: Seen, planned: Planned, target_id: int,
                          target: np.ndarray) -> None:
        """Grasp, and when vision sees the object still on the table, look and try again."""
        for attempt in range(1 + self.params.retries):
            pick.attempts = attempt + 1
            if self._picker.pick_and_place(pick, seen, planned, target_id, target):
                pick.grasped = True
                return
            if attempt == self.params.retries:
                break
            seen = self._picker.look("retry")
            again = nearest(seen.objects, planned.obj.box.center)
            if again is None:
                pick.reason = "the object was no longer seen after a failed grasp"
                return
            try:
                planned = self._checks.grasp(self._planner.plan(again, seen.scene))
            except (ParameterError, OutOfReachError) as exc:
                pick.reason = f"after a failed grasp: {exc}"
                return
        pick.reason = f"still on the table after {pick.attempts} attempts"

    def _check_placed(self, pick: Pick, target: np.ndarray, height: float, seen: Seen,
                      after_place) -> Seen:
        """Vision: did the placed object arrive on its target? ``after_place`` may clear
        the target, and the scene is looked at again."""
        pick.placed = on_target(seen, target, height)
        self.log(f"object {pick.object}: {'placed' if pick.placed else 'not seen on its target'}")
        if after_place is not None and after_place(pick):
            del self._used_targets[pick.target_marker]
            seen = self._picker.look("scene")
        return seen
