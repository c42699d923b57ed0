"""What the experiments share: re-aiming the camera, drawing target spots, the laser-point
error against the simulator's truth, the servo error record and the plots."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drivers.sim import SimRig
from pointgrasp.tasks.calibrate import bend_corrected, measure_depth_bend
from pointgrasp.tasks.camera_correction import CorrectedCamera

MARKER_HEIGHT_ABOVE_TARGET = 0.2     # m, as in paper 002's servoing experiments


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle (degrees) between two vectors (3,) of any length."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return math.degrees(math.acos(float(np.clip(a @ b, -1.0, 1.0))))


def reaim_camera(sim: SimRig, rng: np.random.Generator, degrees: float) -> None:
    """Turn the camera from the rig's pan and tilt by up to ``degrees`` each (pan drawn
    first), as between two sessions of the papers' experiments."""
    camera = sim.rig.camera
    sim.set_camera_pose(camera.pan + math.radians(rng.uniform(-degrees, degrees)),
                        camera.tilt + math.radians(rng.uniform(-degrees, degrees)))


def bend_corrected_camera(sim: SimRig) -> CorrectedCamera:
    """The rig's camera with the depth bend measured in a fresh frame taken out."""
    return bend_corrected(sim.camera, measure_depth_bend(sim.camera).k)


def random_spot(rig, rng: np.random.Generator, inner: float, outer: float = 0.0
                ) -> np.ndarray:
    """A random spot (2,) on the table (robot frame, m) in the workspace's annulus,
    ``inner`` inside its inner radius and ``outer`` inside its outer (radius drawn first)."""
    radius = rng.uniform(rig.workspace_radius[0] + inner, rig.workspace_radius[1] - outer)
    angle = rng.uniform(*rig.workspace_angle)
    return np.array([radius * math.cos(angle), radius * math.sin(angle)])


def laser_error_mm(sim: SimRig, T_cam_robot: np.ndarray, target_id: int) -> float:
    """Paper 001's and 002's error (mm): where the tool axis meets the table (the laser
    point), against the target marker's centre, both from the simulator's truth
    (``T_cam_robot`` the true robot-to-camera transform)."""
    laser = T_cam_robot[:3, :3] @ sim.tool_axis_on_table() + T_cam_robot[:3, 3]
    centre = next(m["center"] for m in sim.truth()["markers"] if m["id"] == target_id)
    return 1000 * float(np.linalg.norm(laser - np.asarray(centre)))


@dataclass
class ServoRecord:
    """The servo experiments' outcomes: errors (mm) and iterations of the runs that ended,
    and why the others failed."""

    errors: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    failures: list[dict] = field(default_factory=list)

    def add(self, error_mm: float, iterations: int) -> None:
        self.errors.append(error_mm)
        self.iterations.append(iterations)

    def stats(self, *, sigma: bool = False) -> dict:
        """Mean and largest error (and their standard deviation with ``sigma``), the
        fraction under 5 mm and the median iterations; None each without runs."""
        e = np.array(self.errors)
        some = bool(self.errors)
        out = {"mean_error_mm": round(float(e.mean()), 3) if some else None,
               "max_error_mm": round(float(e.max()), 3) if some else None}
        if sigma:
            out["sigma_error_mm"] = round(float(e.std()), 3) if some else None
        out["fraction_under_5mm"] = round(float(np.mean(e < 5.0)), 4) if some else None
        out["median_iterations"] = (float(np.median(self.iterations)) if self.iterations
                                    else None)
        return out

    def rounded_errors(self) -> list[float]:
        return [round(e, 3) for e in self.errors]


def _pyplot():
    """matplotlib's pyplot drawing to files only (imported when a plot is asked for)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_outcomes(report: dict, path) -> None:
    """The grasp experiment's outcomes as a bar chart PNG: successes and each failure."""
    plt = _pyplot()
    counts = {"placed on the target": report["successes"]}
    for failure in report["failures"]:
        reason = failure["reason"].split(":")[0][:40]
        counts[reason] = counts.get(reason, 0) + 1
    figure, axes = plt.subplots(figsize=(7, 0.5 + 0.45 * len(counts)))
    axes.barh(list(counts)[::-1], list(counts.values())[::-1], color="tab:blue")
    axes.set_xlabel("grasps")
    axes.set_title(f"{report['trials']} grasps: {100 * (report['success_rate'] or 0):.1f} % "
                   f"placed (paper 002: 94.64 %)")
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def plot_cumulative(errors_mm: list[float], path, title: str) -> None:
    """Normalised cumulative histogram of errors (paper 002, Figure 9) as a PNG."""
    plt = _pyplot()
    values = np.sort(np.asarray(errors_mm))
    figure, axes = plt.subplots(figsize=(6, 4))
    axes.step(values, 100 * np.arange(1, len(values) + 1) / len(values), where="post")
    axes.axvline(5.0, color="grey", linestyle="--", linewidth=1)
    axes.set_xlabel("distance error (mm)")
    axes.set_ylabel("experiments with a smaller error (%)")
    axes.set_title(title)
    axes.set_ylim(0, 101)
    axes.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
