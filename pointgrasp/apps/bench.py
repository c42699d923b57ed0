"""Speed benchmark: pointgrasp's pipeline against the plain Open3D pipeline.

Both run on the same frames in the same process, interleaved, so machine
noise hits them alike and their ratio is meaningful.
"""

from __future__ import annotations

import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from drivers.dataset import DatasetCamera
from drivers.frames import RGBDFrame
from pointgrasp.perception.scene import PerceptionParams, perceive


def plain_open3d_pipeline(frame: RGBDFrame, z_range=(0.3, 2.0)) -> int:
    """What a user would write with Open3D alone; returns the number of boxes.

    Voxel 5 mm, ``segment_plane`` (1 cm, 1000 iterations), ``estimate_normals``,
    ``detect_planar_patches``, ``cluster_dbscan`` (2 cm) of the points off the
    plane and ``get_oriented_bounding_box`` per cluster.
    """
    import open3d as o3d

    k = frame.intrinsics
    depth = np.where((frame.depth >= z_range[0]) & (frame.depth <= z_range[1]), frame.depth, 0)
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(frame.color)),
        o3d.geometry.Image(depth.astype(np.float32)), depth_scale=1.0,
        depth_trunc=z_range[1], convert_rgb_to_intensity=False)
    intrinsic = o3d.camera.PinholeCameraIntrinsic(k.width, k.height, k.fx, k.fy, k.cx, k.cy)
    cloud = o3d.geometry.PointCloud.create_from_rgbd_image(rgbd, intrinsic)
    cloud = cloud.voxel_down_sample(0.005)
    _, inliers = cloud.segment_plane(0.01, 3, 1000)
    rest = cloud.select_by_index(inliers, invert=True)
    rest.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.02, max_nn=30))
    rest.detect_planar_patches()
    labels = np.asarray(rest.cluster_dbscan(eps=0.02, min_points=10))
    boxes = 0
    for label in range(labels.max() + 1 if len(labels) else 0):
        cluster = rest.select_by_index(np.flatnonzero(labels == label))
        if len(cluster.points) >= 4:
            try:
                cluster.get_oriented_bounding_box()
                boxes += 1
            except RuntimeError:          # flat or degenerate cluster
                pass
    return boxes


def run_benchmark(datasets: list[Path], repeat: int = 5, seed: int = 0,
                  params: PerceptionParams | None = None) -> dict:
    """Time both pipelines on every frame of ``datasets``.

    Returns
    -------
    dict
        Medians per frame (ms) of both pipelines, their ratio, frame count and
        the stage medians of pointgrasp's pipeline.
    """
    frames = []
    for path in datasets:
        camera = DatasetCamera(path)
        frames.extend(camera.load(i) for i in camera.ids)
    ours, plain, stages, objects, boxes = [], [], {}, [], []
    for frame in tqdm(frames, desc="bench", unit="frame", disable=None, file=sys.stderr):
        perceive(frame, params, seed=seed)      # warm caches once per frame
        for _ in range(repeat):
            start = time.perf_counter()
            scene = perceive(frame, params, seed=seed)
            ours.append((time.perf_counter() - start) * 1e3)
            for name, value in scene.timing_ms.items():
                stages.setdefault(name, []).append(value)
            start = time.perf_counter()
            boxes.append(plain_open3d_pipeline(frame))
            plain.append((time.perf_counter() - start) * 1e3)
        objects.append(len(scene.objects))
    ours_median, plain_median = statistics.median(ours), statistics.median(plain)
    return {
        "frames": len(frames), "repeat": repeat, "cpus": os.cpu_count(),
        "stride": (params or PerceptionParams()).stride,
        "pointgrasp_median_ms": round(ours_median, 2),
        "open3d_median_ms": round(plain_median, 2),
        "speedup": round(plain_median / ours_median, 2),
        "pointgrasp_p90_ms": round(float(np.percentile(ours, 90)), 2),
        "stage_median_ms": {k: round(statistics.median(v), 2) for k, v in stages.items()},
        "objects_per_frame": round(statistics.mean(objects), 1),
        "open3d_boxes_per_frame": round(statistics.mean(boxes), 1),
    }


def run_batch_benchmark(datasets: list[Path], passes: int = 5,
                        params: PerceptionParams | None = None) -> dict:
    """Steady-state batch frames per second at 1 and 2 workers, and the scaling efficiency
    ``fps(2) / (2 fps(1))``."""
    import tempfile

    from pointgrasp.apps.batch import measure_throughput

    rates = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as out:
            rates[workers] = measure_throughput(datasets, workers, passes, Path(out), params)
    return {"frames_per_pass": sum(len(DatasetCamera(d)) for d in datasets), "passes": passes,
            "cpus": os.cpu_count(), "fps_1_worker": round(rates[1], 2),
            "fps_2_workers": round(rates[2], 2),
            "scaling_efficiency": round(rates[2] / (2 * rates[1]), 3)}


