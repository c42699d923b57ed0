"""Newer Orbbec cameras (Femto, Gemini, Astra 2, ...) through Orbbec SDK v2's Python
package, ``pyorbbecsdk2`` on PyPI, imported as ``pyorbbecsdk`` (the ``orbbec`` extra).

Depth is aligned to colour by the camera (``align="hardware"``, hardware D2C) or by the
SDK's ``AlignFilter`` (``align="software"``, the default, which every model offers).
Intrinsics come from the colour stream's profile; the depth scale from the depth
frames (millimetres per unit). Recordings of the SDK's recorder play back through
``playback=FILE``.

The PyPI wheel (2.1.2) pins ``numpy<2`` and ``open3d==0.18`` for Python < 3.12 and pulls in
``opencv-python``, ``pygame`` and ``av`` for its examples; the module itself needs only
numpy, so ``pip install --no-deps pyorbbecsdk2`` keeps an environment's versions.
"""

from __future__ import annotations

import os
from pathlib import Path

from drivers.cameras.base import (
    DEFAULT_TIMEOUT_S,
    CameraBase,
    CameraError,
    CameraTimeout,
    EndOfRecording,
    color_to_rgb,
    depth_to_metres,
    import_sdk,
    one_line,
    units_per_metre,
)
from drivers.frames import Intrinsics, RGBDFrame

ALIGN_MODES = ("software", "hardware")

# OBFormat names and the layout color_to_rgb knows them by.
ORBBEC_COLOR_FORMATS = {"RGB": "rgb", "BGR": "bgr", "RGBA": "rgba", "BGRA": "bgra",
                        "YUYV": "yuyv", "YUY2": "yuyv", "UYVY": "uyvy", "MJPG": "mjpeg",
                        "NV12": "nv12", "NV21": "nv21", "I420": "i420", "GRAY": "gray",
                        "Y8": "gray"}
ORBBEC_DEPTH_FORMATS = ("Y16", "Z16")


def import_orbbec():
    """The ``pyorbbecsdk`` module with its logging off and its import banner kept off
    standard output, or :class:`MissingSDKError` naming the extra."""
    ob = import_sdk("pyorbbecsdk", extra="orbbec", package="pyorbbecsdk2", quiet_stdout=True)
    # By default the SDK writes a Log/ folder into the working directory.
    ob.Context.set_logger_level(ob.OBLogLevel.NONE)
    return ob


def _format_name(frame_or_profile) -> str:
    return str(frame_or_profile.get_format()).rsplit(".", 1)[-1]


def rgbd_from_orbbec(frames, align_filter, intrinsics: Intrinsics, timestamp_s: float,
                     frame_id: str) -> tuple[RGBDFrame, float]:
    """An :class:`RGBDFrame` from a pyorbbecsdk frame set.

    Parameters
    ----------
    frames : pyorbbecsdk.FrameSet
        One depth and one colour frame.
    align_filter : pyorbbecsdk.AlignFilter or None
        The software aligner to colour; ``None`` when the camera aligned (hardware D2C).
    intrinsics : Intrinsics
        Of the colour stream (which the depth is aligned to).
    timestamp_s : float
        Capture time (s).
    frame_id : str

    Returns
    -------
    frame : RGBDFrame
    depth_units_per_metre : float
        Of this frame's raw depth (``1000 / depth_scale``, the SDK's scale being
        millimetres per unit).
    """
    if align_filter is not None:
        aligned = align_filter.process(frames)
        if aligned is None:
            raise CameraError(f"frame {frame_id}: the SDK's AlignFilter returned nothing")
        frames = aligned.as_frame_set()
    depth, color = frames.get_depth_frame(), frames.get_color_frame()
    if depth is None or color is None:
        raise CameraError(f"frame {frame_id}: the frame set lacks its depth or colour frame")
    depth_format, color_format = _format_name(depth), _format_name(color)
    if depth_format not in ORBBEC_DEPTH_FORMATS:
        raise CameraError(f"frame {frame_id}: depth format {depth_format} is not raw 16-bit "
                          "(choose a Y16 depth profile)")
    if color_format not in ORBBEC_COLOR_FORMATS:
        raise CameraError(f"frame {frame_id}: colour format {color_format} is not supported")
    depth_units = units_per_metre(depth.get_depth_scale() / 1000.0)
    depth_m = depth_to_metres(depth.get_data(), depth.get_width(), depth.get_height(),
                              depth_units)
    rgb = color_to_rgb(color.get_data(), color.get_width(), color.get_height(),
                       ORBBEC_COLOR_FORMATS[color_format])
    return RGBDFrame(rgb, depth_m, intrinsics, float(timestamp_s), frame_id), depth_units


def intrinsics_from_orbbec(profile) -> Intrinsics:
    """Pinhole intrinsics of a pyorbbecsdk video stream profile (px)."""
    k = profile.as_video_stream_profile().get_intrinsic()
    return Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height)


