"""Batch perception over captured datasets: resumable, on local processes or on Ray.

Every frame becomes ``DIR/frames/ID.json`` (the frame object of
``pointgrasp perceive --json``), written atomically, so after any interruption a
frame is either done or absent and a rerun does exactly the rest. Frames that
fail are listed in ``DIR/failures.jsonl`` and retried by the next run.
``DIR/summary.csv`` and ``DIR/summary.parquet`` are rebuilt from all the frame
files at the end of each run.
"""

from __future__ import annotations

import csv
import io
import json
import os
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

from drivers.dataset import DatasetCamera, write_atomically
from drivers.errors import DriverError
from pointgrasp.errors import PointgraspError
from pointgrasp.scene import PerceptionParams


class BatchError(PointgraspError):
    """Bad batch arguments (datasets, output folder, executor)."""


@dataclass(frozen=True)
class FrameTask:
    """One frame to process: where it is and the name of its result."""

    dataset: str
    frame_id: str
    key: str


@dataclass
class BatchReport:
    """What a run did."""

    total: int = 0
    processed: int = 0
    skipped: int = 0
    failures: list[dict] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"frames": self.total, "processed": self.processed, "skipped": self.skipped,
                "failed": len(self.failures), "seconds": round(self.seconds, 3),
                "frames_per_second": round(self.processed / self.seconds, 2)
                if self.seconds > 0 else None}


def plan_tasks(datasets: list[Path]) -> list[FrameTask]:
    """Every frame of ``datasets``; results are named by frame id, prefixed by the
    dataset's folder name when there are several datasets.

    Raises
    ------
    DatasetError
        When a dataset cannot be opened.
    BatchError
        When two datasets share a folder name.
    """
    names = [Path(d).resolve().name for d in datasets]
    if len(set(names)) != len(names):
        raise BatchError("datasets must have distinct folder names: " + ", ".join(names))
    tasks = []
    for path, name in zip(datasets, names, strict=True):
        camera = DatasetCamera(path)
        for frame_id in camera.ids:
            key = frame_id if len(datasets) == 1 else f"{name}/{frame_id}"
            tasks.append(FrameTask(str(Path(path).resolve()), frame_id, key))
    return tasks


def frame_path(out: Path, key: str) -> Path:
    return out / "frames" / f"{key}.json"


# --- worker side -------------------------------------------------------------------

_CAMERAS: dict[str, DatasetCamera] = {}


def _init_worker() -> None:
    """One thread per worker process: the processes are the parallelism."""
    import cv2

    cv2.setNumThreads(1)


def process_frame(task: FrameTask, out: str, params: PerceptionParams, seed: int,
                  overlay: bool) -> dict:
    """Perceive one frame and write its JSON (and overlay); never raises for bad input.

    Returns
    -------
    dict
        ``{"key", "status": "ok"}`` or ``{"key", "status": "failed", "reason"}``.
    """
    from pointgrasp.scene import perceive
    from pointgrasp.viz import draw_overlay

    try:
        camera = _CAMERAS.get(task.dataset)
        if camera is None:
            camera = _CAMERAS[task.dataset] = DatasetCamera(task.dataset)
        frame = camera.load(task.frame_id)
        scene = perceive(frame, params, seed=seed)
    except (DriverError, PointgraspError) as exc:
        return {"key": task.key, "dataset": task.dataset, "status": "failed",
                "reason": str(exc)}
    doc = scene.to_dict()
    doc["id"] = task.key
    if overlay:
        import cv2

        ok, png = cv2.imencode(".png", cv2.cvtColor(draw_overlay(frame, scene),
                                                    cv2.COLOR_RGB2BGR))
        if ok:
            write_atomically(Path(out) / "overlays" / f"{task.key}.png", png.tobytes())
    # The frame file last: its presence means the frame is done.
    write_atomically(frame_path(Path(out), task.key), (json.dumps(doc) + "\n").encode())
    return {"key": task.key, "status": "ok"}


# --- executors ----------------------------------------------------------------------

_ONE_THREAD = {name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                      "MKL_NUM_THREADS")}


@contextmanager
def _worker_pool(workers: int):
    """A process pool whose workers use one thread each (BLAS reads its thread count
    from the environment when numpy is imported, so it is set before they start)."""
    saved = {name: os.environ.get(name) for name in _ONE_THREAD}
    os.environ.update(_ONE_THREAD)
    try:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                                 initializer=_init_worker) as pool:
            yield pool
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _run_local(tasks, out, params, seed, overlay, workers):
    with _worker_pool(workers) as pool:
        pending = {pool.submit(process_frame, t, str(out), params, seed, overlay) for t in tasks}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                yield future.result()


def _run_ray(tasks, out, params, seed, overlay, workers, address):
    try:
        import ray
    except ImportError:
        raise BatchError("the Ray executor needs Ray: pip install 'pointgrasp[ray]'") from None
    started_here = not ray.is_initialized()
    if started_here:
        try:
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise BatchError(f"cannot reach the Ray cluster at {address}: {exc}") from None

    @ray.remote(num_cpus=1)
    def remote(task):
        _init_worker()
        return process_frame(task, str(out), params, seed, overlay)

    try:
        pending = [remote.remote(t) for t in tasks]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                yield ray.get(ref)
    finally:
        if started_here:
            ray.shutdown()


