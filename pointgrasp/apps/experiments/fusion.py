"""The fusion's accuracy on simulated captures, as a user would measure it (issue 17).

For each seed: ``pointgrasp calibrate --rig sim --seed S`` (the rig's depth bend and
scale), ``pointgrasp record --camera sim --seed S --frames F --targets T`` (the same
simulated camera), then ``pointgrasp marker DATASET --id N --size SIZE --calibration
FILE`` for the arm's marker and the table's, each at its nominal printed size. The
fused centre (``position``) and ArUco's alone (``position_rgb``) are compared with
``truth.json``'s marker ``center``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

MIN_VISIBLE_PX = 300          # markers showing at least this many pixels are to be found
TABLE_MARKER_SIZE = 0.05      # m, the simulated targets' nominal printed size


def _calibrate(seed: int, profile: str, path: Path) -> dict:
    """``pointgrasp calibrate --rig sim --seed S --out path``; returns its summary."""
    from calibration.store import write_calibration
    from pointgrasp.markers.detection import MarkerDetector
    from pointgrasp.tasks.calibrate import calibrate_rig
    from pointgrasp.tasks.rigs import open_rig

    with open_rig("sim", seed, profile) as rig:
        detector = MarkerDetector(rig.spec.marker.dictionary, rig.spec.marker.size)
        record, summary = calibrate_rig(rig, detector, "least_squares", seed)
        write_calibration(path, record)
    return summary


def _measure(dataset: Path, truth: dict, calibration: Path | None, arm_size: float,
             dictionary: str) -> dict:
    """Fused and ArUco-alone errors (m) of every marker in ``dataset`` and the found count."""
    from drivers.dataset import DatasetCamera
    from pointgrasp.markers.detection import MarkerDetector
    from pointgrasp.tasks.camera_correction import load_correction

    camera = DatasetCamera(dataset)
    correction = load_correction(None if calibration is None else str(calibration),
                                 camera.intrinsics)
    # One detector with the arm's size for id 0 measures as `marker --id N --size` does.
    detector = MarkerDetector(dictionary, TABLE_MARKER_SIZE, sizes={0: arm_size},
                              noise=correction.noise())
    fused, rgb, visible, found = [], [], 0, 0
    for frame_id in camera.ids:
        seen = detector.measure(correction.apply(camera.load(frame_id))).markers
        for marker in truth["frames"][frame_id]["markers"]:
            visible += marker["visible_px"] >= MIN_VISIBLE_PX
            m = seen.get(marker["id"])
            if m is None:
                continue
            found += marker["visible_px"] >= MIN_VISIBLE_PX
            centre = np.asarray(marker["center"])
            fused.append(float(np.linalg.norm(m.position - centre)))
            rgb.append(float(np.linalg.norm(m.position_rgb - centre)))
    return {"fused": fused, "rgb": rgb, "visible": visible, "found": found}


def fusion_experiment(seeds=(0, 1, 2), frames: int = 6, targets: int = 3,
                      calibrated: bool = True, profile: str = "realistic",
                      folder: str | Path | None = None) -> dict:
    """Median 3-D error (mm) of the fused and the ArUco-alone marker centres.

    Parameters
    ----------
    seeds : iterable of int
        Simulated rigs: each is calibrated and recorded with its own seed.
    frames, targets : int
        ``record``'s frames and table markers per seed.
    calibrated : bool
        Measure with ``--calibration`` (True) or without (False: the depth scale's prior).
    folder : path, optional
        Where the calibration files and datasets go (default: a temporary folder).

    Returns
    -------
    dict
        ``fused_median_mm``, ``rgb_median_mm``, their ``ratio``, ``markers``,
        ``found_ratio`` (of the markers with ``visible_px`` >= 300) and per seed the
        same with the calibration's depth scale.
    """
    from drivers.rigs import load_rig
    from drivers.sim.record import record_sim

    rig = load_rig("vicra")
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(folder or scratch)
        root.mkdir(parents=True, exist_ok=True)
        totals = {"fused": [], "rgb": [], "visible": 0, "found": 0}
        per_seed = {}
        for seed in seeds:
            calibration = root / f"calibration_{seed}.json"
            summary = _calibrate(seed, profile, calibration) if calibrated else {}
            dataset = root / f"dataset_{seed}"
            truth = record_sim(dataset, rig, seed, frames, profile=profile, targets=targets)
            result = _measure(dataset, truth, calibration if calibrated else None,
                              rig.marker.size, rig.marker.dictionary)
            for key in ("fused", "rgb"):
                totals[key] += result[key]
            totals["visible"] += result["visible"]
            totals["found"] += result["found"]
            per_seed[seed] = {**_figures(result), "depth_scale": summary.get("depth_scale"),
                              "depth_scale_std": summary.get("depth_scale_std"),
                              "true_depth_scale": truth["errors"]["depth_scale"]}
    return {"calibrated": calibrated, **_figures(totals), "seeds": per_seed}


def _figures(result: dict) -> dict:
    fused, rgb = 1000 * np.median(result["fused"]), 1000 * np.median(result["rgb"])
    return {"fused_median_mm": float(fused), "rgb_median_mm": float(rgb),
            "ratio": float(fused / rgb), "markers": len(result["fused"]),
            "found_ratio": result["found"] / max(result["visible"], 1)}
