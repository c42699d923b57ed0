"""Corrections fitted after a calibration (paper 001, eq 8).

``x' = a_x x + b_x`` and ``y' = a_y y + b_y`` fitted by least squares between the
values a calibration gives and reference values; and, as an option, a planar affine
map that also absorbs rotation and shear.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.scara import NUMERIC_CONDITION_LIMIT, CalibrationError, DegenerateDataError

# A gain the residual noise leaves uncertain by more than 5 % corrects nothing: the
# points do not span enough of that axis (relative to their own scatter about the fit).
MAX_GAIN_STANDARD_ERROR = 0.05


def _pairs(measured, reference, count: int = 3) -> tuple[np.ndarray, np.ndarray]:
    measured, reference = np.asarray(measured, float), np.asarray(reference, float)
    if measured.shape != reference.shape or measured.ndim != 2:
        raise CalibrationError(f"need matching (measured, reference) rows, got "
                               f"{measured.shape} and {reference.shape}")
    if len(measured) < count:
        raise DegenerateDataError(f"{len(measured)} (measured, reference) rows, fewer than "
                                  f"the {count} needed")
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
        spread = float(np.sqrt(np.sum((x - x.mean()) ** 2)))
        if spread <= max(1.0, float(np.max(np.abs(x)))) / NUMERIC_CONDITION_LIMIT:
            raise DegenerateDataError(f"axis {column}: all {len(x)} measured values are equal "
                                      f"(spread {np.ptp(x):.3g}); spread the points along "
                                      f"this axis")
        a, b = np.polyfit(x, reference[:, column], 1)
        residual = reference[:, column] - (a * x + b)
        error = float(np.sqrt(np.sum(residual ** 2) / (len(x) - 2)) / spread)
        if error > MAX_GAIN_STANDARD_ERROR:
            raise DegenerateDataError(f"axis {column}: the points span too little of it for "
                                      f"their noise: the gain's standard error is {error:.3f}, "
                                      f"above the limit {MAX_GAIN_STANDARD_ERROR:g}; spread "
                                      f"the points along this axis")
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
    spread = np.linalg.svd(measured[:, :2] - measured[:, :2].mean(axis=0), compute_uv=False)
    condition = spread[0] / spread[1] if spread[1] > 0 else np.inf
    if not condition <= NUMERIC_CONDITION_LIMIT:
        raise DegenerateDataError(f"the points are collinear (condition number "
                                  f"{condition:.3g} of their spread, above the limit "
                                  f"{NUMERIC_CONDITION_LIMIT:g}): spread them over an area")
    solution, *_ = np.linalg.lstsq(design, reference[:, :2], rcond=None)
    residual = reference[:, :2] - design @ solution
    # The map's uncertainty along the points' narrowest direction, as for the gains above.
    dof = 2 * (len(measured) - 3)          # 0 for 3 points: an exact fit shows no noise
    error = float(np.sqrt(np.sum(residual ** 2) / dof) / spread[1]) if dof else 0.0
    if error > MAX_GAIN_STANDARD_ERROR:
        raise DegenerateDataError(f"the points are nearly collinear for their noise: the "
                                  f"map's standard error across their line is {error:.3f}, "
                                  f"above the limit {MAX_GAIN_STANDARD_ERROR:g}; spread them "
                                  f"over an area")
    return PlanarAffine(solution[:2].T, solution[2])
