"""Marker corners refined by fitting the known pattern, blur and intensity response.

ArUco's corners come from thresholded contours (and ``cornerSubPix`` treats a marker's
convex corner as if it were a saddle): both place them on the level halfway between
black and white. On real photos that level is not the edge. The camera's response is
non-linear (gamma, or white clipped at 255) and the optics blur the edge, so the black
square looks smaller than it is: on the ChArUco photos of ``../shared/realdata`` its
corners sit about 1 px inside along the diagonal, which biases the distance that
IPPE derives from the marker's apparent size by 2-4 %.

:class:`PatternRefiner` fits, by Levenberg-Marquardt on one patch per marker, the
forward model of what the camera saw:

``I(x) = min(255, A (beta + (1 - beta) B(x))^p)``, ``B = box_1px * G_sigma * T(H^-1 x)``

``T`` is the marker's reflectance (the dictionary's bits in a black border, a white
quiet zone around it), ``H`` the homography of its four corners (the 8 unknowns that
matter), ``G_sigma`` an isotropic Gaussian blur in the image (sigma in px, fitted),
``box_1px`` the pixel's area, and ``A, beta, p`` the response: white level, black level
relative to white (linear) and the inverse gamma. Every parameter comes from the
marker's own pixels; nothing is tuned per camera. Pixels at 255 are censored (they
only say that the model reaches 255). The interior bits fix the response's shape: a
uniform erosion of the black cells cannot be absorbed by moving the corners.

A fit that fails, fits badly or moves a corner more than ``max_shift_px`` keeps the
detector's corners; :attr:`PatternRefiner.stats` counts both outcomes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SATURATED = 254.5         # uint8 values above this are clipped: censored in the fit
SIGMA_RANGE = (0.25, 6.0)       # px
P_RANGE = (0.2, 2.0)            # inverse gamma
BETA_RANGE = (0.002, 0.8)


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
    sigma_px, gamma : float
        Fitted blur (px) and gamma (1 / p).
    shift_px : float
        Largest corner move (px).
    rms : float
        RMS residual relative to the black-white contrast.
    """

    corners: np.ndarray
    accepted: bool
    reason: str = ""
    sigma_px: float = float("nan")
    gamma: float = float("nan")
    shift_px: float = 0.0
    rms: float = float("nan")