def run_batch(datasets: list[Path], out: Path, workers: int | None = None,
              executor: str = "local", address: str | None = None,
              params: PerceptionParams | None = None, seed: int = 0,
              overlay: bool = False, progress: bool | None = None) -> BatchReport:
    """Perceive every frame of ``datasets`` not yet done in ``out``.

    Parameters
    ----------
    datasets : list of path
    out : path
        Output folder (created).
    workers : int, optional
        Processes (local) or CPUs (a local Ray); all cores by default.
    executor : {"local", "ray"}
    address : str, optional
        Address of a Ray cluster; a local Ray when absent.
    progress : bool, optional
        Show a progress bar; by default when stderr is a terminal.
    """
    if executor not in ("local", "ray"):
        raise BatchError(f"unknown executor {executor!r}: use local or ray")
    workers = workers or os.cpu_count() or 1
    if workers < 1:
        raise BatchError("--workers must be at least 1")
    params = params or PerceptionParams()
    out = Path(out)
    tasks = plan_tasks(datasets)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    for stale in (out / "frames").rglob(".*"):     # temporary files of a killed run
        stale.unlink(missing_ok=True)
    todo = [t for t in tasks if not frame_path(out, t.key).is_file()]
    report = BatchReport(total=len(tasks), skipped=len(tasks) - len(todo))
    start = time.perf_counter()
    results = (_run_local(todo, out, params, seed, overlay, workers) if executor == "local"
               else _run_ray(todo, out, params, seed, overlay, workers, address))
    with open(out / "failures.jsonl", "w") as failures, \
            tqdm(total=len(todo), desc="batch", unit="frame", disable=None if progress is None
                 else not progress, file=sys.stderr) as bar:
        for result in results:
            if result["status"] == "ok":
                report.processed += 1
            else:
                failure = {"id": result["key"], "dataset": result["dataset"],
                           "reason": result["reason"]}
                report.failures.append(failure)
                failures.write(json.dumps(failure) + "\n")
                failures.flush()
            bar.update(1)
    report.seconds = time.perf_counter() - start
    write_summaries(out, [t.key for t in tasks])
    return report


# --- summaries ----------------------------------------------------------------------

SUMMARY_COLUMNS = ["id", "objects", "feasible_grasps", "plane_nx", "plane_ny", "plane_nz",
                   "plane_offset", "plane_inlier_ratio"]


def summary_row(doc: dict) -> dict:
    """One summary row of a frame document."""
    plane = doc["plane"]
    row = {"id": doc["id"], "objects": len(doc["objects"]),
           "feasible_grasps": sum(o["grasp"]["feasible"] for o in doc["objects"]),
           "plane_nx": plane["normal"][0], "plane_ny": plane["normal"][1],
           "plane_nz": plane["normal"][2], "plane_offset": plane["offset"],
           "plane_inlier_ratio": plane["inlier_ratio"]}
    row.update({f"timing_ms_{k}": v for k, v in doc["timing_ms"].items()})
    return row


def write_summaries(out: Path, keys: list[str]) -> list[dict]:
    """Rebuild ``summary.csv`` and ``summary.parquet`` from the frame files of ``keys``."""
    rows = []
    for key in keys:
        path = frame_path(out, key)
        if path.is_file():
            rows.append(summary_row(json.loads(path.read_text())))
    columns = list(SUMMARY_COLUMNS)
    for row in rows:
        columns.extend(k for k in row if k not in columns)
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    write_atomically(out / "summary.csv", text.getvalue().encode())
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(rows, schema=pa.schema(
        [(c, pa.string() if c == "id" else pa.int64() if c in ("objects", "feasible_grasps")
          else pa.float64()) for c in columns]))
    buffer = pa.BufferOutputStream()
    pq.write_table(table, buffer)
    write_atomically(out / "summary.parquet", buffer.getvalue().to_pybytes())
    return rows


def measure_throughput(datasets: list[Path], workers: int, passes: int, out: Path,
                       params: PerceptionParams | None = None) -> float:
    """Frames per second of the local executor on ``passes`` copies of every frame.

    The pool is warmed up first (one frame per worker), so process start-up and
    imports are not counted: this is the steady-state rate.
    """
    params = params or PerceptionParams()
    base = plan_tasks(datasets)
    tasks = [FrameTask(t.dataset, t.frame_id, f"{index}/{t.key}")
             for index in range(passes) for t in base]
    with _worker_pool(workers) as pool:
        warm = [pool.submit(process_frame, FrameTask(t.dataset, t.frame_id, f"warm{i}"),
                            str(out), params, 0, False)
                for i, t in enumerate(base[:1] * workers)]
        wait(warm)
        start = time.perf_counter()
        for future in [pool.submit(process_frame, t, str(out), params, 0, False)
                       for t in tasks]:
            future.result()
        return len(tasks) / (time.perf_counter() - start)
