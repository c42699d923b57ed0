"""Hardware RGB-D cameras behind the :class:`~drivers.frames.Camera` protocol, each SDK an
optional extra imported only when its camera opens.

=============  ==============================  ===================================
name           class                           extra (PyPI package)
=============  ==============================  ===================================
``realsense``  :class:`RealSenseCamera`        ``realsense`` (pyrealsense2)
``astra``      :class:`OpenNICamera`           ``openni`` (openni) + Orbbec's OpenNI2
``orbbec``     :class:`OrbbecCamera`           ``orbbec`` (pyorbbecsdk2)
``dataset``    :class:`DatasetReplayCamera`    none: replays a dataset folder
=============  ==============================  ===================================

:func:`open_camera` opens one by name with options that mean the same for every camera
(``device``, ``playback``, ``width``, ``height``, ``fps``, ``timeout_s``) and a few of
its own (``openni_lib``, ``registration``, ``calibration`` for ``astra``; ``align`` for
``orbbec``; ``path`` for ``dataset``, also written ``dataset:PATH``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from drivers.cameras.base import (
    CameraBase,
    CameraError,
    CameraTimeout,
    EndOfRecording,
    MissingSDKError,
    color_to_rgb,
    depth_to_metres,
    intrinsics_from_fov,
    units_per_metre,
    unmirror,
)
from drivers.cameras.openni2 import OpenNICamera, SoftwareRegistration, rgbd_from_openni
from drivers.cameras.orbbec import OrbbecCamera, rgbd_from_orbbec
from drivers.cameras.realsense import RealSenseCamera, rgbd_from_realsense
from drivers.dataset import DatasetCamera, read_intrinsics
from drivers.documents import read_fields
from drivers.frames import Camera, RGBDFrame

__all__ = [
    "CAMERA_OPENERS", "CameraBase", "CameraError", "CameraTimeout", "DatasetReplayCamera",
    "EndOfRecording", "MissingSDKError", "OpenNICamera", "OrbbecCamera", "RealSenseCamera",
    "SoftwareRegistration", "camera_names", "color_to_rgb", "depth_to_metres",
    "intrinsics_from_fov", "open_camera", "read_registration_file", "rgbd_from_openni",
    "rgbd_from_orbbec", "rgbd_from_realsense", "unmirror", "units_per_metre",
]


class DatasetReplayCamera(DatasetCamera):
    """A dataset folder (project layout or TUM RGB-D) replayed as a camera: its frames in
    order, then :class:`EndOfRecording`.

    Parameters
    ----------
    root : path
        The dataset folder.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        super().__init__(root)
        self.device = f"dataset {self.root}"
        self._frames_read = 0

    @property
    def depth_scale(self) -> float:
        """Depth units per metre of the dataset's depth images."""
        return self.info.depth_scale

    def read(self) -> RGBDFrame:
        if self._frames_read >= len(self):
            raise EndOfRecording(f"{self.device}: the dataset ended after {len(self)} frames")
        frame = super().read()
        self._frames_read += 1
        return frame

    def __enter__(self):
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def read_registration_file(path: str | os.PathLike) -> dict:
    """Calibration for software registration of an OpenNI2 camera, from a JSON file.

    The file may hold any of ``"color"`` and ``"depth"`` (intrinsics objects with
    ``fx, fy, cx, cy, width, height``, px) and ``"T_color_depth"`` (4x4 nested list,
    metres, mapping depth-camera points into the colour camera frame).

    Returns
    -------
    dict
        Keyword arguments of :class:`OpenNICamera`: ``color_intrinsics``,
        ``depth_intrinsics``, ``T_color_depth`` (those present).
    """
    path = Path(path)
    fields = read_fields(path, CameraError, "a calibration file",
                         missing="no such calibration file",
                         unreadable="not a JSON calibration file ({reason})")
    fields.only(("color", "depth", "T_color_depth"))
    options: dict = {f"{key}_intrinsics": read_intrinsics(fields, f"{key}.")
                     for key in ("color", "depth") if fields.has(key)}
    if fields.has("T_color_depth"):
        options["T_color_depth"] = fields.matrix("T_color_depth", 4, 4)
    return options


