"""Intel RealSense cameras through pyrealsense2 (the ``realsense`` extra).

Depth is aligned to the colour stream by the SDK (``rs.align``); intrinsics come
from the colour stream's profile and the depth scale from the depth sensor.
Recordings play back through the same class (``playback=FILE``: the ``.bag`` files
of librealsense 2.5x and the ``.db3`` files its recorder writes since 2.56).
"""

from __future__ import annotations

import os
import time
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

PLAYBACK_POLL_S = 0.1


def import_realsense():
    """The pyrealsense2 module, or :class:`MissingSDKError` naming the extra."""
    return import_sdk("pyrealsense2", extra="realsense", package="pyrealsense2")


# pyrealsense2 format names (``rs.format.X``) and the layout color_to_rgb knows them by.
REALSENSE_COLOR_FORMATS = {"rgb8": "rgb", "bgr8": "bgr", "rgba8": "rgba", "bgra8": "bgra",
                           "yuyv": "yuyv", "uyvy": "uyvy", "y8": "gray", "mjpeg": "mjpeg"}


class RealSenseCamera(CameraBase):
    """An Intel RealSense D400-class camera (or a recording of one) as a
    :class:`~drivers.frames.Camera`.

    Parameters
    ----------
    serial : str, optional
        Serial number of the camera to open; the first one found when omitted.
    playback : path, optional
        A recording (``.bag`` / ``.db3``) to play back instead of a live camera, every
        frame in order (not in real time), once.
    width, height, fps : int
        Stream mode of both streams for a live camera (ignored in playback).
    timeout_s : float
        How long :meth:`read` waits for a frame (s).

    Raises
    ------
    MissingSDKError
        When pyrealsense2 is not installed.
    CameraError
        When no camera (or not the one named) is connected, the recording is missing or
        unreadable, or it lacks a depth or colour stream.
    """

    def __init__(self, serial: str | None = None, playback: str | os.PathLike | None = None,
                 width: int = 640, height: int = 480, fps: int = 30,
                 timeout_s: float = DEFAULT_TIMEOUT_S) -> None:
        rs = import_realsense()
        self._rs = rs
        self.timeout_s = float(timeout_s)
        self._playback = None
        config = rs.config()
        if playback is not None:
            path = Path(playback)
            self.device = f"RealSense recording {path}"
            if not path.is_file():
                raise CameraError(f"{path}: no such RealSense recording")
            config.enable_device_from_file(str(path), repeat_playback=False)
        else:
            self.device = f"RealSense {serial}" if serial else "RealSense camera"
            _check_connected(rs, serial)        # pipeline.start would wait 15 s for one
            if serial:
                config.enable_device(str(serial))
            config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
            config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self._pipeline = rs.pipeline()
        try:
            if playback is not None:
                # Not in real time, so that a slow reader misses no frame: set before the
                # pipeline starts, which is when it chooses to wait for its reader.
                resolved = config.resolve(rs.pipeline_wrapper(self._pipeline))
                resolved.get_device().as_playback().set_real_time(False)
            profile = self._pipeline.start(config)
        except RuntimeError as exc:
            raise CameraError(self._start_failure(exc, serial, playback, width, height,
                                                  fps)) from None
        self._started = True
        try:
            device = profile.get_device()
            if playback is not None:
                self._playback = device.as_playback()
            elif device.supports(rs.camera_info.serial_number):
                self.device = f"RealSense {device.get_info(rs.camera_info.serial_number)}"
            streams = {s.stream_type(): s for s in profile.get_streams()}
            if rs.stream.depth not in streams or rs.stream.color not in streams:
                raise CameraError(f"{self.device}: needs a depth and a colour stream, has "
                                  f"{', '.join(str(s) for s in streams) or 'none'}")
            k = streams[rs.stream.color].as_video_stream_profile().get_intrinsics()
            self.intrinsics = Intrinsics(k.fx, k.fy, k.ppx, k.ppy, k.width, k.height)
            self.depth_scale = units_per_metre(device.first_depth_sensor().get_depth_scale())
        except BaseException:
            self.close()
            raise
        self._align = rs.align(rs.stream.color)

    def _start_failure(self, exc, serial, playback, width, height, fps) -> str:
        reason = one_line(exc)
        if playback is not None:
            return f"{playback}: not a readable RealSense recording ({reason})"
        if "no device connected" in reason.lower():
            return (f"no RealSense camera with serial {serial} is connected" if serial
                    else "no RealSense camera is connected")
        return (f"{self.device}: cannot stream depth and colour at {width}x{height} "
                f"{fps} fps ({reason})")

    def read(self) -> RGBDFrame:
        """The next frame pair, depth aligned to colour.

        Raises
        ------
        CameraTimeout
            When no frame arrives within ``timeout_s`` (camera unplugged or stalled).
        EndOfRecording
            When a recording has played to its end.
        CameraError
            On any other SDK failure, naming the device.
        """
        frames = self._wait_for_frames()
        try:
            aligned = self._align.process(frames)
            depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
        except RuntimeError as exc:
            raise CameraError(f"{self.device}: {one_line(exc)}") from None
        if not depth or not color:
            raise CameraError(f"{self.device}: a frame set lacks its depth or colour frame")
        return rgbd_from_realsense(depth, color, self.intrinsics, self.depth_scale,
                                   frames.get_timestamp() / 1000.0, self._next_frame_id())

    def _wait_for_frames(self):
        """The next frame set; a recording is polled in short slices so that its end
        shows within ``PLAYBACK_POLL_S`` rather than after the whole timeout."""
        rs = self._rs
        deadline = time.monotonic() + self.timeout_s
        while True:
            remaining = max(deadline - time.monotonic(), 0.001)
            if self._playback is not None:
                remaining = min(remaining, PLAYBACK_POLL_S)
            try:
                return self._pipeline.wait_for_frames(max(1, round(remaining * 1000)))
            except RuntimeError as exc:
                if "didn't arrive" not in str(exc):
                    raise CameraError(f"{self.device}: {one_line(exc)}") from None
            if self._playback is not None and \
                    self._playback.current_status() == rs.playback_status.stopped:
                raise EndOfRecording(f"{self.device}: the recording ended after "
                                     f"{getattr(self, '_frames_read', 0)} frames")
            if time.monotonic() >= deadline:
                raise CameraTimeout(f"{self.device}: no frame within {self.timeout_s:g} s "
                                    "(unplugged or stalled?)")

    def close(self) -> None:
        """Stop streaming and release the camera; safe to call twice."""
        if getattr(self, "_started", False):
            self._started = False
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass            # already stopped by an unplug


