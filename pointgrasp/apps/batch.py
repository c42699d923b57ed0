"""Batch perception over captured datasets: resumable, on local processes or on Ray.

Every frame becomes ``DIR/frames/ID.json`` (the frame object of
``pointgrasp perceive --json``, with the frame's markers as ``pointgrasp marker --json``
gives them when markers are measured), written atomically and flushed to disk, so after
any interruption a frame is either done or absent and a rerun does exactly the
rest. Frames that fail are listed in ``DIR/failures.jsonl`` and retried by the
next run. ``DIR/summary.csv`` and ``DIR/summary.parquet`` are rebuilt from all
the frame files at the end of each run, however it ends. ``DIR/batch.json``
records the datasets and parameters (the marker options and the calibration's
corrections too), and a rerun with others is refused, so results of different
settings never mix.
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import os
import socket
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path

from tqdm import tqdm

from drivers.dataset import DatasetCamera, display_name
from drivers.documents import DocumentError, parse_json, read_document
from drivers.errors import DriverError
from drivers.files import TEMPORARY_PREFIX, temporary_target, write_atomically
from pointgrasp.errors import PointgraspError
from pointgrasp.markers.detection import MarkerDetector
from pointgrasp.perception.scene import PerceptionParams
from pointgrasp.tasks.camera_correction import FrameCorrection, load_correction


class BatchError(PointgraspError):
    """Bad batch arguments (datasets, output folder, executor)."""


@dataclass(frozen=True)
class FrameTask:
    """One frame to process: where it is and the name of its result."""

    dataset: str
    frame_id: str
    key: str


@dataclass(frozen=True)
class MarkerOptions:
    """How ``batch --markers`` measures markers, as ``pointgrasp marker`` does: the ArUco
    ``dictionary`` name, the black square's ``size`` (m) and the corner ``refine`` method
    (:class:`~pointgrasp.markers.detection.MarkerDetector`'s), plain values from which
    each worker builds its own detector."""

    dictionary: str = "DICT_4X4_50"
    size: float = 0.04
    refine: str = "edges"

    def detector(self, correction: FrameCorrection) -> MarkerDetector:
        """The detector ``pointgrasp marker`` builds, with the fusion noise of ``correction``;
        ParameterError for an unknown dictionary or refinement, or a bad size."""
        return MarkerDetector(self.dictionary, self.size, refine=self.refine,
                              noise=correction.noise())


@dataclass(frozen=True)
class BatchSettings:
    """What every frame is processed with (sent to the workers, so plain values only):
    perception ``params`` and RANSAC ``seed``, ``overlay`` (write ``DIR/overlays/ID.png``),
    ``markers`` (None: none measured) and a calibration's ``correction``, applied to each
    frame before perception and markers."""

    params: PerceptionParams = field(default_factory=PerceptionParams)
    seed: int = 0
    overlay: bool = False
    markers: MarkerOptions | None = None
    correction: FrameCorrection = field(default_factory=FrameCorrection)


@dataclass
class BatchReport:
    """What a run did."""

    total: int = 0
    processed: int = 0
    skipped: int = 0
    failures: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    aborted: str | None = None          # why the run stopped before the end, if it did

    def to_dict(self) -> dict:
        return {"frames": self.total, "processed": self.processed, "skipped": self.skipped,
                "failed": len(self.failures), "seconds": round(self.seconds, 3),
                "frames_per_second": round(self.processed / self.seconds, 2)
                if self.seconds > 0 else None, "aborted": self.aborted}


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
    names = [display_name(Path(d).resolve().name) for d in datasets]   # keys go to CSV, JSON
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
_DETECTORS: dict[tuple, MarkerDetector] = {}


def _init_worker() -> None:
    """One thread per worker process (the processes are the parallelism), and on Linux
    death with the parent, so that a killed run leaves no orphaned workers behind."""
    import cv2

    cv2.setNumThreads(1)
    if sys.platform.startswith("linux"):
        import ctypes
        import signal

        try:
            PR_SET_PDEATHSIG = 1
            ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except OSError:                 # no libc by that name: workers may outlive a kill
            pass


def process_frame(task: FrameTask, out: str, settings: BatchSettings) -> dict:
    """Perceive one frame (and measure its markers) and write its JSON (and overlay).

    Any error is returned as the frame's failure, so one frame never stops the others.

    Returns
    -------
    dict
        ``{"key", "dataset", "status": "ok"}`` or the same with ``"status": "failed"``
        and ``"reason"``.
    """
    try:
        _process(task, out, settings)
    except (DriverError, PointgraspError) as exc:
        return {"key": task.key, "dataset": task.dataset, "status": "failed",
                "reason": str(exc)}
    except Exception as exc:            # a bug or a full disk: report it, do not stop the run
        return {"key": task.key, "dataset": task.dataset, "status": "failed",
                "reason": f"{type(exc).__name__}: {exc}"}
    return {"key": task.key, "dataset": task.dataset, "status": "ok"}


def _process(task: FrameTask, out: str, settings: BatchSettings) -> None:
    from pointgrasp.perception.overlay import draw_overlay
    from pointgrasp.perception.scene import perceive

    camera = _CAMERAS.get(task.dataset)
    if camera is None:
        camera = _CAMERAS[task.dataset] = DatasetCamera(task.dataset)
    # One correction for both, as perceive and marker apply it.
    frame = settings.correction.apply(camera.load(task.frame_id))
    scene = perceive(frame, settings.params, seed=settings.seed)
    doc = scene.to_dict()
    doc["id"] = task.key
    found = None
    if settings.markers is not None:
        found = _detector(settings.markers, settings.correction).measure(frame)
        doc["markers"] = [m.to_dict() for m in found.markers.values()]
        doc["markers_rejected"] = [{"id": i, "reason": r} for i, r in found.rejected]
    if settings.overlay:
        import cv2

        image = draw_overlay(frame, scene)
        if found is not None:
            from pointgrasp.markers.overlay import draw_markers

            image = draw_markers(replace(frame, color=image), found)
        ok, png = cv2.imencode(".png", cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
        if ok:
            write_atomically(Path(out) / "overlays" / f"{task.key}.png", png.tobytes())
    # The frame file last: its presence means the frame is done.
    write_atomically(frame_path(Path(out), task.key), (json.dumps(doc) + "\n").encode())


def _detector(markers: MarkerOptions, correction: FrameCorrection) -> MarkerDetector:
    """The worker's detector for these options, built once (edge refinement precomputes)."""
    key = (markers, correction.noise())
    if key not in _DETECTORS:
        _DETECTORS[key] = markers.detector(correction)
    return _DETECTORS[key]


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


def _bounded(tasks, limit, submit, wait_some, pending):
    """Results as they come, with at most ``limit`` tasks submitted and unfinished, so
    that an interruption (Ctrl-C, a dead worker) stops the run promptly.

    ``submit(task)`` returns a handle; ``wait_some(handles)`` returns the results of
    the finished ones and the handles still pending. ``pending`` (a list the caller
    owns) holds the unfinished handles, for the caller to cancel.
    """
    queue = iter(tasks)
    while True:
        while len(pending) < limit:
            task = next(queue, None)
            if task is None:
                break
            pending.append(submit(task))
        if not pending:
            return
        results, still = wait_some(pending)
        pending[:] = still
        yield from results


def _run_local(tasks, out, settings, workers):
    def wait_some(futures):
        done, rest = wait(futures, return_when=FIRST_COMPLETED)
        return [f.result() for f in done], list(rest)

    with _worker_pool(workers) as pool:
        try:
            yield from _bounded(
                tasks, 2 * workers,
                lambda task: pool.submit(process_frame, task, str(out), settings),
                wait_some, [])
        finally:
            pool.shutdown(wait=True, cancel_futures=True)      # only running frames finish


def _import_ray():
    try:
        import ray
    except ImportError:
        raise BatchError("the Ray executor needs Ray: pip install 'pointgrasp[ray]'") from None
    return ray


def _check_reachable(address: str, timeout: float = 3.0) -> None:
    """Fail fast on a Ray address nobody answers at (Ray itself retries for minutes)."""
    if address == "auto":
        return
    host, _, port = address.split("://")[-1].rpartition(":")
    try:
        with socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout):
            pass
    except (OSError, ValueError) as exc:
        raise BatchError(f"no Ray cluster answers at {address} ({exc})") from None


