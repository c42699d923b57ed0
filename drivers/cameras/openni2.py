"""Orbbec Astra S (and other OpenNI2 cameras) through the ``openni`` bindings (the
``openni`` extra).

No package registry ships Orbbec's OpenNI2 build, so the user names the folder of
Orbbec's OpenNI2 redist: the one holding ``libOpenNI2.so`` beside an
``OpenNI2/Drivers/`` folder with Orbbec's driver (``liborbbec.so``). OpenNI2 is loaded
once per process, from that folder.

Depth is registered to colour by the device (``IMAGE_REGISTRATION_DEPTH_TO_COLOR``)
where it can; where it cannot (a driver without registration, or
``registration="software"``) :func:`~drivers.registration.register_depth_to_color`
re-projects it, with the two streams' intrinsics and the depth-to-colour extrinsics.

Stopping a stream is not safe in every OpenNI2 driver: OpenNI2's own Dummy driver
(``libDummyDevice``) only flags its frame thread to stop, never joins it, lets a thread
that has not yet run overwrite the flag when it starts, and frees the stream the thread
still uses on destroy. So a camera starts its streams only once nothing can refuse it,
and :meth:`OpenNICamera.close` lets each started thread run, stops every stream, waits
for the threads to leave, and only then destroys the streams; cameras still open at exit
are closed so before the ``openni`` package's own exit hook shuts OpenNI2 down.
"""

from __future__ import annotations

import atexit
import math
import os
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.cameras.base import (
    DEFAULT_TIMEOUT_S,
    CameraBase,
    CameraError,
    CameraTimeout,
    EndOfRecording,
    color_to_rgb,
    depth_to_metres,
    import_sdk,
    intrinsics_from_fov,
    one_line,
)
from drivers.errors import FrameError
from drivers.frames import Intrinsics, RGBDFrame
from drivers.registration import register_depth_to_color

OPENNI_LIBRARY = "libOpenNI2.so"
MAX_SAMPLE_SPACING_PX = 0.7     # of depth samples in the colour image, software registration
REGISTRATION_MODES = ("auto", "device", "software")
# A driver that does not join its frame threads on stop (OpenNI2's Dummy driver sleeps
# one 33 ms frame period between checks) needs them gone before its streams are freed.
STOP_GRACE_S = 0.25
# How long close() waits for a started stream's first frame: proof that its driver
# thread runs, so that the stop reaches it (see the module docstring).
FIRST_FRAME_WAIT_S = 1.0

_open_cameras: weakref.WeakSet = weakref.WeakSet()
_exit_hook_registered = False


def _close_open_cameras() -> None:
    """Close the cameras a program left open, before OpenNI2 shuts down at exit."""
    for camera in list(_open_cameras):
        camera.close()


def _register_exit_hook() -> None:
    """Close open cameras at exit, ahead of ``openni``'s own ``unload`` (atexit runs the
    hooks last registered first, and ``openni`` registers its hook on import)."""
    global _exit_hook_registered
    if not _exit_hook_registered:
        atexit.register(_close_open_cameras)
        _exit_hook_registered = True


def import_openni():
    """The ``openni.openni2`` module, or :class:`MissingSDKError` naming the extra."""
    return import_sdk("openni.openni2", extra="openni", package="openni")


def resolve_openni_lib(openni_lib: str | os.PathLike | None) -> Path:
    """The folder to load OpenNI2 from.

    Parameters
    ----------
    openni_lib : path, optional
        Orbbec's OpenNI2 redist folder, or its ``libOpenNI2.so``; when omitted, the
        ``OPENNI2_REDIST64`` or ``OPENNI2_REDIST`` environment variable.

    Raises
    ------
    CameraError
        When nothing is given, or the folder does not hold ``libOpenNI2.so``.
    """
    if openni_lib is None:
        openni_lib = os.environ.get("OPENNI2_REDIST64") or os.environ.get("OPENNI2_REDIST")
        if not openni_lib:
            raise CameraError("the OpenNI2 camera needs the folder of Orbbec's OpenNI2 redist "
                              f"(the one holding {OPENNI_LIBRARY}): pass openni_lib, or set "
                              "OPENNI2_REDIST64")
    path = Path(openni_lib).expanduser()
    if path.is_file():
        if path.name != OPENNI_LIBRARY:
            raise CameraError(f"{path}: the OpenNI2 library must be named {OPENNI_LIBRARY}; "
                              "pass the redist folder holding it")
        path = path.parent
    if not path.is_dir():
        raise CameraError(f"{path}: no such OpenNI2 redist folder")
    if not (path / OPENNI_LIBRARY).is_file():
        raise CameraError(f"{path}: holds no {OPENNI_LIBRARY} (pass the Redist folder of "
                          "Orbbec's OpenNI2 SDK)")
    return path.resolve()


