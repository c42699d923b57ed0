"""Marker corners from the four edges of the black square, fitted where the edges are.

ArUco's corners come from a thresholded contour (and ``cornerSubPix`` treats a marker's
convex corner as if it were a saddle): both sit on a level between black and white
that is not the edge. On real photos the white is often clipped at 255 and the optics
blur the edge by a pixel or two, so the black square looks smaller than it is: on the
ChArUco photos of ``../shared/realdata`` the corners sit about 1 px inside along the
diagonal, which biases the distance that IPPE derives from the marker's apparent size
by 2-4 %.

:class:`EdgeRefiner` fits each side's edge on its own, from the pixels across it and
away from the corners, then intersects the four lines. Across a side, at distance
``x`` (px, outward) from the edge line, the camera sees a blurred step

``I(x) = min(255, b + (w - b) Phi((x - o - t s) / sigma))``

from the black border (level ``b``) to the white quiet zone (``w``); ``o`` is the
edge's offset and ``t`` its tilt along the side (``s`` from -0.5 to 0.5). ``b``, ``w``
and the blur ``sigma`` are the side's own, so uneven lighting and defocus cost
nothing, and nothing is tuned per camera. A sample that mixes a clipped pixel in
(255) is censored: it is only a lower bound, which the model has to reach; that
recovers an edge whose white is clipped. A symmetric blur leaves the edge where the
step is, whatever its width.

The band reaches 0.9 of a cell inside, within the black border. Where the first row
of bits is white, blur of more than a fifth of a cell brings some of it into the
band's inner end (up to 0.15 px of error on synthetic renders). Modelling those bits,
or leaving those samples out, made synthetic renders exact but the real photos worse
(0.29x OpenCV's error instead of 0.24x on the ChArUco photos, 4.0 mm instead of 3.7 on
the webcam's): real small white cells do not look like the quiet zone.

Measured on the ChArUco photos (``python -m pointgrasp.apps.marker_accuracy``):
corners 1.08 px inside along the diagonal with plain OpenCV, 0.31 px with this fit
(0.03-0.10 px on the photos whose white is not clipped).

All sides of all markers of a frame are fitted together, as one batch of small
Levenberg-Marquardt problems (5 unknowns each), in two passes: the second samples
around the first pass's corners. A marker whose fit fails, fits badly or moves a
corner implausibly far keeps the detector's corners; :attr:`EdgeRefiner.stats` counts
both outcomes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SATURATED = 254.5               # uint8 values above this are clipped: censored in the fit
SIGMA_RANGE_PX = (0.1, 6.0)     # blur of the edge (a pixel's own width alone is 0.29)
MIN_CONTRAST = 12.0             # grey levels between black and white
MAX_RMS = 0.2                   # of the contrast: beyond it the edge is not a blurred step
SAMPLE_STEP_PX = (1.0, 0.5)     # along and across each side, at most...
MAX_SAMPLES = (20, 14)          # ...until these many: a large marker needs no more
MIN_SAMPLES = (6, 6)
CONVERGED_PX = 0.005           # an edge's offset and tilt steps below this: converged


@dataclass(frozen=True)
class Refinement:
    """The outcome of one marker's fit.

    Attributes
    ----------
    corners : ndarray, shape (4, 2)
        Refined corners (px), or the detector's when ``accepted`` is false.
    accepted : bool
    reason : str
        Why the detector's corners were kept ("" when accepted).
    sigma_px : ndarray, shape (4,)
        Fitted blur of each side (px).
    shift_px : float
        Largest corner move (px).
    rms : float
        Largest side's RMS residual relative to its black-white contrast.
    """

    corners: np.ndarray
    accepted: bool
    reason: str = ""
    sigma_px: np.ndarray | None = None
    shift_px: float = 0.0
    rms: float = float("nan")


class EdgeRefiner:
    """Refines ArUco corners by fitting the black square's edges (see the module docstring).

    Parameters
    ----------
    dictionary : cv2.aruco.Dictionary
    inside_cells, outside_cells : float
        Depth of the band fitted across each edge, in cells of the marker: inside,
        within the black border; outside, the white quiet zone that ArUco markers need
        (at least a cell) to be detected.
    end_fraction : float
        Fraction of each side left out at either end, where the other edge's blur mixes in.
    max_shift_px : float
        Largest plausible corner move (px), or half a cell if more.
    iterations : int
        Levenberg-Marquardt iterations per pass.
    """

    def __init__(self, dictionary: cv2.aruco.Dictionary, inside_cells: float = 0.9,
                 outside_cells: float = 1.0, end_fraction: float = 0.15,
                 max_shift_px: float = 3.0, iterations: int = 8, passes: int = 2):
        self.dictionary = dictionary
        self.cells = dictionary.markerSize + 2
        self.inside, self.outside = float(inside_cells), float(outside_cells)
        self.end_fraction = float(end_fraction)
        self.max_shift_px = float(max_shift_px)
        self.iterations = int(iterations)
        self.passes = int(passes)
        self.stats = {"refined": 0, "kept": 0}

    def refine(self, grey: np.ndarray, marker_id: int, corners: np.ndarray) -> Refinement:
        """Refine one marker's corners (4, 2) px, ArUco order, in a uint8 grey image."""
        return self.refine_all(grey, [marker_id], [corners])[0]

    def refine_all(self, grey: np.ndarray, marker_ids: list[int],
                   corners: list[np.ndarray]) -> list[Refinement]:
        """Refine every marker of one image together.

        Parameters
        ----------
        grey : ndarray, shape (H, W), uint8
        marker_ids : list of int
        corners : list of ndarray, shape (4, 2)
            The detector's corners (px), ArUco order (clockwise from top-left).

        Returns
        -------
        list of Refinement, one per marker, in order.
        """
        if not marker_ids:
            return []
        start = np.array([np.asarray(c, np.float64).reshape(4, 2) for c in corners])
        current = start
        with np.errstate(all="ignore"):
            params = None
            for _ in range(self.passes):
                params, residual_rms, sides = self._fit_sides(grey, current, params)
                fitted = _intersect_sides(sides, params)
                # a marker whose first pass diverged starts its second one afresh
                current = np.where(np.isfinite(fitted), fitted, start)
            current = fitted
        results = [self._verdict(start[m], current[m], params[4 * m:4 * m + 4],
                                 residual_rms[4 * m:4 * m + 4]) for m in range(len(start))]
        for result in results:
            self.stats["refined" if result.accepted else "kept"] += 1
        return results

    # --- the model ------------------------------------------------------------------------
    def _fit_sides(self, grey: np.ndarray, corners: np.ndarray, previous=None):
        """Fit every side's edge, starting from the levels and blur of ``previous`` (S, 5)
        when given. Returns parameters (S, 5) ``b, w, sigma, offset, tilt``, relative RMS
        residuals (S,) and the sides' sampling geometry."""
        sides = _Sides(corners, self.cells, self.inside, self.outside, self.end_fraction)
        count = len(sides.length)
        points = sides.points.reshape(-1, 1, 2)
        sampled = _sample(grey, points)
        values = sampled[..., 0].reshape(count, -1)
        clipped = sampled[..., 1].reshape(count, -1) > 1e-3
        valid = values >= 0                                    # inside the image
        problem = _EdgeProblem(values, valid, clipped, sides.x.reshape(count, -1),
                               sides.s.reshape(count, -1))
        if previous is not None:
            warm = np.all(np.isfinite(previous), axis=1)
            problem.start[warm, :3] = previous[warm, :3]      # the edge itself resampled
        params = problem.solve(self.iterations)
        return params, problem.relative_rms(params), sides

    def _verdict(self, start: np.ndarray, corners: np.ndarray, params: np.ndarray,
                 rms: np.ndarray) -> Refinement:
        sigma = params[:, 2]
        figures = {"sigma_px": sigma, "rms": float(np.max(rms))}
        if not np.all(np.isfinite(corners)) or not np.all(np.isfinite(params)):
            return Refinement(start, False, "fit diverged", **figures)
        shift = float(np.max(np.linalg.norm(corners - start, axis=1)))
        figures["shift_px"] = shift
        side = float(np.mean(np.linalg.norm(start - np.roll(start, 1, axis=0), axis=1)))
        limit = max(self.max_shift_px, 0.5 * side / self.cells)
        if shift > limit:
            return Refinement(start, False, f"corner moved {shift:.1f} px", **figures)
        if np.any(params[:, 1] - params[:, 0] < MIN_CONTRAST):
            return Refinement(start, False, "too little contrast", **figures)
        if np.any(sigma <= SIGMA_RANGE_PX[0]) or np.any(sigma >= SIGMA_RANGE_PX[1]):
            return Refinement(start, False, "implausible blur", **figures)
        if np.max(rms) > MAX_RMS:
            return Refinement(start, False, f"poor fit (rms {np.max(rms):.2f} of the contrast)",
                              **figures)
        return Refinement(corners, True, "", **figures)