def _run_ray(tasks, out, settings, workers, address):
    ray = _import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        try:
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = f"the Ray cluster at {address}" if address else "a local Ray"
            raise BatchError(f"cannot start {where}: {exc}") from None

    @ray.remote(num_cpus=1)
    def remote(task):
        _init_worker()
        return process_frame(task, str(out), settings)

    def wait_some(refs):
        done, rest = ray.wait(refs, num_returns=1)
        return ray.get(done), rest

    pending: list = []
    try:
        yield from _bounded(tasks, 2 * workers, remote.remote, wait_some, pending)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started_here:
            ray.shutdown()


def _write_manifest(out: Path, tasks: list[FrameTask], settings: BatchSettings) -> None:
    """Record what the results in ``out`` were made from; refuse to mix in other runs.

    ``markers`` and ``calibration`` are recorded only when used, so that a folder made
    before they existed resumes; the calibration by what it corrects, not by its path.
    """
    manifest = {"datasets": sorted({t.dataset for t in tasks}),
                "params": json.loads(json.dumps(asdict(settings.params))),
                "seed": settings.seed, "overlay": settings.overlay}
    if settings.markers is not None:
        manifest["markers"] = asdict(settings.markers)
    if settings.correction != FrameCorrection():
        manifest["calibration"] = json.loads(json.dumps(asdict(settings.correction)))
    path = out / "batch.json"
    if path.is_file():
        try:
            earlier = read_document(path, allow_nonfinite=True)
        except (OSError, DocumentError):
            earlier = None
        if earlier != manifest:
            old = earlier if isinstance(earlier, dict) else {}
            differing = [k for k in {**old, **manifest} if old.get(k) != manifest.get(k)]
            raise BatchError(f"{out} holds results of a run with other {', '.join(differing)}"
                             f": resume with the same arguments or use another --out")
        return
    write_atomically(path, (json.dumps(manifest, indent=2) + "\n").encode())