def _load_openni(openni2, lib_dir: Path) -> None:
    """Initialise OpenNI2 from ``lib_dir`` unless this process already has."""
    loaded = openni2.loaded_dll_directory
    if loaded:
        if Path(loaded).resolve() != lib_dir:
            raise CameraError(f"OpenNI2 is already loaded from {loaded} in this process; it "
                              f"cannot load {lib_dir} as well")
        if openni2.is_initialized():
            return
    try:
        openni2.initialize(str(lib_dir))
    except Exception as exc:        # InitializationError, OpenNIError, OSError from ctypes
        raise CameraError(f"{lib_dir}: OpenNI2 does not load ({one_line(exc)})") from None


def _same_mode(a, b) -> bool:
    return (a.resolutionX, a.resolutionY, a.fps, a.pixelFormat.value) == \
        (b.resolutionX, b.resolutionY, b.fps, b.pixelFormat.value)


def openni_reason(exc: BaseException) -> str:
    """The message of an ``OpenNIError`` (its ``(status, b"message", logfile)`` arguments)
    as plain text."""
    args = getattr(exc, "args", ())
    if len(args) >= 2 and isinstance(args[1], bytes):
        return args[1].decode(errors="replace")
    return one_line(exc)


@dataclass(frozen=True)
class SoftwareRegistration:
    """What re-projecting depth into the colour camera needs.

    Parameters
    ----------
    depth_intrinsics : Intrinsics
        Of the depth (IR) camera, at the depth stream's resolution.
    T_color_depth : ndarray, shape (4, 4)
        Maps depth-camera points into the colour-camera frame (m).
    """

    depth_intrinsics: Intrinsics
    T_color_depth: np.ndarray

    def upsampling(self, color_intrinsics: Intrinsics) -> int:
        """How many times to replicate each depth pixel along each axis so that the
        samples land at most ``MAX_SAMPLE_SPACING_PX`` colour pixels apart."""
        k = self.depth_intrinsics
        magnification = max(color_intrinsics.fx / k.fx, color_intrinsics.fy / k.fy)
        return max(1, math.ceil(magnification / MAX_SAMPLE_SPACING_PX))

    def apply(self, depth: np.ndarray, color_intrinsics: Intrinsics) -> np.ndarray:
        """Register depth to colour.

        :func:`~drivers.registration.register_depth_to_color` moves each depth pixel's
        centre into the colour image; where the colour grid is as fine as the depth grid
        or finer, centres alone leave a lattice of empty colour pixels, so each depth
        pixel is first split into ``n x n`` equal samples (nearest neighbour: it fills
        its footprint, as the SDKs' aligners do, and never blends across an edge).

        Parameters
        ----------
        depth : ndarray, shape (Hd, Wd), float32
            Depth in the depth camera's grid (m), 0 = no reading.
        color_intrinsics : Intrinsics
            Of the colour camera.

        Returns
        -------
        ndarray, shape (Hc, Wc), float32
            Depth along the colour camera's axis (m), 0 = no reading.
        """
        n = self.upsampling(color_intrinsics)
        k = self.depth_intrinsics
        if n > 1:
            depth = np.repeat(np.repeat(np.asarray(depth), n, axis=0), n, axis=1)
            # Sample j of pixel u sits at u - 1/2 + (j + 1/2) / n in the original grid.
            k = Intrinsics(k.fx * n, k.fy * n, (k.cx + 0.5) * n - 0.5, (k.cy + 0.5) * n - 0.5,
                           k.width * n, k.height * n)
        return register_depth_to_color(depth, k, color_intrinsics, self.T_color_depth)


