"""A Kalman filter that tracks the end-effector marker over frames (beyond paper 002).

State ``x``: the marker centre in the camera frame (m), covariance ``P``. The arm
only moves when the servo loop commands it, so the process model is "stays put"
with a small ``Q``, and :meth:`MarkerTracker.commanded_move` shifts the state by
the move's expected displacement (if known) and widens ``P`` by its uncertainty.
Each measurement's ``R`` is the fused measurement's covariance, elongated along the
optical ray. Measurements whose Mahalanobis distance exceeds the gate are rejected
(outliers, a pose flip, another marker); several rejections in a row mean the
marker really is elsewhere (lost steps), and the track restarts there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.stats import chi2

from pointgrasp.errors import ParameterError
from pointgrasp.markers.detection import MarkerMeasurement


@dataclass(frozen=True)
class TrackUpdate:
    """What one frame did to the track.

    Attributes
    ----------
    status : {"started", "updated", "rejected", "restarted", "coasting"}
        ``coasting``: no measurement this frame; ``rejected``: the measurement failed
        the gate and was ignored.
    position : ndarray, shape (3,)
        Filtered marker centre, camera frame (m).
    covariance : ndarray, shape (3, 3)
    mahalanobis : float or None
        Squared Mahalanobis distance of the measurement from the prediction.
    """

    status: str
    position: np.ndarray
    covariance: np.ndarray
    mahalanobis: float | None = None

    @property
    def sigma(self) -> np.ndarray:
        return np.sqrt(np.diag(self.covariance))


class MarkerTracker:
    """Tracks one marker's centre.

    Parameters
    ----------
    still_sigma : float
        Drift (m) of the marker per frame while the arm is not commanded (vibration).
    gate_probability : float
        Measurements outside this probability mass of the predicted distribution
        (chi-square, 3 degrees of freedom) are rejected.
    max_rejections : int
        Consecutive rejections after which the track restarts at the measurement.
    """

    def __init__(self, still_sigma: float = 2e-4, gate_probability: float = 0.999,
                 max_rejections: int = 3):
        if not still_sigma >= 0 or not 0 < gate_probability < 1 or max_rejections < 1:
            raise ParameterError("still_sigma >= 0, 0 < gate_probability < 1 and "
                                 "max_rejections >= 1 are required")
        self.still_sigma = still_sigma
        self.gate = float(chi2.ppf(gate_probability, df=3))
        self.max_rejections = max_rejections
        self.kf: KalmanFilter | None = None
        self.rejections = 0
        self.rotation: np.ndarray | None = None     # last pose, to resolve IPPE flips

    @property
    def started(self) -> bool:
        return self.kf is not None

    @property
    def position(self) -> np.ndarray:
        """Filtered centre (3,), camera frame (m)."""
        if self.kf is None:
            raise ParameterError("the track has not started: no measurement yet")
        return self.kf.x.ravel().copy()

    @property
    def covariance(self) -> np.ndarray:
        if self.kf is None:
            raise ParameterError("the track has not started: no measurement yet")
        return self.kf.P.copy()

    def commanded_move(self, displacement: np.ndarray | None = None,
                       sigma: float = 0.05) -> None:
        """The servo loop commanded a move: predict where the marker goes.

        Parameters
        ----------
        displacement : ndarray, shape (3,), optional
            Expected displacement of the marker (camera frame, m); None when unknown.
        sigma : float
            Uncertainty (m, each axis) of where the move ends (lost steps, backlash,
            a calibration error); widens the covariance so the next measurement is
            trusted and passes the gate.
        """
        if self.kf is None:
            return
        u = np.zeros(3) if displacement is None else np.asarray(displacement, float)
        self.kf.predict(u=u.reshape(3, 1), Q=np.eye(3) * sigma ** 2)
        self.rejections = 0

    def update(self, measurement: MarkerMeasurement | None) -> TrackUpdate:
        """Fold in one frame's measurement of the marker (None when it was not seen)."""
        if measurement is None:
            if self.kf is None:
                raise ParameterError("the track has not started: no measurement yet")
            self.kf.predict(Q=np.eye(3) * self.still_sigma ** 2)
            return TrackUpdate("coasting", self.position, self.covariance)
        z = measurement.position.reshape(3, 1)
        R = measurement.covariance
        if self.kf is None:
            self._start(measurement)
            return TrackUpdate("started", self.position, self.covariance)
        self.kf.predict(Q=np.eye(3) * self.still_sigma ** 2)
        innovation = z - self.kf.x
        S = self.kf.P + R
        distance = float((innovation.T @ np.linalg.solve(S, innovation))[0, 0])
        if distance > self.gate:
            self.rejections += 1
            if self.rejections >= self.max_rejections:
                self._start(measurement)
                return TrackUpdate("restarted", self.position, self.covariance, distance)
            return TrackUpdate("rejected", self.position, self.covariance, distance)
        self.rejections = 0
        self.kf.update(z, R=R)
        self.rotation = measurement.rotation
        return TrackUpdate("updated", self.position, self.covariance, distance)

    def _start(self, measurement: MarkerMeasurement) -> None:
        kf = KalmanFilter(dim_x=3, dim_z=3)
        kf.F = np.eye(3)
        kf.H = np.eye(3)
        kf.B = np.eye(3)
        kf.x = measurement.position.reshape(3, 1).astype(float)
        kf.P = measurement.covariance.astype(float).copy()
        self.kf = kf
        self.rejections = 0
        self.rotation = measurement.rotation
