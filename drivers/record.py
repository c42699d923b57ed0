"""Recording any :class:`~drivers.frames.Camera` into the project's dataset layout.

::

    OUT/camera.json   the camera's colour intrinsics and depth scale (units per metre)
    OUT/color/ID.png  RGB
    OUT/depth/ID.png  uint16 depth registered to colour, 0 = no reading

Every file is written atomically (a temporary file and a rename), frame by frame, so
a camera that fails midway leaves every frame recorded before it whole.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

from drivers.cameras.base import EndOfRecording
from drivers.dataset import DatasetWriter
from drivers.errors import DriverError
from drivers.frames import Camera

DEFAULT_DEPTH_SCALE = 1000.0        # millimetres, for a camera that does not say


def camera_depth_scale(camera: Camera) -> float:
    """Depth units per metre to record ``camera``'s depth with.

    The camera's own scale (``depth_scale``, or ``info.depth_scale`` of a dataset) keeps
    its raw depth exact; else millimetres.
    """
    scale = getattr(camera, "depth_scale", None)
    if scale is None:
        scale = getattr(getattr(camera, "info", None), "depth_scale", None)
    return float(scale) if scale else DEFAULT_DEPTH_SCALE


def record(camera: Camera, out: str | os.PathLike, frames: int,
           progress: Callable[[int], object] | None = None) -> int:
    """Record ``frames`` frames of ``camera`` into the dataset folder ``out``.

    Parameters
    ----------
    camera : Camera
        Any camera (a device, a recording, a dataset).
    out : path
        Dataset folder, created; frames are named ``000000``, ``000001``, ... in
        capture order.
    frames : int
        How many frames to record (>= 0).
    progress : callable, optional
        Called with 1 after each frame written (``tqdm.update`` fits).

    Returns
    -------
    int
        Frames written: ``frames``, or fewer when a recording or dataset ends first
        (:class:`~drivers.cameras.EndOfRecording`).

    Raises
    ------
    DriverError
        Whatever the camera raised (a timeout, an unplugged device); the frames
        written before it stay in ``out``, each whole.
    """
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 0:
        raise DriverError(f"frames must be a whole number >= 0, got {frames!r}")
    out = Path(out)
    writer = None
    written = 0
    for index in range(frames):
        try:
            frame = camera.read()
        except EndOfRecording:
            break
        if writer is None:
            # After the first read: some SDKs give the depth scale with the frames.
            writer = DatasetWriter(out, frame.intrinsics, camera_depth_scale(camera))
        writer.write(replace(frame, id=f"{index:06d}"))
        written += 1
        if progress is not None:
            progress(1)
    return written