def rgbd_from_openni(depth: np.ndarray, color: np.ndarray, color_intrinsics: Intrinsics,
                     registration: SoftwareRegistration | None, timestamp_s: float,
                     frame_id: str) -> RGBDFrame:
    """An :class:`RGBDFrame` from one OpenNI2 depth and colour image.

    Parameters
    ----------
    depth : ndarray, shape (Hd, Wd), float32
        Depth (m), 0 = no reading: already in the colour grid when the device registered
        it (``registration is None``), else in the depth camera's grid.
    color : ndarray, shape (Hc, Wc, 3), uint8
        RGB.
    color_intrinsics : Intrinsics
        Of the colour camera.
    registration : SoftwareRegistration or None
        How to register the depth in software; ``None`` when the device did.
    timestamp_s : float
    frame_id : str

    Returns
    -------
    RGBDFrame
        Depth registered to colour.
    """
    if registration is not None:
        depth = registration.apply(depth, color_intrinsics)
    elif depth.shape != color.shape[:2]:
        raise FrameError(f"frame {frame_id}: registered depth is {depth.shape[1]}x"
                         f"{depth.shape[0]} but colour is {color.shape[1]}x{color.shape[0]}")
    return RGBDFrame(color, depth, color_intrinsics, float(timestamp_s), frame_id)


