"""Intel RealSense cameras through pyrealsense2 (the ``realsense`` extra).

Depth is aligned to the colour stream by the SDK (``rs.align``); intrinsics come
from the colour stream's profile and the depth scale from the depth sensor.
Recordings play back through the same class (``playback=FILE``: the ``.bag`` files
of librealsense 2.5x and the ``.db3`` files its recorder writes since 2.56).

A recording is not played through one pipeline of both streams: that pipeline starts
the depth and the colour sensor one after the other, and the recording starts to play
as soon as the first has started; not paced in real time, it can play frames (or all of
it) before the second sensor has started, and those frames of the second stream are
dropped while the pipeline pairs the other stream's frames with its last frame. Each
stream plays instead through a pipeline of its own (one sensor each, so none can
start late), and :meth:`RealSenseCamera.read` pairs depth and colour frames by time
stamp itself. ``pause``/``resume``/``seek`` of such a playback wait up to 10 s on a
reader that waits for frames to be taken, so the driver calls none of them.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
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
        self._recording: _Recording | None = None
        self._align = rs.align(rs.stream.color)
        if playback is not None:
            self._open_recording(Path(playback))
            return
        self.device = f"RealSense {serial}" if serial else "RealSense camera"
        _check_connected(rs, serial)            # pipeline.start would wait 15 s for one
        config = rs.config()
        if serial:
            config.enable_device(str(serial))
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self._pipeline = rs.pipeline()
        try:
            profile = self._pipeline.start(config)
        except RuntimeError as exc:
            raise CameraError(self._start_failure(exc, serial, width, height, fps)) from None
        self._started = True
        try:
            device = profile.get_device()
            if device.supports(rs.camera_info.serial_number):
                self.device = f"RealSense {device.get_info(rs.camera_info.serial_number)}"
            streams = {s.stream_type(): s for s in profile.get_streams()}
            self._set_calibration(streams, device)
        except BaseException:
            self.close()
            raise

    def _set_calibration(self, streams: dict, depth_device) -> None:
        """Intrinsics of the colour stream and the depth scale, or :class:`CameraError`
        when a depth or colour stream is missing."""
        rs = self._rs
        if rs.stream.depth not in streams or rs.stream.color not in streams:
            raise CameraError(f"{self.device}: needs a depth and a colour stream, has "
                              f"{', '.join(str(s) for s in streams) or 'none'}")
        k = streams[rs.stream.color].as_video_stream_profile().get_intrinsics()
        self.intrinsics = Intrinsics(k.fx, k.fy, k.ppx, k.ppy, k.width, k.height)
        self.depth_scale = units_per_metre(depth_device.first_depth_sensor().get_depth_scale())

    def _open_recording(self, path: Path) -> None:
        """Check a recording and prepare one playback per stream (see the module's
        docstring); they start playing on the first :meth:`read`."""
        rs = self._rs
        self.device = f"RealSense recording {path}"
        if not path.is_file():
            raise CameraError(f"{path}: no such RealSense recording")
        try:
            whole = _playback_config(rs, path).resolve(rs.pipeline_wrapper(rs.pipeline()))
            streams = {s.stream_type(): s for s in whole.get_streams()}
            self._set_calibration(streams, whole.get_device())
            depth = _RecordedStream.resolve(rs, path, rs.stream.depth)
            color = _RecordedStream.resolve(rs, path, rs.stream.color)
            # rs.align needs the depth-to-colour extrinsics between these two playbacks'
            # streams: those the recording holds between its own.
            own_color = next((p for sensor in depth.device.query_sensors()
                              for p in sensor.get_stream_profiles()
                              if p.stream_type() == rs.stream.color
                              and p.stream_index() == color.profile.stream_index()), None)
            if own_color is None:
                raise RuntimeError("its depth playback lacks the colour stream")
            depth.profile.register_extrinsics_to(
                color.profile, depth.profile.get_extrinsics_to(own_color))
        except RuntimeError as exc:
            raise CameraError(f"{path}: not a readable RealSense recording "
                              f"({one_line(exc)})") from None
        # The shorter frame period of the two, halved: a colour and a depth frame nearer
        # than that in time are one frame pair (the SDK's syncer takes the longer one).
        fastest = max(depth.profile.fps(), color.profile.fps(), 1)
        pairing = rs.processing_block(self._frame_pair)
        paired = rs.frame_queue(1, keep_frames=True)
        pairing.start(paired)
        self._recording = _Recording(depth, color, 500.0 / fastest, pairing, paired)

    def _start_failure(self, exc, serial, width, height, fps) -> str:
        reason = one_line(exc)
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
        deadline = time.monotonic() + self.timeout_s
        frames = self._wait_for_frames(deadline) if self._recording is None else \
            self._next_recorded_pair(deadline)
        try:
            aligned = self._align.process(frames)
            depth, color = aligned.get_depth_frame(), aligned.get_color_frame()
        except RuntimeError as exc:
            raise CameraError(f"{self.device}: {one_line(exc)}") from None
        if not depth or not color:
            raise CameraError(f"{self.device}: a frame set lacks its depth or colour frame")
        return rgbd_from_realsense(depth, color, self.intrinsics, self.depth_scale,
                                   color.get_timestamp() / 1000.0, self._next_frame_id())

    def _wait_for_frames(self, deadline: float):
        """The next frame set of a live camera."""
        try:
            return self._pipeline.wait_for_frames(
                max(1, round((deadline - time.monotonic()) * 1000)))
        except RuntimeError as exc:
            if "didn't arrive" not in str(exc):
                raise CameraError(f"{self.device}: {one_line(exc)}") from None
        raise self._timeout()

    def _timeout(self) -> CameraTimeout:
        return CameraTimeout(f"{self.device}: no frame within {self.timeout_s:g} s "
                             "(unplugged or stalled?)")

    def _next_recorded_pair(self, deadline: float):
        """The next depth and colour frames of a recording whose time stamps match, as
        one frame set; a frame with no match in the other stream (dropped when it was
        recorded) is skipped, since depth of another instant would be wrong depth."""
        recording = self._recording
        if not recording.started:
            recording.started = True
            for stream in (recording.depth, recording.color):
                try:
                    stream.start()
                except RuntimeError as exc:
                    raise CameraError(f"{self.device}: {one_line(exc)}") from None
        while True:
            depth = self._next_recorded_frame(recording.depth, deadline)
            color = self._next_recorded_frame(recording.color, deadline)
            gap_ms = depth.get_timestamp() - color.get_timestamp()
            if abs(gap_ms) < recording.pair_tolerance_ms:
                break
            (recording.depth if gap_ms < 0 else recording.color).head = None  # the older
        recording.depth.head = recording.color.head = None
        recording.pending_depth = depth
        try:
            recording.pairing.invoke(color)
            return recording.paired.wait_for_frame(1000).as_frameset()
        except RuntimeError as exc:
            raise CameraError(f"{self.device}: {one_line(exc)}") from None
        finally:
            recording.pending_depth = None

    def _frame_pair(self, color_frame, source) -> None:
        """Processing-block callback: the frame set of the pending depth frame and
        ``color_frame`` (rs.align takes only frame sets)."""
        source.frame_ready(source.allocate_composite_frame(
            [self._recording.pending_depth, color_frame]))

    def _next_recorded_frame(self, stream: _RecordedStream, deadline: float):
        """The first frame of ``stream`` not yet paired, polled in short slices so that
        the recording's end shows within ``PLAYBACK_POLL_S``, not after the timeout."""
        rs = self._rs
        while stream.head is None:
            remaining = min(max(deadline - time.monotonic(), 0.001), PLAYBACK_POLL_S)
            try:
                frames = stream.pipeline.wait_for_frames(max(1, round(remaining * 1000)))
                stream.head = frames.first(stream.profile.stream_type())
                break
            except RuntimeError as exc:
                if "didn't arrive" not in str(exc):
                    raise CameraError(f"{self.device}: {one_line(exc)}") from None
            # A playback stops once it has handed over its last frame.
            if stream.playback.current_status() == rs.playback_status.stopped:
                raise EndOfRecording(f"{self.device}: the recording ended after "
                                     f"{getattr(self, '_frames_read', 0)} frames")
            if time.monotonic() >= deadline:
                raise self._timeout()
        return stream.head

    def close(self) -> None:
        """Stop streaming and release the camera; safe to call twice."""
        recording = getattr(self, "_recording", None)
        if recording is not None and recording.started:
            recording.started = False
            for stream in (recording.depth, recording.color):
                stream.stop()
        if getattr(self, "_started", False):
            self._started = False
            try:
                self._pipeline.stop()
            except RuntimeError:
                pass            # already stopped by an unplug