def _read_failures(path: Path) -> list[dict]:
    """The failures a previous run recorded (unreadable lines are dropped)."""
    failures = []
    if path.is_file():
        for line in path.read_text(errors="replace").splitlines():
            try:
                failure = parse_json(line, allow_nonfinite=True)
            except DocumentError:
                continue
            if isinstance(failure, dict) and "id" in failure:
                failures.append(failure)
    return failures


FRAME_KEYS = frozenset({"id", "plane", "objects", "timing_ms"})
MARKER_KEYS = frozenset({"markers", "markers_rejected"})


def _done(path: Path, keys: frozenset[str] = FRAME_KEYS) -> bool:
    """Whether a frame file is complete (holds ``keys``); a damaged one is removed so the
    frame is redone."""
    if not path.is_file():
        return False
    try:
        doc = read_document(path, allow_nonfinite=True)
        if isinstance(doc, dict) and keys <= set(doc):
            return True
    except (OSError, DocumentError):
        pass
    path.unlink(missing_ok=True)
    return False


def run_batch(datasets: list[Path], out: Path, workers: int | None = None,
              executor: str = "local", address: str | None = None,
              settings: BatchSettings | None = None, *, calibration: str | Path | None = None,
              progress: bool | None = None) -> BatchReport:
    """Perceive every frame of ``datasets`` (and measure its markers) not yet done in ``out``.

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
    settings : BatchSettings, optional
        Perception parameters, seed, overlay and markers (default: perception only).
    calibration : path, optional
        A calibration file whose corrections (:func:`load_correction`, as ``perceive`` and
        ``marker`` apply them) replace ``settings.correction``.
    progress : bool, optional
        Show a progress bar; by default when stderr is a terminal.

    Raises
    ------
    BatchError, DatasetError, ParameterError, CalibrationFileError
        Bad arguments, found before any frame is processed.
    """
    if executor not in ("local", "ray"):
        raise BatchError(f"unknown executor {executor!r}: use local or ray")
    if workers is None:
        workers = os.cpu_count() or 1
    if workers < 1:
        raise BatchError("--workers must be at least 1")
    if executor == "ray":
        _import_ray()
        if address:
            _check_reachable(address)
    settings = settings or BatchSettings()
    settings.params.validate()
    out = Path(out).resolve()          # workers (and Ray nodes) write here, not to their cwd
    tasks = plan_tasks(datasets)
    if calibration is not None:        # the same for every dataset: its size must be theirs
        settings = replace(settings, correction=[
            load_correction(str(calibration), DatasetCamera(d).intrinsics)
            for d in datasets][0])
    if settings.markers is not None:
        settings.markers.detector(settings.correction)    # bad options fail here, once
    if out.exists() and not out.is_dir():
        raise BatchError(f"{out} exists and is not a folder")
    (out / "frames").mkdir(parents=True, exist_ok=True)
    with _exclusive(out):
        return _run_batch_locked(out, tasks, workers, executor, address, settings,
                                 progress=progress)


LOCK_NAME = ".batch.lock"


@contextmanager
def _exclusive(out: Path):
    """Hold ``out/.batch.lock`` (``flock``) while a batch writes into ``out``.

    The kernel drops the lock when its holder exits, however it exits, so a lock
    left by a killed batch never blocks the next one; the file itself stays, naming
    its last holder.
    """
    path = out / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 4096, 0).decode(errors="replace").strip()
            raise BatchError(f"{out} is in use by another batch ({holder or 'starting'}): "
                             f"wait for it to end, or use another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()}, started {time.strftime('%Y-%m-%d %H:%M:%S')}\n"
                  .encode(), 0)
        yield
    finally:
        os.close(fd)                 # releases the lock