class _Sides:
    """Where each side of each marker is sampled: ``P`` positions along it, ``O`` offsets
    across it (staggered by position, so that the offsets interleave finely); the
    counts follow the frame's largest marker, the same for all so that one batch fits.

    Attributes
    ----------
    points : ndarray, shape (S, P, O, 2)
        Image points (px), S = 4 sides per marker.
    x : ndarray, shape (S, P, O)
        Signed distance from the side (px), outward.
    s : ndarray, shape (S, P, O)
        Position along the side, -0.5 to 0.5 from its first corner to its second.
    cell_px : ndarray, shape (S, 1)
        A cell's width across the side (px).
    origin, along, normal : ndarray, shape (S, 2)
        The side's first corner and unit vectors.
    length : ndarray, shape (S,)
    """

    def __init__(self, corners: np.ndarray, cells: int, inside: float, outside: float,
                 end_fraction: float):
        first = corners.reshape(-1, 2)                              # (S, 2)
        second = np.roll(corners, -1, axis=1).reshape(-1, 2)
        self.origin = first
        vector = second - first
        self.length = np.linalg.norm(vector, axis=1)
        self.along = vector / self.length[:, None]
        self.normal = np.stack([self.along[:, 1], -self.along[:, 0]], 1)
        centre = np.repeat(corners.mean(axis=1), 4, axis=0)
        flip = np.sum(self.normal * ((first + second) / 2 - centre), axis=1) < 0
        self.normal[flip] *= -1                                     # outward
        side_px = np.repeat(np.mean(np.linalg.norm(corners - np.roll(corners, 1, axis=1),
                                                   axis=2), axis=1), 4)
        self.cell_px = (side_px / cells)[:, None]
        finite = np.isfinite(self.length)             # a diverged marker's are not
        longest = float(self.length[finite].max()) if finite.any() else 0.0
        cell = float(self.cell_px[finite].max()) if finite.any() else 0.0
        spans = ((1 - 2 * end_fraction) * longest, (inside + outside) * cell)
        positions, offsets = (int(np.clip(np.ceil(span / step), low, high)) for span, step,
                              low, high in zip(spans, SAMPLE_STEP_PX, MIN_SAMPLES, MAX_SAMPLES,
                                               strict=True))
        fractions = end_fraction + (1 - 2 * end_fraction) * (np.arange(positions) + 0.5) \
            / positions                                             # (P,)
        stagger = (np.arange(positions) % 4) / 4.0
        steps = (np.arange(offsets)[None, :] + 0.5 + stagger[:, None] - 0.375) / offsets
        x = (-inside + (inside + outside) * steps)[None] * self.cell_px[:, :, None]
        self.x = x                                                  # (S, P, O)
        t = fractions[None, :] * self.length[:, None]               # (S, P)
        on_edge = self.origin[:, None, :] + t[..., None] * self.along[:, None, :]
        self.points = on_edge[:, :, None, :] + x[..., None] * self.normal[:, None, None, :]
        self.s = np.broadcast_to((fractions - 0.5)[None, :, None], x.shape)



