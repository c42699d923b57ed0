"""Corrections fitted after a calibration (paper 001, eq 8).

``x' = a_x x + b_x`` and ``y' = a_y y + b_y`` fitted by least squares between the
values a calibration gives and reference values; and, as an option, a planar affine
map that also absorbs rotation and shear.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.scara import CalibrationError


def _pairs(measured, reference) -> tuple[np.ndarray, np.ndarray]:
    measured, reference = np.asarray(measured, float), np.asarray(reference, float)
    if measured.shape != reference.shape or measured.ndim != 2 or len(measured) < 3:
        raise CalibrationError(f"need >= 3 matching (measured, reference) rows, got "
                               f"{measured.shape} and {reference.shape}")
    if not (np.all(np.isfinite(measured)) and np.all(np.isfinite(reference))):
        raise CalibrationError("a measured or reference value is NaN")
    return measured, reference


@dataclass(frozen=True)
class AxisLinear:
    """Per-axis linear map (eq 8): ``corrected[:, i] = gain[i] * value[:, i] + offset[i]``."""

    gain: np.ndarray
    offset: np.ndarray

    def apply(self, values: np.ndarray) -> np.ndarray:
        return np.asarray(values, float) * self.gain + self.offset

    def to_dict(self) -> dict:
        return {"kind": "axis_linear", "gain": self.gain.tolist(), "offset": self.offset.tolist()}


def fit_axis_linear(measured: np.ndarray, reference: np.ndarray) -> AxisLinear:
    """Least-squares ``a_i, b_i`` per column of ``measured`` (N, D) against ``reference``."""
    measured, reference = _pairs(measured, reference)
    gains, offsets = [], []
    for column in range(measured.shape[1]):
        x = measured[:, column]
        if np.ptp(x) < 1e-9:
            raise CalibrationError(f"axis {column}: all measured values are equal; spread the "
                                   f"points along this axis")
        a, b = np.polyfit(x, reference[:, column], 1)
        gains.append(a)
        offsets.append(b)
    return AxisLinear(np.array(gains), np.array(offsets))


@dataclass(frozen=True)
class PlanarAffine:
    """``corrected = A @ [x, y] + b`` on the first two columns; other columns unchanged."""

    A: np.ndarray
    b: np.ndarray

    def apply(self, values: np.ndarray) -> np.ndarray:
        values = np.array(values, float)
        values[:, :2] = values[:, :2] @ self.A.T + self.b
        return values

    def to_dict(self) -> dict:
        return {"kind": "planar_affine", "A": self.A.tolist(), "b": self.b.tolist()}


def fit_planar_affine(measured: np.ndarray, reference: np.ndarray) -> PlanarAffine:
    """Least-squares affine map of the x-y columns (N, >= 2) onto ``reference``'s."""
    measured, reference = _pairs(measured, reference)
    design = np.column_stack([measured[:, :2], np.ones(len(measured))])
    if np.linalg.matrix_rank(design) < 3:
        raise CalibrationError("the points are collinear: spread them over an area")
    solution, *_ = np.linalg.lstsq(design, reference[:, :2], rcond=None)
    return PlanarAffine(solution[:2].T, solution[2])