def _run_batch_locked(out: Path, tasks: list[FrameTask], workers: int, executor: str,
                      address: str | None, settings: BatchSettings, *,
                      progress: bool | None) -> BatchReport:
    _write_manifest(out, tasks, settings)
    for folder in (out / "frames", out / "overlays"):    # temporary files of a killed run
        for stale in folder.rglob(f"{TEMPORARY_PREFIX}*"):
            if stale.is_file() and temporary_target(stale.name) is not None:
                stale.unlink(missing_ok=True)
    keys = FRAME_KEYS | MARKER_KEYS if settings.markers is not None else FRAME_KEYS
    todo = [t for t in tasks if not _done(frame_path(out, t.key), keys)]
    earlier_failures = _read_failures(out / "failures.jsonl")
    attempted: set[str] = set()
    report = BatchReport(total=len(tasks), skipped=len(tasks) - len(todo))
    start = time.perf_counter()
    results = (_run_local(todo, out, settings, workers) if executor == "local"
               else _run_ray(todo, out, settings, workers, address))
    try:
        with tqdm(total=len(todo), desc="batch", unit="frame", file=sys.stderr,
                  disable=None if progress is None else not progress) as bar:
            for result in results:
                attempted.add(result["key"])
                if result["status"] == "ok":
                    report.processed += 1
                else:
                    report.failures.append({"id": result["key"], "dataset": result["dataset"],
                                            "reason": result["reason"]})
                bar.update(1)
    except BrokenProcessPool:
        report.aborted = "a worker process died (out of memory?); rerun to finish the rest"
    finally:
        # Whatever happened, what was done is summarised and no failure is forgotten:
        # earlier ones stand for the frames this run did not get to.
        report.seconds = time.perf_counter() - start
        failures = report.failures + [f for f in earlier_failures
                                      if f.get("id") not in attempted and
                                      not frame_path(out, str(f.get("id"))).is_file()]
        write_atomically(out / "failures.jsonl",
                         "".join(json.dumps(f) + "\n" for f in failures).encode())
        write_summaries(out, [t.key for t in tasks])
    return report


# --- summaries ----------------------------------------------------------------------

SUMMARY_COLUMNS = ["id", "objects", "feasible_grasps", "plane_nx", "plane_ny", "plane_nz",
                   "plane_offset", "plane_inlier_ratio"]
INTEGER_COLUMNS = ("objects", "feasible_grasps", "markers")


def summary_row(doc: dict) -> dict:
    """One summary row of a frame document."""
    plane = doc["plane"]
    row = {"id": doc["id"], "objects": len(doc["objects"]),
           "feasible_grasps": sum(o["grasp"]["feasible"] for o in doc["objects"]),
           "plane_nx": plane["normal"][0], "plane_ny": plane["normal"][1],
           "plane_nz": plane["normal"][2], "plane_offset": plane["offset"],
           "plane_inlier_ratio": plane["inlier_ratio"]}
    if "markers" in doc:               # batch --markers: the markers measured
        row["markers"] = len(doc["markers"])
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
        [(c, pa.string() if c == "id" else pa.int64() if c in INTEGER_COLUMNS
          else pa.float64()) for c in columns]))
    buffer = pa.BufferOutputStream()
    pq.write_table(table, buffer)
    write_atomically(out / "summary.parquet", buffer.getvalue().to_pybytes())
    return rows


def measure_throughput(datasets: list[Path], workers: int, passes: int, out: Path,
                       params: PerceptionParams | None = None) -> float:
    """Frames per second of the local executor on ``passes`` copies of every frame.

    The pool is warmed up first (a few frames per worker, so that every worker has
    started and imported), so start-up is not counted: this is the steady-state rate.
    """
    settings = BatchSettings(params or PerceptionParams())
    base = plan_tasks(datasets)
    tasks = [FrameTask(t.dataset, t.frame_id, f"{index}/{t.key}")
             for index in range(passes) for t in base]
    with _worker_pool(workers) as pool:
        warm = [pool.submit(process_frame, FrameTask(t.dataset, t.frame_id, f"warm{i}"),
                            str(out), settings)
                for i, t in enumerate(base[:1] * (4 * workers))]
        wait(warm)
        start = time.perf_counter()
        results = [future.result() for future in
                   [pool.submit(process_frame, t, str(out), settings) for t in tasks]]
        rate = len(tasks) / (time.perf_counter() - start)
    failed = [r for r in results if r["status"] != "ok"]
    if failed:
        raise BatchError(f"{len(failed)} frames failed while timing, e.g. {failed[0]['reason']}")
    return rate