def _check_connected(rs, serial: str | None) -> None:
    """Fail at once when no camera (or not the one named) is connected."""
    serials = [device.get_info(rs.camera_info.serial_number)
               for device in rs.context().query_devices()
               if device.supports(rs.camera_info.serial_number)]
    if not serials:
        raise CameraError(f"no RealSense camera with serial {serial} is connected" if serial
                          else "no RealSense camera is connected")
    if serial and str(serial) not in serials:
        raise CameraError(f"no RealSense camera with serial {serial} is connected "
                          f"(connected: {', '.join(serials)})")


def rgbd_from_realsense(depth_frame, color_frame, intrinsics: Intrinsics,
                        depth_units_per_metre: float, timestamp_s: float,
                        frame_id: str) -> RGBDFrame:
    """An :class:`RGBDFrame` from an aligned pair of pyrealsense2 video frames.

    Parameters
    ----------
    depth_frame : rs.depth_frame
        Z16 depth aligned to colour, ``intrinsics.width x intrinsics.height``.
    color_frame : rs.video_frame
        Colour in one of :data:`REALSENSE_COLOR_FORMATS`.
    intrinsics : Intrinsics
        Of the colour stream.
    depth_units_per_metre : float
        Inverse of the depth sensor's depth scale.
    timestamp_s : float
        Capture time (s).
    frame_id : str

    Returns
    -------
    RGBDFrame
    """
    color_format = str(color_frame.get_profile().format()).rsplit(".", 1)[-1]
    if color_format not in REALSENSE_COLOR_FORMATS:
        raise CameraError(f"RealSense colour format {color_format} is not supported")
    color = color_to_rgb(color_frame.get_data(), color_frame.get_width(),
                         color_frame.get_height(), REALSENSE_COLOR_FORMATS[color_format],
                         stride=color_frame.get_stride_in_bytes())
    depth = depth_to_metres(depth_frame.get_data(), depth_frame.get_width(),
                            depth_frame.get_height(), depth_units_per_metre,
                            stride=depth_frame.get_stride_in_bytes())
    return RGBDFrame(color, depth, intrinsics, float(timestamp_s), frame_id)
