"""The colour lens a calibration carries: measured from ChArUco views, as calibrate-camera does.

On hardware a user prints a board (``pointgrasp board``), waves it before the camera,
runs ``pointgrasp calibrate-camera`` and hands its camera.json to ``pointgrasp calibrate
--lens FILE``. On the simulated rig ``calibrate`` does the same by itself: it holds
:data:`SIM_BOARD` before the seed's camera at :data:`SIM_BOARD_VIEWS` random poses
(:func:`drivers.sim.board.board_views`, the views ``record --board`` records) and calibrates
the lens from them. Either way the calibration file stores the lens under ``result.lens``
and ``--calibration FILE`` puts its intrinsics and distortion on every frame, so that
the marker pose, the cloud and the calibration itself use the measured camera instead
of the nominal one (on the simulated rig: focal length off by up to 1 %, principal point
by up to 3 px).
"""

from __future__ import annotations

import math
from pathlib import Path

from drivers.frames import Intrinsics
from pointgrasp.errors import PerceptionError, UsageError

SIM_BOARD = (5, 7, 0.035, 0.026, "DICT_6X6_250")
"""The simulated board: 5 x 7 squares of 35 mm, 26 mm markers (``record --board``'s
defaults: it fits on A4)."""
SIM_BOARD_VIEWS = 15


def measure_sim_lens(sim) -> dict:
    """The lens of the simulated rig ``sim`` (a ``SimRig``), from board views.

    Returns
    -------
    dict
        :func:`lens_entry` of the calibration.
    """
    from calibration.lens import BoardSpec, LensCalibrationError, calibrate_lens, detect_views
    from drivers.sim.board import CharucoSpec, board_views

    cols, rows, square, marker, dictionary = SIM_BOARD
    views = board_views(sim.rig, sim.seed, SIM_BOARD_VIEWS,
                        CharucoSpec(cols, rows, square, marker, dictionary), sim.profile)
    images = [(frame.id, frame.color) for frame, _, _ in views]
    try:
        detection = detect_views(images, BoardSpec(cols, rows, square, marker, dictionary))
        return lens_entry(calibrate_lens(detection.views, detection.image_size))
    except LensCalibrationError as exc:
        raise PerceptionError(f"the simulated lens cannot be calibrated: {exc}") from None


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