def _playback_config(rs, path: Path):
    """A pipeline configuration that plays ``path`` once."""
    config = rs.config()
    config.enable_device_from_file(str(path), repeat_playback=False)
    return config


class _RecordedStream:
    """One stream of a recording, played by a pipeline (and a playback device) of its
    own, every frame in order; ``head`` holds its first frame not yet paired."""

    def __init__(self, config, pipeline, resolved, stream) -> None:
        self.config, self.pipeline = config, pipeline
        self.device = resolved.get_device()
        self.playback = self.device.as_playback()
        self.profile = resolved.get_stream(stream)
        self.head = None
        self._started = False

    @classmethod
    def resolve(cls, rs, path: Path, stream) -> _RecordedStream:
        """Prepare the playback of ``stream`` of ``path``; RuntimeError when the file
        cannot be read."""
        config = _playback_config(rs, path)
        config.enable_stream(stream)
        pipeline = rs.pipeline()        # its own context: a context loads a file once
        recorded = cls(config, pipeline, config.resolve(rs.pipeline_wrapper(pipeline)),
                       stream)
        # Not in real time, so that a slow reader misses no frame: set before the
        # pipeline starts, which is when the playback chooses to wait for its reader.
        recorded.playback.set_real_time(False)
        return recorded

    def start(self) -> None:
        self.pipeline.start(self.config)
        self._started = True

    def stop(self) -> None:
        if self._started:
            self._started = False
            self.head = None
            try:
                self.pipeline.stop()
            except RuntimeError:
                pass


@dataclass
class _Recording:
    """The two streams of a recording and what pairs their frames."""

    depth: _RecordedStream
    color: _RecordedStream
    pair_tolerance_ms: float
    pairing: object                     # rs.processing_block making frame sets
    paired: object                      # rs.frame_queue of its frame sets
    pending_depth: object = None
    started: bool = False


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