class _EdgeProblem:
    """Batched Levenberg-Marquardt on every side's ``b, w, sigma, offset, tilt``."""

    def __init__(self, values, valid, clipped, x, s):
        # float32 where the work is: twice as fast, and ample for grey levels
        self.values, self.x, self.s = (a.astype(np.float32) for a in (values, x, s))
        self.saturated = clipped & valid
        self.weight = valid.astype(np.float32)
        inner = x < 0.5 * x.min(axis=1, keepdims=True)         # the band's deeper halves
        outer = x > 0.5 * x.max(axis=1, keepdims=True)
        self.start = np.zeros((len(values), 5))
        self.start[:, 0] = _masked_mean(values, valid & inner)
        self.start[:, 1] = _masked_mean(values, valid & outer)
        self.start[:, 2] = 1.0
        # where the white is clipped it lies above 255: start a third of the way beyond
        high = np.any(self.saturated, axis=1)
        self.start[high, 1] += 0.3 * (self.start[high, 1] - self.start[high, 0])
        self.robust = np.maximum(0.15 * (self.start[:, 1] - self.start[:, 0]), 2.0)[:, None]

    def residuals(self, params):
        """Weighted residuals (S, N) and Jacobian (S, 5, N) at ``params`` (S, 5); samples of
        clipped pixels censored: the model only has to reach them."""
        black, white, sigma, offset, tilt = params.astype(np.float32).T[:, :, None]
        u = (self.x - offset - tilt * self.s) / sigma
        step, slope = _normal_cdf_pdf(u)
        contrast = white - black
        residual = black + contrast * step - self.values
        censored = self.saturated & (residual >= 0)            # a bound that holds
        weight = self.weight * _huber(residual, self.robust)
        weight[censored] = 0.0
        d_offset = (-contrast / sigma) * slope * weight
        jacobian = np.stack([(1 - step) * weight, step * weight, d_offset * u,
                             d_offset, d_offset * self.s], axis=1)
        return residual * weight, jacobian

    def solve(self, iterations: int) -> np.ndarray:
        """Parameters (S, 5) after at most ``iterations`` steps; it stops sooner once no
        side's edge would move by :data:`CONVERGED_PX` or more."""
        params = self.start.copy()
        residual, jacobian = self.residuals(params)
        cost = np.einsum("sn,sn->s", residual, residual, dtype=np.float64)
        damping = np.full(len(params), 1e-3)
        ridge = 1e-6 * np.eye(5)
        for _ in range(iterations):
            normal = (jacobian @ jacobian.transpose(0, 2, 1)).astype(np.float64)
            gradient = (jacobian @ residual[..., None]).astype(np.float64)
            diagonal = np.diagonal(normal, axis1=1, axis2=2) + 1e-9
            system = normal + ridge + np.eye(5) * (damping[:, None] * diagonal)[:, None, :]
            step = -np.linalg.solve(system, gradient)[..., 0]
            trial = params + step
            trial[:, 2] = np.clip(np.abs(trial[:, 2]), *SIGMA_RANGE_PX)
            trial_residual, trial_jacobian = self.residuals(trial)
            trial_cost = np.einsum("sn,sn->s", trial_residual, trial_residual,
                                   dtype=np.float64)
            better = trial_cost < cost
            params[better] = trial[better]
            residual[better], jacobian[better] = trial_residual[better], trial_jacobian[better]
            cost[better] = trial_cost[better]
            damping = np.where(better, np.maximum(damping / 3, 1e-7), damping * 8)
            if np.max(np.abs(step[:, 3:5])) < CONVERGED_PX:
                break
        self.final_cost = cost
        return params

    def relative_rms(self, params) -> np.ndarray:
        """RMS residual of each side relative to its contrast at the solution, shape (S,)."""
        used = np.maximum(np.sum(self.weight > 0, axis=1), 1)
        contrast = np.maximum(params[:, 1] - params[:, 0], 1e-9)
        return np.sqrt(self.final_cost / used) / contrast