class PatternRefiner:
    """Refines ArUco corners against the dictionary's pattern (see the module docstring).

    Parameters
    ----------
    dictionary : cv2.aruco.Dictionary
    margin_cells : float
        Width of the white quiet zone used around the black border, in cells; ArUco
        markers need at least one cell of it to be detected reliably.
    max_shift_px : float
        Largest plausible corner move (px), or 5 % of the marker's side if more; beyond
        it the fit is distrusted.
    iterations : int
        Levenberg-Marquardt iterations at most.
    supersample : int
        Sub-pixel samples per pixel side when rendering the model.
    """

    def __init__(self, dictionary: cv2.aruco.Dictionary, margin_cells: float = 0.8,
                 max_shift_px: float = 2.0, iterations: int = 10, supersample: int = 2):
        self.dictionary = dictionary
        self.cells = dictionary.markerSize + 2
        self.margin = float(margin_cells)
        self.max_shift_px = float(max_shift_px)
        self.iterations = int(iterations)
        self.supersample = int(supersample)
        self.stats = {"refined": 0, "kept": 0}
        self._templates: dict[tuple[int, int], np.ndarray] = {}

    def refine(self, grey: np.ndarray, marker_id: int, corners: np.ndarray) -> Refinement:
        """Refine one marker's corners (4, 2) px, ArUco order, in a uint8 grey image."""
        try:
            result = self._fit(grey, marker_id, np.asarray(corners, np.float64))
        except (cv2.error, np.linalg.LinAlgError, ValueError) as exc:
            result = Refinement(np.asarray(corners, np.float64), False, f"fit failed: {exc}")
        self.stats["refined" if result.accepted else "kept"] += 1
        return result

    # --- the model ------------------------------------------------------------------------
    def _template(self, marker_id: int, per_cell: int) -> np.ndarray:
        """Reflectance (0 black, 1 white) at ``per_cell`` px per cell, with 2 white cells
        around the marker, float32."""
        key = (marker_id, per_cell)
        if key not in self._templates:
            bits = cv2.aruco.generateImageMarker(self.dictionary, marker_id, self.cells)
            bits = np.pad(bits.astype(np.float32) / 255.0, 2, constant_values=1.0)
            self._templates[key] = np.kron(bits, np.ones((per_cell, per_cell), np.float32))
        return self._templates[key]

    def _fit(self, grey: np.ndarray, marker_id: int, start: np.ndarray) -> Refinement:
        side = float(np.mean(np.linalg.norm(start - np.roll(start, 1, axis=0), axis=1)))
        patch = _Patch(grey, start, self.cells, self.margin, side)
        per_cell = max(2, int(round(self.supersample * side / self.cells)))
        model = _Model(patch, self._template(marker_id, per_cell), per_cell, self.cells,
                       self.supersample)
        model.side = side
        params = model.initial(start)
        cost, residual, jacobian = model.evaluate(params)
        damping = 1e-3
        for _ in range(self.iterations):
            normal = jacobian.T @ jacobian
            gradient = jacobian.T @ residual
            scale = np.diag(normal) + 1e-12
            step = np.linalg.lstsq(normal + damping * np.diag(scale), gradient, rcond=None)[0]
            trial = model.clamp(params + step)
            trial_cost, trial_residual, trial_jacobian = model.evaluate(trial)
            if trial_cost < cost:
                converged = cost - trial_cost < 1e-6 * cost
                params, cost, residual, jacobian = trial, trial_cost, trial_residual, \
                    trial_jacobian
                damping = max(damping / 3, 1e-6)
                if converged:
                    break
            else:
                damping *= 8
                if damping > 1e4:
                    break
        return self._verdict(start, params, cost, model)

    def _verdict(self, start: np.ndarray, params: np.ndarray, cost: float,
                 model: _Model) -> Refinement:
        corners = params[:8].reshape(4, 2)
        shift = float(np.max(np.linalg.norm(corners - start, axis=1)))
        white, beta, p, sigma = params[8], params[9], params[10], params[11]
        contrast = white * (1 - beta ** p)
        rms = float(np.sqrt(cost / max(model.count, 1))) / max(contrast, 1e-9)
        figures = {"sigma_px": float(sigma), "gamma": float(1 / p), "shift_px": shift,
                   "rms": rms}
        if not np.all(np.isfinite(params)):
            return Refinement(start, False, "fit diverged", **figures)
        limit = max(self.max_shift_px, 0.05 * model.side)
        if shift > limit:
            return Refinement(start, False, f"corner moved {shift:.1f} px", **figures)
        if rms > 0.15 or contrast < 10:
            return Refinement(start, False, f"poor fit (rms {rms:.2f} of the contrast)",
                              **figures)
        return Refinement(corners.copy(), True, "", **figures)


class _Patch:
    """The pixels around one marker: values, centres and which of them the fit uses."""

    def __init__(self, grey: np.ndarray, corners: np.ndarray, cells: int, margin: float,
                 side: float):
        reach = (margin + 1.0) * side / cells + 3     # the quiet zone plus blur, px
        lo = np.floor(corners.min(axis=0) - reach).astype(int)
        hi = np.ceil(corners.max(axis=0) + reach).astype(int)
        lo = np.maximum(lo, 0)
        hi = np.minimum(hi, np.array(grey.shape[::-1]) - 1)
        if np.any(hi - lo < 8):
            raise ValueError("marker too close to the image border")
        self.origin = lo.astype(np.float64)
        self.values = grey[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1].astype(np.float32)
        h, w = self.values.shape
        yy, xx = np.mgrid[0:h, 0:w]
        self.points = np.stack([xx.ravel() + lo[0], yy.ravel() + lo[1]], 1).astype(np.float64)
        self.shape = (h, w)
        self.cells, self.margin = cells, margin