def run_sim_benchmark(rig_name: str = "vicra", frames: int = 50, seed: int = 0) -> dict:
    """Time one simulated RGB-D frame (render + sensor model) and the physics of a move.

    Frames are read after a small move each, so every render sees a new arm pose.
    """
    import math
    import time

    from drivers.sim import SimRig, load_rig

    sim = SimRig(load_rig(rig_name), seed=seed)
    try:
        sim.camera.read()                                 # creates the GL context
        render_ms, render_only_ms, move_ms = [], [], []
        joint = sim.robot.joint_names[0]
        for index in range(frames):
            start = time.perf_counter()
            sim.robot.move_joints({joint: math.radians(0.5 if index % 2 else -0.5)})
            move_ms.append((time.perf_counter() - start) * 1000)
            start = time.perf_counter()
            sim.render()
            render_only_ms.append((time.perf_counter() - start) * 1000)
            start = time.perf_counter()
            frame = sim.camera.read()
            render_ms.append((time.perf_counter() - start) * 1000)
        seconds_per_move = sim.time_s / (frames + 1)
    finally:
        sim.close()
    return {"rig": rig_name, "frames": frames, "cpus": os.cpu_count(),
            "resolution": [frame.intrinsics.width, frame.intrinsics.height],
            "frame_median_ms": round(float(np.median(render_ms)), 2),
            "frame_p90_ms": round(float(np.percentile(render_ms, 90)), 2),
            "render_only_median_ms": round(float(np.median(render_only_ms)), 2),
            "move_median_ms": round(float(np.median(move_ms)), 2),
            "simulated_s_per_move": round(seconds_per_move, 3)}


def run_marker_benchmark(frames: int = 40, seed: int = 0, repeat: int = 5) -> dict:
    """Time detection, pose, depth and fusion of the markers in simulated 640x480 frames.

    The frames (VICRA rig, realistic profile, the arm in random poses with its marker
    in view and one target marker on the table) are rendered first, then measured
    ``repeat`` times each.
    """
    import time

    from drivers.sim import SimRig, load_rig
    from drivers.sim.record import random_pose
    from pointgrasp.markers.detection import MarkerDetector

    rig = load_rig("vicra")
    sim = SimRig(rig, seed=seed)
    rng = np.random.default_rng(seed)
    try:
        images = []
        for _ in range(frames):
            sim.robot.move_joints(random_pose(sim, rng), speed=0.5)
            images.append(sim.camera.read())
    finally:
        sim.close()
    detector = MarkerDetector(rig.marker.dictionary, rig.marker.size, sizes={1: 0.05})
    times, seen = [], 0
    for frame in images:
        for _ in range(repeat):
            start = time.perf_counter()
            found = detector.measure(frame)
            times.append((time.perf_counter() - start) * 1000)
        seen += len(found.markers)
    return {"marker_frames": frames, "repeat": repeat, "cpus": os.cpu_count(),
            "markers_per_frame": round(seen / frames, 2),
            "marker_median_ms": round(float(np.median(times)), 3),
            "marker_p90_ms": round(float(np.percentile(times, 90)), 3)}


def format_report(report: dict) -> str:
    if "marker_median_ms" in report:
        return (f"markers: {report['marker_frames']} simulated 640x480 frames x "
                f"{report['repeat']} on {report['cpus']} CPUs, {report['markers_per_frame']} "
                f"markers per frame\ndetection + pose + depth + fusion: median "
                f"{report['marker_median_ms']:.2f} ms, p90 {report['marker_p90_ms']:.2f} ms "
                f"per frame")
    if "frame_median_ms" in report:
        return "\n".join([
            f"simulated {report['rig']}: {report['frames']} frames of "
            f"{report['resolution'][0]}x{report['resolution'][1]} on {report['cpus']} CPUs",
            f"RGB-D frame (render + sensor model): median {report['frame_median_ms']:.1f} ms, "
            f"p90 {report['frame_p90_ms']:.1f} ms (render alone "
            f"{report['render_only_median_ms']:.1f} ms)",
            f"a 0.5 degree move ({report['simulated_s_per_move']:.2f} s simulated): "
            f"{report['move_median_ms']:.1f} ms"])
    if "scaling_efficiency" in report:
        return "\n".join([
            f"batch: {report['frames_per_pass']} frames x {report['passes']} passes on "
            f"{report['cpus']} CPUs",
            f"1 worker: {report['fps_1_worker']:.1f} frames/s, 2 workers: "
            f"{report['fps_2_workers']:.1f} frames/s",
            f"scaling efficiency at 2 workers: {report['scaling_efficiency']:.2f}"])
    stages = ", ".join(f"{k} {v:.1f}" for k, v in report["stage_median_ms"].items()
                       if k != "total")
    return "\n".join([
        f"frames: {report['frames']} x {report['repeat']} runs on {report['cpus']} CPUs, "
        f"stride {report['stride']}",
        f"pointgrasp median: {report['pointgrasp_median_ms']:.1f} ms per frame "
        f"(p90 {report['pointgrasp_p90_ms']:.1f}; {stages})",
        f"plain Open3D median: {report['open3d_median_ms']:.1f} ms per frame",
        f"speed-up: {report['speedup']:.2f}x",
        f"objects per frame: pointgrasp {report['objects_per_frame']}, "
        f"Open3D boxes {report['open3d_boxes_per_frame']}",
    ])