def _open_realsense(device=None, playback=None, **options) -> RealSenseCamera:
    return RealSenseCamera(serial=device, playback=playback, **options)


def _open_astra(device=None, playback=None, calibration=None, **options) -> OpenNICamera:
    if device is not None and playback is not None:
        raise CameraError("astra: give a device or a playback file, not both")
    if calibration is not None:
        options = {**read_registration_file(calibration), **options}
    return OpenNICamera(uri=playback if playback is not None else device, **options)


def _open_orbbec(device=None, playback=None, **options) -> OrbbecCamera:
    return OrbbecCamera(serial=device, playback=playback, **options)


def _open_dataset(path=None) -> DatasetReplayCamera:
    if path is None:
        raise CameraError("the dataset camera needs a folder: dataset:PATH")
    return DatasetReplayCamera(path)


# name -> (opener, options it takes). The simulator registers itself here too.
CAMERA_OPENERS: dict[str, tuple[Callable[..., Camera], tuple[str, ...]]] = {
    "realsense": (_open_realsense, ("device", "playback", "width", "height", "fps",
                                    "timeout_s")),
    "astra": (_open_astra, ("device", "playback", "width", "height", "fps", "timeout_s",
                            "openni_lib", "registration", "calibration", "color_intrinsics",
                            "depth_intrinsics", "T_color_depth")),
    "orbbec": (_open_orbbec, ("device", "playback", "width", "height", "fps", "timeout_s",
                              "align")),
    "dataset": (_open_dataset, ("path",)),
}


def camera_names() -> list[str]:
    """The names :func:`open_camera` knows."""
    return sorted(CAMERA_OPENERS)


def open_camera(name: str, **options) -> Camera:
    """Open a camera by name.

    Parameters
    ----------
    name : str
        ``realsense``, ``astra``, ``orbbec``, or ``dataset:PATH`` (see the module's
        table); anything registered in :data:`CAMERA_OPENERS`.
    **options
        Options of that camera; those that are ``None`` are left out, so a command line
        can pass all of its options to whichever camera it opens:

        - ``device``: serial number (realsense, orbbec) or OpenNI2 URI (astra).
        - ``playback``: a recording to play back (``.bag``/``.db3``; ``.oni`` for astra).
        - ``width``, ``height``, ``fps``: stream mode; ``timeout_s``: read timeout (s).
        - ``openni_lib`` (astra): Orbbec's OpenNI2 redist folder.
        - ``registration`` (astra): ``auto``, ``device`` or ``software``.
        - ``calibration`` (astra): JSON file for software registration
          (:func:`read_registration_file`).
        - ``align`` (orbbec): ``software`` or ``hardware``.
        - ``path`` (dataset): the folder, also given as ``dataset:PATH``.

    Raises
    ------
    CameraError
        For an unknown name or option, or when the camera does not open;
        :class:`MissingSDKError` when its SDK is not installed.
    """
    base, _, suffix = name.partition(":")
    if base not in CAMERA_OPENERS:
        raise CameraError(f"unknown camera {name!r} (known: {', '.join(camera_names())})")
    if suffix:
        if "path" not in CAMERA_OPENERS[base][1]:
            raise CameraError(f"camera {base!r} takes no ':PATH' suffix")
        options = {**options, "path": suffix}
    opener, accepted = CAMERA_OPENERS[base]
    given = {key: value for key, value in options.items() if value is not None}
    unknown = sorted(set(given) - set(accepted))
    if unknown:
        raise CameraError(f"camera {base!r} takes no option {', '.join(unknown)} (it takes: "
                          f"{', '.join(accepted)})")
    return opener(**given)
