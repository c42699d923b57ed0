"""Paper 002's servoing experiment (Table 1) on the simulated VICRA
(:func:`servo_experiment`)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from calibration.scara import AxisCalibration, CalibrationError
from drivers.sim import SimRig, TargetMarker, load_rig
from pointgrasp.apps.experiments.common import (
    MARKER_HEIGHT_ABOVE_TARGET,
    ServoRecord,
    bend_corrected_camera,
    laser_error_mm,
    random_spot,
    reaim_camera,
)
from pointgrasp.control.backlash import BacklashCompensator
from pointgrasp.control.scara import servo_scara
from pointgrasp.control.servo import ServoError, ServoParams
from pointgrasp.errors import PerceptionError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.tasks.calibrate import (
    calibrate_least_squares,
    capture_scara,
    measure_marker,
    rezero_height,
)
from pointgrasp.tasks.camera_correction import CorrectedCamera
from pointgrasp.tasks.run import fold_away

PAPER_002_TABLE_1 = {"mean_error_mm": 3.65, "fraction_under_5mm": 0.8767}


class _Calibrated(NamedTuple):
    """A calibrated rig ready to servo: its depth-corrected camera, the detector, the
    shoulder axis (camera frame), the compensator with the backlash taken up and the
    target marker's id."""

    camera: CorrectedCamera
    detector: MarkerDetector
    calibration: AxisCalibration
    compensator: BacklashCompensator
    target_id: int


def servo_experiment(trials: int = 75, seed: int = 0, calibrations: int = 5,
                     tolerance: float = 0.001, progress: Callable[[int], None] | None = None,
                     ) -> dict:
    """Paper 002's Table 1 on the simulated VICRA: calibrations x target markers.

    Each calibration is a new rig (realistic profile) with the camera re-aimed by up to
    4 degrees; after it, one target marker is laid at random spots of the workspace and
    the end-effector marker is servoed 0.2 m above it (as in the paper, the tool tip is
    not brought down). The error is the paper's: where the tool axis meets the table
    (the laser point), against the target's centre, from the simulator's truth.
    ``progress(1)`` is called after each servo run that ends with an error measured.
    """
    rng = np.random.default_rng(seed)
    rig = load_rig("vicra")
    per_calibration = int(math.ceil(trials / calibrations))
    record = ServoRecord()
    done = 0
    for _ in range(calibrations):
        if done >= trials:
            break
        sim = SimRig(rig, seed=int(rng.integers(2**31)), objects=0,
                     targets=[TargetMarker(rig.marker.id + 1, (0.45, -0.2))])
        try:
            reaim_camera(sim, rng, 4.0)
            session = _calibrate(sim, record.failures)
            if session is None:
                continue
            for _ in range(min(per_calibration, trials - done)):
                done += 1
                if not _servo_to_target(sim, session, rng, tolerance, record, progress):
                    break                              # the robot was stopped
        finally:
            sim.close()
    return {"trials": len(record.errors), "calibrations": calibrations, "seed": seed,
            "tolerance_mm": 1000 * tolerance,
            "marker_height_above_target_m": MARKER_HEIGHT_ABOVE_TARGET, **record.stats(),
            "errors_mm": record.rounded_errors(), "failures": record.failures,
            "paper": PAPER_002_TABLE_1}


def _calibrate(sim: SimRig, failures: list[dict]) -> _Calibrated | None:
    """Calibrate the rig by least squares, re-zero its height and take up the backlash;
    None (the failure recorded) when the calibration fails."""
    rig = sim.rig
    target_id = rig.marker.id + 1
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size,
                              sizes={target_id: sim.targets[0].size})
    sim.robot.move_joints({"shoulder": math.radians(-12)})   # the marker into view
    try:
        camera = bend_corrected_camera(sim)
        calibration = calibrate_least_squares(
            capture_scara(sim.robot, camera, detector, rig.marker.id))
        sim.robot.move_joints({"shoulder": math.radians(-13)})   # marker in mid-view
        rezero_height(sim.robot, camera, detector, rig)
    except (PerceptionError, CalibrationError) as exc:
        failures.append({"reason": f"calibration: {exc}"})
        return None
    compensator = BacklashCompensator({j.name: j.backlash for j in rig.joints})
    compensator.take_up(sim.robot, {"shoulder": math.radians(2),
                                    "elbow": math.radians(2), "z": 0.005})
    return _Calibrated(camera, detector, calibration, compensator, target_id)


def _target_position(camera, detector: MarkerDetector, target_id: int, frames: int = 4):
    """The target marker's mean centre over ``frames`` frames (camera frame, m), or None."""
    try:
        return measure_marker(camera, detector, target_id, frames)[0]
    except PerceptionError:
        return None


def _servo_to_target(sim: SimRig, session: _Calibrated, rng: np.random.Generator,
                     tolerance: float, record: ServoRecord,
                     progress: Callable[[int], None] | None) -> bool:
    """Lay the target marker at a random spot, find it (folding the arm away if it hides
    it) and servo the marker 0.2 m above it, recording the outcome; False when the
    servo run stopped the robot."""
    rig, robot, target_id = sim.rig, sim.robot, session.target_id
    sim.place_target(target_id, tuple(random_spot(rig, rng, 0.03)))
    seen = _target_position(session.camera, session.detector, target_id)
    if seen is None:                      # the arm hides it: fold it away, look
        fold = fold_away(rig, robot.logical)
        session.compensator.move(robot, fold)
        seen = _target_position(session.camera, session.detector, target_id)
        session.compensator.move(robot, {k: -v for k, v in fold.items()})
    if seen is None:
        record.failures.append({"reason": "target marker not seen"})
        return True
    target = seen + MARKER_HEIGHT_ABOVE_TARGET * session.calibration.z_axis
    try:
        result = servo_scara(robot, session.camera, session.detector, rig,
                             session.calibration, target,
                             params=ServoParams(tolerance=tolerance),
                             compensator=session.compensator,
                             elbow_sign=math.copysign(1.0, robot.logical["elbow"]))
    except (ServoError, PerceptionError) as exc:
        record.failures.append({"reason": str(exc)})
        return not sim.arm.halted
    record.add(laser_error_mm(sim, sim.T_cam_robot, target_id), result.iterations)
    if progress is not None:
        progress(1)
    return True