class _Model:
    """Renders the forward model on a patch and its Jacobian in the 12 parameters
    ``corners (8), A, beta, p, sigma``."""

    def __init__(self, patch: _Patch, template: np.ndarray, per_cell: int, cells: int,
                 supersample: int):
        self.patch, self.template, self.cells, self.s = patch, template, cells, supersample
        n = cells
        self.canonical = np.array([[0, 0], [n, 0], [n, n], [0, n]], np.float32)
        # template px -> canonical cells (the marker spans [0, n]; the template adds 2 cells)
        self.from_template = np.array([[1 / per_cell, 0, 0.5 / per_cell - 2],
                                       [0, 1 / per_cell, 0.5 / per_cell - 2], [0, 0, 1]])
        s, (ox, oy) = supersample, patch.origin
        # super-sampled px -> image px (pixel centres on integers)
        self.to_image = np.array([[1 / s, 0, ox - 0.5 + 0.5 / s],
                                  [0, 1 / s, oy - 0.5 + 0.5 / s], [0, 0, 1]])
        self.from_image = np.linalg.inv(self.to_image)
        values = patch.values.ravel().astype(np.float64)
        self.values = values
        self.saturated = values > SATURATED
        self.count = 0
        self.side = 0.0
        dark, light = np.percentile(patch.values, [5, 95])
        self.robust_px = max(0.1 * float(light - dark), 2.0)

    def initial(self, corners: np.ndarray) -> np.ndarray:
        """Start: the detector's corners, response from the patch's dark and light ends."""
        dark, light = np.percentile(self.patch.values, [5, 95])
        white = max(float(light), 1.0)
        beta = float(np.clip(dark / white, *BETA_RANGE))
        return np.concatenate([corners.ravel(), [white, beta, 1.0, 1.0]])

    @staticmethod
    def clamp(params: np.ndarray) -> np.ndarray:
        params = params.copy()
        params[8] = max(params[8], 1.0)
        params[9] = np.clip(params[9], *BETA_RANGE)
        params[10] = np.clip(params[10], *P_RANGE)
        params[11] = np.clip(params[11], *SIGMA_RANGE)
        return params

    def _blurred(self, homography: np.ndarray, sigma: float):
        """B, dB/dx, dB/dy and dB/dsigma on the patch's pixels, flattened.

        The pattern is warped onto a grid ``s`` times finer than the pixels, blurred
        there (isotropic in the image, as optics blur) and averaged over each pixel.
        """
        h, w = self.patch.shape
        s = self.s
        warp = self.from_image @ homography @ self.from_template
        sharp = cv2.warpPerspective(self.template, warp, (w * s, h * s), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=1.0)
        delta = 0.05 * sigma
        out = []
        for sig in (sigma, sigma + delta):
            blurred = cv2.GaussianBlur(sharp, (0, 0), sig * s, borderType=cv2.BORDER_REPLICATE)
            out.append(cv2.resize(blurred, (w, h), interpolation=cv2.INTER_AREA))
        b = out[0]
        dx = cv2.Sobel(b, cv2.CV_32F, 1, 0, ksize=1, scale=0.5,
                       borderType=cv2.BORDER_REPLICATE)
        dy = cv2.Sobel(b, cv2.CV_32F, 0, 1, ksize=1, scale=0.5,
                       borderType=cv2.BORDER_REPLICATE)
        dsigma = (out[1] - b) / delta
        return (b.ravel().astype(np.float64), dx.ravel().astype(np.float64),
                dy.ravel().astype(np.float64), dsigma.ravel().astype(np.float64))

    def _geometry(self, corners: np.ndarray):
        """Homography, the used-pixel mask and d(point)/d(corners), shape (P, 2, 8).

        Points move with the homography's 8 entries in closed form; the entries move with
        the corners by a small 8x8 Jacobian (finite differences on 4 points).
        """
        homography = cv2.getPerspectiveTransform(self.canonical, corners.astype(np.float32))
        homography = homography / homography[2, 2]
        points = self.patch.points
        u = _apply(np.linalg.inv(homography), points)
        lo, hi = -self.patch.margin, self.cells + self.patch.margin
        used = np.all((u >= lo) & (u <= hi), axis=1)
        uu, vv = u[used, 0], u[used, 1]
        x, y = points[used, 0], points[used, 1]
        w = homography[2, 0] * uu + homography[2, 1] * vv + 1.0
        zero = np.zeros_like(uu)
        one = 1.0 / w
        by_h = np.empty((len(uu), 2, 8))
        by_h[:, 0] = np.stack([uu * one, vv * one, one, zero, zero, zero,
                               -x * uu * one, -x * vv * one], 1)
        by_h[:, 1] = np.stack([zero, zero, zero, uu * one, vv * one, one,
                               -y * uu * one, -y * vv * one], 1)
        h_by_c = np.empty((8, 8))
        eps = 1e-3
        for k in range(8):
            shifted = corners.astype(np.float64).ravel().copy()
            shifted[k] += eps
            hk = cv2.getPerspectiveTransform(self.canonical,
                                             shifted.reshape(4, 2).astype(np.float32))
            h_by_c[:, k] = ((hk / hk[2, 2]) - homography).ravel()[:8] / eps
        return homography, used, by_h @ h_by_c

    def evaluate(self, params: np.ndarray):
        """Weighted cost, residuals (P,) and Jacobian (P, 12) of ``params``."""
        corners = params[:8].reshape(4, 2)
        white, beta, p, sigma = params[8:]
        homography, used, moved = self._geometry(corners)
        b, bx, by, bs = (a[used] for a in self._blurred(homography, sigma))
        level = beta + (1 - beta) * np.clip(b, 0.0, 1.0)
        powered = level ** p
        model = white * powered
        slope = white * p * level ** (p - 1)                 # dI/dlevel
        values, saturated = self.values[used], self.saturated[used]
        residual = values - model
        # Censoring: a clipped pixel only says that the model reaches the clip level.
        censored = saturated & (model >= SATURATED)
        keep = ~censored
        residual = np.where(saturated & ~censored, SATURATED - model, residual)
        jacobian = np.empty((len(b), 12))
        db = slope * (1 - beta)
        # A pixel sees the pattern from H^-1 x: moving the pattern by d moves B by -grad.d
        jacobian[:, :8] = -db[:, None] * (bx[:, None] * moved[:, 0, :]
                                          + by[:, None] * moved[:, 1, :])
        jacobian[:, 8] = powered
        jacobian[:, 9] = slope * (1 - b)
        jacobian[:, 10] = model * np.log(level)
        jacobian[:, 11] = db * bs
        weight = _huber(residual[keep], self.robust_px)
        self.count = int(keep.sum())
        r = residual[keep] * weight
        return float(r @ r), r, jacobian[keep] * weight[:, None]


def _apply(homography: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 2) mapped by a 3x3 homography."""
    mapped = points @ homography[:, :2].T + homography[:, 2]
    return mapped[:, :2] / mapped[:, 2:3]


def _huber(residual: np.ndarray, threshold: float) -> np.ndarray:
    """Square roots of Huber weights beyond ``threshold`` (grey levels), so that glints
    and occluders pull the fit less; fixed per marker, so costs stay comparable."""
    ratio = np.abs(residual) / threshold
    ratio = np.maximum(ratio, 1e-12)
    return np.where(ratio <= 1, 1.0, np.sqrt(np.maximum(2 * ratio - 1, 1e-12)) / ratio)
