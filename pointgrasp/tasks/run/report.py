"""The grasp run's record: the log, the frames, the overlays, the table of picks, run.json.

Everything is kept in the run folder as it happens: ``log.txt`` line by line,
``frames/`` (dataset layout) and ``overlays/`` as each frame is read,
``calibration.json`` once the calibration is known, and ``run.json`` when the run ends.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from calibration.store import CalibrationRecord, write_calibration
from drivers.dataset import DatasetWriter
from drivers.files import OwnedFolder
from drivers.frames import Camera, RGBDFrame
from pointgrasp.markers.detection import MarkerFrame
from pointgrasp.markers.overlay import draw_markers
from pointgrasp.perception.overlay import draw_overlay, write_image
from pointgrasp.perception.scene import DetectedObject, Scene


def json_ready(value):
    """``value`` with NaN and infinities as None: JSON has no NaN."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


@dataclass
class Pick:
    """One object's pick: what was planned, how the servo went, and what vision saw.

    ``object`` numbers the objects in the order they were picked (largest first).

    ``final_error_mm`` is the servo's last marker error above the object (vision);
    ``grasped``: vision saw the object leave the table; ``placed``: vision saw it on
    its target marker afterwards.
    """

    object: int
    center: list[float]          # the object's box centre when planned, camera frame (m)
    shape_mm: list[float]
    width_mm: float
    target_marker: int | None
    servo_iterations: int = 0
    final_error_mm: float | None = None
    tool_angle_deg: float | None = None
    attempts: int = 0
    grasped: bool = False
    placed: bool = False
    reason: str = ""

    @classmethod
    def of(cls, index: int, obj: DetectedObject) -> Pick:
        """The pick numbered ``index`` of ``obj``, before any target is chosen."""
        return cls(index, [round(float(v), 4) for v in obj.box.center],
                   [round(1000 * s, 1) for s in obj.box.size],
                   round(1000 * obj.grasp.width, 1), None)

    def to_dict(self) -> dict:
        return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(self).items()}


def run_report(calibration: dict, picks: list[Pick], stopped: str, folder: Path) -> dict:
    """``run.json`` and ``run --json``: the calibration summary, the table of picks and why
    the run stopped (None when it did not), JSON-ready."""
    return json_ready({"calibration": calibration,
                       "picks": [p.to_dict() for p in picks],
                       "stopped": {"reason": stopped} if stopped else None,
                       "folder": str(folder)})


class RunRecord:
    """The run folder, written as the run goes.

    Parameters
    ----------
    folder : path
        The run folder; every file written is claimed in it (what ``--overwrite`` may
        remove later).
    camera : Camera
        The rig's own camera, whose depth scale the stored frames keep.
    progress : callable, optional
        Called with each log line (a progress display).
    """

    def __init__(self, folder: str | Path, camera: Camera, progress=None):
        self.folder = Path(folder)
        self.files = OwnedFolder(self.folder)
        self.progress = progress
        self._camera = camera
        self._log = self.files.claim(self.folder / "log.txt").open("a", buffering=1)
        self._frames: DatasetWriter | None = None
        self._frame_count = 0

    def log(self, message: str) -> None:
        """A line in ``log.txt`` (time-stamped) and to the progress display."""
        self._log.write(f"{time.strftime('%H:%M:%S')} {message}\n")
        if self.progress is not None:
            self.progress(message)

    def store(self, frame: RGBDFrame, name: str) -> RGBDFrame:
        """Store ``frame`` in ``frames/`` as the next frame, ``NNNN-name``; returns it with
        that id."""
        frame_id = f"{self._frame_count:04d}-{name}"
        self._frame_count += 1
        if self._frames is None:
            from drivers.record import camera_depth_scale

            self._frames = DatasetWriter(self.folder / "frames", frame.intrinsics,
                                         camera_depth_scale(self._camera), owner=self.files)
        frame = replace(frame, id=frame_id)
        self._frames.write(frame)
        return frame

    def overlay(self, frame: RGBDFrame, scene: Scene, markers: MarkerFrame) -> None:
        """``overlays/<frame id>.png``: what perception and the marker detector saw."""
        image = draw_overlay(frame, scene)
        marked = draw_markers(replace(frame, color=image), markers)
        write_image(self.files.claim(self.folder / "overlays" / f"{frame.id}.png"), marked)

    def write_calibration(self, record: CalibrationRecord) -> None:
        """``calibration.json``: the calibration the run uses."""
        write_calibration(self.files.claim(self.folder / "calibration.json"), record)

    def close(self, report: dict) -> None:
        """Write ``run.json`` and close the log."""
        self.files.write_json(self.folder / "run.json", report)
        self._log.close()
