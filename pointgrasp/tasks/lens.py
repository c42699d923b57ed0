"""The colour lens a calibration carries: measured from ChArUco views, as calibrate-camera does.

On hardware a user prints a board (``pointgrasp board``), waves it before the camera,
runs ``pointgrasp calibrate-camera`` and hands its camera.json to ``pointgrasp calibrate
--lens FILE``. On the simulated rig ``calibrate`` does the same by itself: it holds
:data:`SIM_BOARD` before the seed's camera at :data:`SIM_BOARD_VIEWS` random poses
(:func:`drivers.sim.board.board_views`, the views ``record --board`` records), calibrates
the lens from them, and reads the depth sensor's scale off the board's depth
(:meth:`BoardViews.depth_scale`): a board of measured size, as good on a Dobot as on a
SCARA. Either way the calibration file stores the lens under ``result.lens``
and ``--calibration FILE`` puts its intrinsics and distortion on every frame, so that
the marker pose, the cloud and the calibration itself use the measured camera instead
of the nominal one (on the simulated rig: focal length off by up to 1 %, principal point
by up to 3 px).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.frames import Intrinsics
from pointgrasp.errors import PerceptionError, UsageError

SIM_BOARD = (5, 7, 0.035, 0.026, "DICT_6X6_250")
"""The simulated board: 5 x 7 squares of 35 mm, 26 mm markers (``record --board``'s
defaults: it fits on A4)."""
SIM_BOARD_VIEWS = 15


BOARD_SCALE_FLOOR = 0.001
"""Relative error (0.1 %) below which the board's depth scale is not trusted, whatever its
views agree to: on simulated rigs (seeds 0-5) it erred by 0.02-0.17 % while its views'
spread gave 0.02-0.03 % (a misregistration that the tilts of 15 views do not average
out, and the fitted lens)."""


@dataclass
class BoardViews:
    """Views of a ChArUco board before the camera (RGB-D) and the lens measured from them.

    Attributes
    ----------
    frames : list of RGBDFrame
    views : tuple of calibration.lens.View
        The board's corners found in ``frames``, by frame id.
    lens : dict
        :func:`lens_entry` of the lens calibration.
    """

    frames: list
    views: tuple
    lens: dict

    def depth_scale(self, bend: float = 0.0):
        """The depth sensor's scale from the board: in each view, the depth over the board
        (the radial ``bend`` taken out) against where the board's pose from its corners puts
        it, a median per view; their mean, with its standard error or
        :data:`BOARD_SCALE_FLOOR`, whichever is larger.

        Returns
        -------
        calibration.sensor.DepthScale
        """
        import cv2

        from calibration.sensor import DepthScale, radius2_image

        k = lens_intrinsics(self.lens, self.lens["width"], self.lens["height"])
        frames = {frame.id: frame for frame in self.frames}
        ratios, distances = [], []
        for view in self.views:
            depth = frames[view.name].depth
            ok, rvec, tvec = cv2.solvePnP(view.object_points, view.image_points, k.K, k.D)
            if not ok:
                continue
            normal = cv2.Rodrigues(rvec)[0][:, 2]
            hull = cv2.convexHull(view.image_points.reshape(-1, 2).astype(np.float32))
            inside = np.zeros(depth.shape, np.uint8)
            cv2.fillConvexPoly(inside, hull.astype(np.int32), 1)
            v, u = np.nonzero(cv2.erode(inside, np.ones((9, 9), np.uint8)) & (depth > 0))
            if len(u) < 100:
                continue
            rays = k.undistort(np.stack([u, v], 1).astype(float))
            true = float(normal @ tvec.ravel()) / (rays @ normal[:2] + normal[2])
            gain = 1.0 + bend * radius2_image(depth.shape, k.cx, k.cy)[v, u]
            ratios.append(float(np.median(depth[v, u] / gain / true)))
            distances.append(float(np.median(true)))
        if len(ratios) < 3:
            raise PerceptionError(f"the board's depth was read in {len(ratios)} views, at "
                                  f"least 3 needed")
        ratios = np.array(ratios)
        spread = float(np.std(ratios, ddof=1)) / math.sqrt(len(ratios))
        # residual: each view's depth at the board against the mean scale's (m)
        residual = (ratios - ratios.mean()) * np.array(distances)
        return DepthScale(float(ratios.mean()), max(spread, BOARD_SCALE_FLOOR), len(ratios),
                          float(np.sqrt(np.mean(residual ** 2))))


def measure_sim_board(sim) -> BoardViews:
    """Views of :data:`SIM_BOARD` before the simulated rig ``sim``'s camera (a ``SimRig``;
    the views ``record --board`` records) and the lens calibrated from them."""
    from calibration.lens import BoardSpec, LensCalibrationError, calibrate_lens, detect_views
    from drivers.sim.board import CharucoSpec, board_views

    cols, rows, square, marker, dictionary = SIM_BOARD
    frames = [frame for frame, _, _ in board_views(
        sim.rig, sim.seed, SIM_BOARD_VIEWS, CharucoSpec(cols, rows, square, marker, dictionary),
        sim.profile)]
    try:
        detection = detect_views([(frame.id, frame.color) for frame in frames],
                                 BoardSpec(cols, rows, square, marker, dictionary))
        lens = lens_entry(calibrate_lens(detection.views, detection.image_size))
    except LensCalibrationError as exc:
        raise PerceptionError(f"the simulated lens cannot be calibrated: {exc}") from None
    return BoardViews(frames, detection.views, lens)


def lens_entry(lens) -> dict:
    """What a calibration file keeps of a :class:`~calibration.lens.LensCalibration`."""
    return {"fx": lens.fx, "fy": lens.fy, "cx": lens.cx, "cy": lens.cy,
            "width": lens.width, "height": lens.height,
            "distortion": list(lens.distortion), "rms_px": lens.rms_px,
            "views_used": lens.views_used, "std": dict(lens.std)}


def read_lens(path: str | Path, option: str = "--lens") -> dict:
    """The lens in a camera.json that ``calibrate-camera`` wrote (with ``distortion``);
    ``option`` names the file in messages.

    Raises
    ------
    UsageError
        The file is missing, not a camera.json, or holds no measured lens.
    """
    from drivers.dataset import read_camera_json
    from drivers.errors import DriverError

    try:
        info = read_camera_json(Path(path))
    except (OSError, DriverError, ValueError) as exc:
        raise UsageError(f"{option} {path}: {exc}") from None
    if not info.intrinsics.distortion:
        raise UsageError(f"{option} {path}: no distortion in it; give the camera.json that "
                         f"calibrate-camera wrote")
    k = info.intrinsics
    return {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": k.width,
            "height": k.height, "distortion": list(k.distortion), "source": str(path)}


def lens_intrinsics(entry: dict, width: int, height: int) -> Intrinsics:
    """The intrinsics (with distortion) of a lens entry for ``width`` x ``height`` frames.

    Raises
    ------
    ValueError
        Malformed entry, or calibrated for another image size.
    """
    if (entry.get("width"), entry.get("height")) != (width, height):
        raise ValueError(f"the lens was calibrated for {entry.get('width')}x"
                         f"{entry.get('height')} images, these are {width}x{height}")
    values = [float(entry[key]) for key in ("fx", "fy", "cx", "cy")]
    distortion = tuple(float(v) for v in entry["distortion"])
    if not all(math.isfinite(v) for v in (*values, *distortion)) or min(values[:2]) <= 0:
        raise ValueError("the lens holds non-finite or non-positive values")
    return Intrinsics(*values, width, height, distortion)