class OpenNICamera(CameraBase):
    """An Orbbec Astra S (or any OpenNI2 camera with a colour sensor) as a
    :class:`~drivers.frames.Camera`.

    Parameters
    ----------
    openni_lib : path, optional
        Orbbec's OpenNI2 redist folder (see :func:`resolve_openni_lib`).
    uri : str, optional
        Device URI (from ``openni2.Device.enumerate_uris()``) or an ``.oni`` recording;
        the first camera found when omitted.
    width, height, fps : int
        Mode of both streams (640x480 at 30 fps suits the Astra S; the device can only
        register when both streams have the same size). Ignored for recordings.
    registration : {"auto", "device", "software"}
        ``auto`` lets the device register depth to colour and falls back to software
        when it cannot; ``device`` insists on the device; ``software`` always re-projects.
    color_intrinsics : Intrinsics, optional
        Calibrated colour intrinsics; default: from the colour stream's fields of view.
    depth_intrinsics : Intrinsics, optional
        Calibrated depth intrinsics for software registration; default: from the depth
        stream's fields of view.
    T_color_depth : ndarray, shape (4, 4), optional
        Depth-to-colour extrinsics for software registration (m). The default, identity,
        ignores the few centimetres between the IR and colour lenses: pass a calibrated
        transform when the device cannot register.
    timeout_s : float
        How long :meth:`read` waits for each stream's frame (s).

    Raises
    ------
    MissingSDKError
        When the ``openni`` package is not installed.
    CameraError
        When OpenNI2 does not load, no camera is found, a stream or mode is missing, or
        ``registration="device"`` and the device cannot register.
    """

    def __init__(self, openni_lib: str | os.PathLike | None = None, uri: str | None = None,
                 *, width: int = 640, height: int = 480, fps: int = 30,
                 registration: str = "auto", color_intrinsics: Intrinsics | None = None,
                 depth_intrinsics: Intrinsics | None = None,
                 T_color_depth: np.ndarray | None = None,
                 timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
        if registration not in REGISTRATION_MODES:
            raise CameraError(f"registration must be one of {', '.join(REGISTRATION_MODES)}, "
                              f"got {registration!r}")
        openni2 = import_openni()
        self._openni2 = openni2
        self._error = openni2.OpenNIError
        self.timeout_s = float(timeout_s)
        self._streams: list = []
        self._started: set[int] = set()         # ids of the streams started ...
        self._delivered: set[int] = set()       # ... and of those that delivered a frame
        self._is_recording = False
        self._device = None
        _register_exit_hook()
        lib_dir = resolve_openni_lib(openni_lib)
        _load_openni(openni2, lib_dir)
        self.device = f"OpenNI2 device {uri}" if uri else "OpenNI2 camera"
        if uri and str(uri).lower().endswith(".oni") and not Path(uri).is_file():
            raise CameraError(f"{uri}: no such OpenNI2 recording")
        try:
            self._device = openni2.Device(os.fsencode(uri) if uri else None)
        except self._error as exc:
            if uri:
                raise CameraError(f"{self.device}: does not open ({openni_reason(exc)})") from None
            raise CameraError(f"no OpenNI2 camera found (is the Astra plugged in, and is "
                              f"{lib_dir} Orbbec's redist with its OpenNI2/Drivers?)") from None
        try:
            self._open_streams(width, height, fps, registration, color_intrinsics,
                               depth_intrinsics, T_color_depth)
        except self._error as exc:
            self.close()
            raise CameraError(f"{self.device}: {openni_reason(exc)}") from None
        except BaseException:
            self.close()
            raise
        _open_cameras.add(self)

    def _open_streams(self, width, height, fps, registration, color_intrinsics,
                      depth_intrinsics, T_color_depth) -> None:
        openni2, device = self._openni2, self._device
        info = device.get_device_info()
        names = " ".join(part.decode(errors="replace") for part in (info.vendor, info.name)
                         if part)
        self.device = f"{names or 'OpenNI2 device'} ({info.uri.decode(errors='replace')})"
        self._is_recording = device.is_file()
        if self._is_recording:
            device.playback.repeat = False
            device.playback.speed = -1.0            # as fast as the reader reads
        depth_stream = device.create_depth_stream()
        color_stream = device.create_color_stream()
        if depth_stream is None or color_stream is None:
            missing = "depth" if depth_stream is None else "colour"
            raise CameraError(f"{self.device}: has no {missing} stream (an Astra Pro's colour "
                              "camera is a UVC webcam, not an OpenNI2 stream)")
        self._depth_stream, self._color_stream = depth_stream, color_stream
        self._streams = [depth_stream, color_stream]
        self._depth_units = {openni2.PIXEL_FORMAT_DEPTH_1_MM.value: 1000.0,
                             openni2.PIXEL_FORMAT_DEPTH_100_UM.value: 10000.0}
        self._color_layouts = {openni2.PIXEL_FORMAT_RGB888.value: "rgb",
                               openni2.PIXEL_FORMAT_YUYV.value: "yuyv",
                               openni2.PIXEL_FORMAT_YUV422.value: "uyvy",
                               openni2.PIXEL_FORMAT_GRAY8.value: "gray",
                               openni2.PIXEL_FORMAT_JPEG.value: "mjpeg"}
        if not self._is_recording:
            self._choose_mode(depth_stream, openni2.SENSOR_DEPTH, width, height, fps,
                              self._depth_units)
            self._choose_mode(color_stream, openni2.SENSOR_COLOR, width, height, fps,
                              self._color_layouts)
        depth_mode, color_mode = depth_stream.get_video_mode(), color_stream.get_video_mode()
        if depth_mode.pixelFormat.value not in self._depth_units:
            raise CameraError(f"{self.device}: depth pixel format {depth_mode.pixelFormat} "
                              "is not in millimetres or 100 um")
        if color_mode.pixelFormat.value not in self._color_layouts:
            raise CameraError(f"{self.device}: colour pixel format {color_mode.pixelFormat} "
                              "is not supported")
        self.depth_scale = self._depth_units[depth_mode.pixelFormat.value]
        # Some drivers leave the frames' own video mode unset: the stream's mode rules.
        self._color_layout = self._color_layouts[color_mode.pixelFormat.value]
        self._mirrored = {id(s): self._unmirror_stream(s) for s in self._streams}

        by_device = self._set_registration(registration)
        self.registration_mode = "device" if by_device else "software"

        color_size = (color_mode.resolutionX, color_mode.resolutionY)
        self.intrinsics = self._stream_intrinsics(color_stream, color_size, color_intrinsics,
                                                  "colour", "color_intrinsics")
        self._registration = None
        if not by_device:
            depth_size = (depth_mode.resolutionX, depth_mode.resolutionY)
            k_depth = self._stream_intrinsics(depth_stream, depth_size, depth_intrinsics,
                                              "depth", "depth_intrinsics")
            T = np.eye(4) if T_color_depth is None else np.asarray(T_color_depth, dtype=float)
            self._registration = SoftwareRegistration(k_depth, T)
        elif (depth_mode.resolutionX, depth_mode.resolutionY) != color_size:
            raise CameraError(f"{self.device}: registered depth is {depth_mode.resolutionX}x"
                              f"{depth_mode.resolutionY} but colour is {color_size[0]}x"
                              f"{color_size[1]}; use registration='software'")

        # Start only now that nothing can refuse the camera: a stream stopped right after
        # it started is the case a driver that does not join its threads handles worst.
        try:
            device.set_depth_color_sync_enabled(True)
        except self._error:
            pass                                    # not every driver pairs frames
        for stream in self._streams:
            stream.start()
            self._started.add(id(stream))

    def _choose_mode(self, stream, sensor, width, height, fps, formats) -> None:
        info = self._device.get_sensor_info(sensor)
        modes = [m for m in (info.videoModes if info else [])
                 if (m.resolutionX, m.resolutionY, m.fps) == (width, height, fps)
                 and m.pixelFormat.value in formats]
        if not modes:
            offered = sorted({f"{m.resolutionX}x{m.resolutionY}@{m.fps}"
                              for m in (info.videoModes if info else [])})
            kind = "depth" if formats is self._depth_units else "colour"
            raise CameraError(f"{self.device}: no {kind} mode {width}x{height}@{fps} in a "
                              f"supported format (offered: {', '.join(offered) or 'none'})")
        current = stream.get_video_mode()
        if any(_same_mode(current, m) for m in modes):
            return                                  # some drivers refuse any mode write
        preferred = list(formats)
        modes.sort(key=lambda m: preferred.index(m.pixelFormat.value))
        stream.set_video_mode(modes[0])

    def _unmirror_stream(self, stream) -> bool:
        """Switch the stream's mirroring off; True when it stays on (flip in software)."""
        property_id = self._openni2.c_api.ONI_STREAM_PROPERTY_MIRRORING
        if not stream.is_property_supported(property_id):
            return False
        try:
            stream.set_mirroring_enabled(False)
        except self._error:
            pass
        return stream.get_mirroring_enabled()

    def _set_registration(self, registration: str) -> bool:
        """Ask the device to register depth to colour; True when it does."""
        openni2, device = self._openni2, self._device
        mode = openni2.IMAGE_REGISTRATION_DEPTH_TO_COLOR
        if registration != "software" and device.is_image_registration_mode_supported(mode):
            try:
                device.set_image_registration_mode(mode)
                return True
            except self._error as exc:
                if registration == "device":
                    raise CameraError(f"{self.device}: refuses depth-to-colour registration "
                                      f"({openni_reason(exc)})") from None
        elif registration == "device":
            raise CameraError(f"{self.device}: cannot register depth to colour; use "
                              "registration='software' with calibrated extrinsics")
        try:
            device.set_image_registration_mode(openni2.IMAGE_REGISTRATION_OFF)
        except self._error:
            pass
        return False

    def _stream_intrinsics(self, stream, size, given: Intrinsics | None, kind: str,
                           option: str) -> Intrinsics:
        width, height = size
        if given is not None:
            if (given.width, given.height) != (width, height):
                raise CameraError(f"{self.device}: {option} are for {given.width}x"
                                  f"{given.height}, the {kind} stream is {width}x{height}")
            return given
        try:
            hfov, vfov = stream.get_horizontal_fov(), stream.get_vertical_fov()
        except self._error:
            raise CameraError(f"{self.device}: the {kind} stream reports no field of view; "
                              f"pass {option}") from None
        return intrinsics_from_fov(width, height, hfov, vfov)

    def _read_image(self, stream, kind: str):
        """Wait for the stream's next frame and convert it (a copy), with its time (s)."""
        if self._openni2.wait_for_any_stream([stream], self.timeout_s) is None:
            if self._is_recording:
                raise EndOfRecording(f"{self.device}: the recording ended after "
                                     f"{getattr(self, '_frames_read', 0)} frames")
            raise CameraTimeout(f"{self.device}: no {kind} frame within {self.timeout_s:g} s "
                                "(unplugged or stalled?)")
        self._delivered.add(id(stream))
        frame = stream.read_frame()
        try:
            if frame.sensorType.value != stream.sensor_type.value:
                raise CameraError(f"{self.device}: its {kind} stream delivered a "
                                  f"{frame.sensorType} frame")
            mirrored = self._mirrored[id(stream)]
            if stream is self._depth_stream:
                image = depth_to_metres(frame.get_buffer_as_uint8(), frame.width, frame.height,
                                        self.depth_scale, stride=frame.stride,
                                        mirrored=mirrored)
            else:
                image = color_to_rgb(frame.get_buffer_as_uint8(), frame.width, frame.height,
                                     self._color_layout, stride=frame.stride,
                                     mirrored=mirrored)
            return image, frame.timestamp / 1e6
        finally:
            frame.close()

    def read(self) -> RGBDFrame:
        """The next depth and colour frame, depth registered to colour.

        Raises
        ------
        CameraTimeout
            When a stream delivers nothing within ``timeout_s``.
        EndOfRecording
            When an ``.oni`` recording has played to its end.
        CameraError
            On any other OpenNI2 failure (an unplugged camera), naming the device.
        """
        if self._device is None:
            raise CameraError(f"{self.device}: the camera is closed")
        try:
            depth, timestamp = self._read_image(self._depth_stream, "depth")
            color, _ = self._read_image(self._color_stream, "colour")
        except self._error as exc:
            raise CameraError(f"{self.device}: {openni_reason(exc)}") from None
        return rgbd_from_openni(depth, color, self.intrinsics, self._registration, timestamp,
                                self._next_frame_id())

    def __del__(self) -> None:
        # A camera dropped unclosed closes in order, before its streams' own finalisers
        # would destroy them with their driver threads still running.
        if getattr(self, "_device", None) is not None:
            self.close()

    def close(self) -> None:
        """Stop the streams, destroy them and close the device (OpenNI2 itself stays
        loaded for the process); safe to call twice.

        Each started stream is first seen to deliver a frame (its driver thread runs),
        then all are stopped, and their threads get ``STOP_GRACE_S`` to leave before the
        streams are destroyed (see the module docstring). The order is what keeps a
        driver that does not join its threads from freeing a stream a thread still uses.
        """
        _open_cameras.discard(self)
        streams, self._streams = self._streams, []
        device, self._device = self._device, None
        if not self._openni2.is_initialized():
            return                  # OpenNI2 was shut down: its handles are gone with it
        started = [s for s in streams if id(s) in self._started]
        self._started = set()
        if not self._is_recording:
            self._await_first_frames(started)
        if device is not None and streams:
            # OpenNI2 keeps a synced pair's state past close, spoiling a reopen.
            self._quietly(device.set_depth_color_sync_enabled, False)
        self._stop(started)
        for stream in streams:
            self._quietly(stream.close)
        if device is not None:
            self._quietly(device.close)

    def _await_first_frames(self, started: list) -> None:
        """Wait (at most ``FIRST_FRAME_WAIT_S`` each) for a first frame of each started
        stream that has not delivered one: then its driver thread runs and sees the stop."""
        for stream in started:
            if id(stream) not in self._delivered:
                self._quietly(self._openni2.wait_for_any_stream, [stream], FIRST_FRAME_WAIT_S)

    def _stop(self, started: list) -> None:
        """Stop the started streams, then give their driver threads ``STOP_GRACE_S`` to
        leave before anything is destroyed."""
        for stream in started:
            self._quietly(stream.stop)
        if started:
            time.sleep(STOP_GRACE_S)

    def _quietly(self, call, *args) -> None:
        """``call(*args)``, ignoring OpenNI2's errors: closing goes on whatever one step
        reports, since every later step frees something of its own."""
        try:
            call(*args)
        except self._error:
            pass