class OrbbecCamera(CameraBase):
    """A camera of Orbbec SDK v2 (or a recording of one) as a :class:`~drivers.frames.Camera`.

    Parameters
    ----------
    serial : str, optional
        Serial number of the camera; the first one found when omitted.
    playback : path, optional
        A recording of the SDK's recorder (``.bag``) to play back instead.
    width, height, fps : int
        Colour mode; 0 lets the SDK choose. The depth stream takes its default mode (or,
        in hardware alignment, the first mode the camera can align to that colour mode).
    align : {"software", "hardware"}
        Who aligns depth to colour: the SDK's AlignFilter, or the camera (hardware D2C,
        not offered by every model).
    timeout_s : float
        How long :meth:`read` waits for a frame set (s).

    Raises
    ------
    MissingSDKError
        When pyorbbecsdk2 is not installed.
    CameraError
        When no camera (or not the one named) is found, the recording is missing, or a
        colour / depth mode or hardware alignment is not available.
    """

    def __init__(self, serial: str | None = None, playback: str | os.PathLike | None = None,
                 width: int = 0, height: int = 0, fps: int = 0, align: str = "software",
                 timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
        if align not in ALIGN_MODES:
            raise CameraError(f"align must be one of {', '.join(ALIGN_MODES)}, got {align!r}")
        ob = import_orbbec()
        self._ob = ob
        self.timeout_s = float(timeout_s)
        self._started = False
        self._playback = None
        self._pipeline = None
        if playback is not None:
            path = Path(playback)
            self.device = f"Orbbec recording {path}"
            if not path.is_file():
                raise CameraError(f"{path}: no such Orbbec recording")
        else:
            self.device = f"Orbbec {serial}" if serial else "Orbbec camera"
        try:
            if playback is not None:
                self._playback = ob.PlaybackDevice(str(playback))
                self._pipeline = ob.Pipeline(self._playback)
            else:
                devices = ob.Context().query_devices()
                if devices.get_count() == 0:
                    raise CameraError(f"no Orbbec camera with serial {serial} is connected"
                                      if serial else "no Orbbec camera is connected")
                self._pipeline = ob.Pipeline(
                    devices.get_device_by_serial_number(str(serial)) if serial
                    else devices.get_device_by_index(0))
        except (RuntimeError, ob.OBError) as exc:
            reason = one_line(exc)
            if playback is not None:
                raise CameraError(f"{playback}: not a readable Orbbec recording ({reason})") \
                    from None
            if serial:
                raise CameraError(f"no Orbbec camera with serial {serial} is connected "
                                  f"({reason})") from None
            raise CameraError(f"no Orbbec camera is connected ({reason})") from None
        try:
            self._configure(width, height, fps, align)
        except (RuntimeError, ob.OBError) as exc:
            self.close()
            raise CameraError(f"{self.device}: {one_line(exc)}") from None
        except BaseException:
            self.close()
            raise

    def _configure(self, width: int, height: int, fps: int, align: str) -> None:
        ob = self._ob
        pipeline = self._pipeline
        try:
            info = pipeline.get_device().get_device_info()
            self.device = f"Orbbec {info.get_name()} {info.get_serial_number()}"
        except (RuntimeError, ob.OBError):
            pass
        colors = pipeline.get_stream_profile_list(ob.OBSensorType.COLOR_SENSOR)
        try:
            color_profile = colors.get_video_stream_profile(width, height, ob.OBFormat.RGB, fps)
        except (RuntimeError, ob.OBError):
            if width or height or fps:
                raise CameraError(f"{self.device}: no RGB colour mode {width}x{height}@{fps}") \
                    from None
            color_profile = colors.get_default_video_stream_profile()
        config = ob.Config()
        if align == "hardware":
            depths = pipeline.get_d2c_depth_profile_list(color_profile, ob.OBAlignMode.HW_MODE)
            if len(depths) == 0:
                raise CameraError(f"{self.device}: cannot align depth to this colour mode in "
                                  "hardware; use align='software'")
            depth_profile = depths[0]
            config.set_align_mode(ob.OBAlignMode.HW_MODE)
            self._align_filter = None
        else:
            depths = pipeline.get_stream_profile_list(ob.OBSensorType.DEPTH_SENSOR)
            try:
                depth_profile = depths.get_video_stream_profile(0, 0, ob.OBFormat.Y16, 0)
            except (RuntimeError, ob.OBError):
                depth_profile = depths.get_default_video_stream_profile()
            self._align_filter = ob.AlignFilter(align_to_stream=ob.OBStreamType.COLOR_STREAM)
        config.enable_stream(depth_profile)
        config.enable_stream(color_profile)
        config.set_frame_aggregate_output_mode(ob.OBFrameAggregateOutputMode.FULL_FRAME_REQUIRE)
        self.intrinsics = intrinsics_from_orbbec(color_profile)
        pipeline.start(config)
        self._started = True

    def read(self) -> RGBDFrame:
        """The next frame set, depth aligned to colour.

        Raises
        ------
        CameraTimeout
            When no frame set arrives within ``timeout_s`` (unplugged or stalled).
        EndOfRecording
            When a recording has played to its end.
        CameraError
            On any other SDK failure, naming the device.
        """
        ob = self._ob
        try:
            frames = self._pipeline.wait_for_frames(int(self.timeout_s * 1000))
            if frames is None:
                if self._playback is not None and self._playback.get_playback_status() == \
                        ob.OBPlaybackStatus.STOPPED:
                    raise EndOfRecording(f"{self.device}: the recording ended after "
                                         f"{getattr(self, '_frames_read', 0)} frames")
                raise CameraTimeout(f"{self.device}: no frame within {self.timeout_s:g} s "
                                    "(unplugged or stalled?)")
            color = frames.get_color_frame()
            timestamp = (color.get_timestamp_us() if color is not None else 0) / 1e6
            frame, self.depth_scale = rgbd_from_orbbec(frames, self._align_filter,
                                                       self.intrinsics, timestamp,
                                                       self._next_frame_id())
        except (RuntimeError, ob.OBError) as exc:
            raise CameraError(f"{self.device}: {one_line(exc)}") from None
        return frame

    def close(self) -> None:
        """Stop streaming and release the camera; safe to call twice."""
        if self._started:
            self._started = False
            try:
                self._pipeline.stop()
            except (RuntimeError, self._ob.OBError):
                pass