def _intersect_sides(sides: _Sides, params: np.ndarray) -> np.ndarray:
    """Corners (M, 4, 2): each corner where its two sides' fitted lines cross."""
    offset, tilt = params[:, 3], params[:, 4]
    start = sides.origin + (offset - 0.5 * tilt)[:, None] * sides.normal
    end = sides.origin + sides.length[:, None] * sides.along \
        + (offset + 0.5 * tilt)[:, None] * sides.normal
    start, end = start.reshape(-1, 4, 2), end.reshape(-1, 4, 2)
    # corner k joins side k-1 (ending at it) and side k (starting from it)
    a1, d1 = np.roll(start, 1, axis=1), np.roll(end - start, 1, axis=1)
    a2, d2 = start, end - start
    cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
    delta = a2 - a1
    t = (delta[..., 0] * d2[..., 1] - delta[..., 1] * d2[..., 0]) / cross
    return a1 + t[..., None] * d1


def _sample(grey: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, 1, 2) of grey and of where it is clipped at ``points`` (N, 1, 2)
    px, -1 outside the image: a sample that mixes a clipped pixel in is only a lower bound
    of what the camera saw there. Only the points' bounding box is converted."""
    finite = points[np.all(np.isfinite(points), axis=-1)]
    height, width = grey.shape
    if not len(finite):
        return np.full((*points.shape[:2], 2), -1.0, np.float32)
    x0, y0 = np.clip(np.floor(finite.min(axis=0)).astype(int) - 1, 0, [width, height])
    x1, y1 = np.clip(np.ceil(finite.max(axis=0)).astype(int) + 2, 0, [width, height])
    crop = grey[y0:y1, x0:x1]
    image = np.dstack([crop.astype(np.float32), (crop > SATURATED).astype(np.float32)])
    local = (points - [x0, y0]).astype(np.float32)
    return cv2.remap(image, local, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=(-1.0, -1.0))


def _masked_mean(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per-row mean of the masked values, NaN where a row has none; shape (S,)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sum(values * mask, axis=1) / np.sum(mask, axis=1)


def _normal_cdf_pdf(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The standard normal CDF (to 1e-7: Abramowitz and Stegun 7.1.26 for erf) and PDF,
    sharing one exponential, without importing scipy.special (as long as a frame's fit)."""
    gauss = np.exp(-0.5 * u * u)
    t = 1.0 / (1.0 + (0.3275911 / np.sqrt(2.0)) * np.abs(u))
    poly = t * (0.254829592 + t * (-0.284496736 + t * (1.421413741
                                                       + t * (-1.453152027 + t * 1.061405429))))
    half_tail = 0.5 * poly * gauss
    return np.where(u >= 0, 1.0 - half_tail, half_tail), gauss * (1 / np.sqrt(2 * np.pi))


def _huber(residual: np.ndarray, threshold: np.ndarray) -> np.ndarray:
    """Square roots of Huber weights beyond ``threshold`` (grey levels), so that glints
    and occluders pull the fit less."""
    ratio = np.maximum(np.abs(residual) / threshold, 1e-12)
    return np.where(ratio <= 1, 1.0, np.sqrt(np.maximum(2 * ratio - 1, 1e-12)) / ratio)
