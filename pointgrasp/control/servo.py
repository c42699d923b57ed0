"""What both servo loops share: the stop-and-say-why error, the record of a run
(convergence, the grows-three-times stop) and tracked marker measurements."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.frames import Camera
from drivers.robots.base import Robot
from pointgrasp.errors import ParameterError, PointgraspError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.markers.tracker import MarkerTracker


@dataclass(frozen=True)
class ServoParams:
    """How a servo loop runs.

    Attributes
    ----------
    tolerance : float
        Distance (m) between marker and target at which the loop stops.
    max_iterations : int
        Corrective moves at most.
    max_step : float or None
        Largest joint change per iteration (rad, or m for z); bigger steps are scaled.
        None: the loop's own default (1 rad for the SCARA, 10 deg for the Dobot).
    frames : int
        Frames folded into the tracker at each measurement.
    retries : int
        Further frames read, one at a time, when none of the ``frames`` showed the marker.
    speed : float
        Fraction of each joint's configured speed for the moves.
    """

    tolerance: float = 0.001
    max_iterations: int = 10
    max_step: float | None = None
    frames: int = 2
    retries: int = 4
    speed: float = 0.5

    def __post_init__(self) -> None:
        if not (self.max_iterations >= 1 and self.frames >= 1 and self.retries >= 0
                and (self.max_step is None or self.max_step > 0) and self.tolerance > 0):
            raise ParameterError("max_iterations >= 1, frames >= 1, retries >= 0, max_step > 0 "
                                 "and tolerance > 0 are required")


class ServoError(PointgraspError):
    """The servo loop stopped the robot: the target is unreachable, the marker was lost,
    or the error grew instead of shrinking."""


@dataclass
class ServoResult:
    """How a servo run went: iterations, the final error as vision saw it, the history."""

    converged: bool
    iterations: int
    final_error: float
    errors: list[float] = field(default_factory=list)
    reason: str = ""
    grew: int = 0                  # measurements in a row whose error grew

    def add(self, error: float, tolerance: float, robot: Robot) -> bool:
        """Record a measured error (m); True once it is within ``tolerance``.

        Raises
        ------
        ServoError
            When the error has grown, by more than ``tolerance`` each time, three
            measurements in a row; the robot is stopped.
        """
        self.errors.append(error)
        self.final_error = error
        if error <= tolerance:
            self.converged = True
            return True
        # Growth within the tolerance is measurement noise near the goal, not divergence.
        grew = len(self.errors) > 1 and error > self.errors[-2] + tolerance
        self.grew = self.grew + 1 if grew else 0
        if self.grew >= 3:
            robot.stop()
            raise ServoError(f"the servo error grew three times in a row (now "
                             f"{error * 1000:.1f} mm): the robot was stopped")
        return False


def measure_tracked(robot: Robot, camera: Camera, detector: MarkerDetector, marker_id: int,
                    tracker: MarkerTracker, frames: int = 2, retries: int = 4) -> np.ndarray:
    """Fold ``frames`` fresh measurements of marker ``marker_id`` into ``tracker`` and
    return its position (camera frame, m, shape (3,)).

    When none of them shows the marker, up to ``retries`` more frames are read; if the
    marker is still not seen (occluded, out of view), the robot is stopped and
    :class:`ServoError` raised: an old track position is never servoed on.
    """
    seen_frames = 0
    for index in range(frames + retries):
        seen = detector.measure(camera.read()).markers.get(marker_id)
        if seen is not None:
            tracker.update(seen)
            seen_frames += 1
        if seen_frames and index >= frames - 1:
            return tracker.position
    robot.stop()
    raise ServoError(f"marker {marker_id} not seen in {frames + retries} frames (occluded "
                     f"or out of view): the robot was stopped")
