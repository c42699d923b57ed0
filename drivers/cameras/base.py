"""What every hardware camera shares: typed errors, lazy SDK imports and the conversion of
raw SDK buffers into :class:`~drivers.frames.RGBDFrame` arrays.

The conversions are pure functions on bytes and arrays, so they are tested exactly
without any SDK or device.
"""

from __future__ import annotations

import contextlib
import importlib
import math
import os
import sys
from types import ModuleType

import cv2
import numpy as np

from drivers.errors import DriverError, FrameError
from drivers.frames import Intrinsics

DEFAULT_TIMEOUT_S = 5.0


class CameraError(DriverError):
    """A camera could not be opened or stopped delivering frames (unplugged, SDK error)."""


class CameraTimeout(CameraError):
    """No frame arrived within the read timeout."""


class EndOfRecording(CameraError):
    """A recording (or dataset) played back to its end: there are no more frames."""


class MissingSDKError(CameraError):
    """The optional SDK of a camera is not installed."""


def import_sdk(module: str, extra: str, package: str, quiet_stdout: bool = False) -> ModuleType:
    """Import a camera SDK on first use.

    Parameters
    ----------
    module : str
        Import name (``pyrealsense2``).
    extra : str
        The pointgrasp extra that installs it (``realsense``).
    package : str
        The PyPI distribution (``pyrealsense2``).
    quiet_stdout : bool
        Discard what the SDK writes to standard output while it loads (some print
        banners from C++, which would corrupt ``--json`` output and a command's
        one-line errors).

    Raises
    ------
    MissingSDKError
        In one line: ``install pointgrasp[EXTRA] (pip install PACKAGE)`` when the module
        is absent, or the loader's reason when it is installed but does not load.
    """
    try:
        with _stdout_discarded() if quiet_stdout else contextlib.nullcontext():
            return importlib.import_module(module)
    except ImportError as exc:
        if exc.name == module or module.startswith(f"{exc.name}."):
            raise MissingSDKError(f"{module} is not installed: install pointgrasp[{extra}] "
                                  f"(pip install {package})") from None
        raise MissingSDKError(f"{module} is installed but does not load ({one_line(exc)}): "
                              f"reinstall it with pip install {package}") from None


@contextlib.contextmanager
def _stdout_discarded():
    """Discard standard output for the duration: Python's ``sys.stdout`` and file
    descriptor 1 (what C code writes to)."""
    with open(os.devnull, "w") as sink, contextlib.redirect_stdout(sink):
        try:
            stdout_fd = sys.__stdout__.fileno()
        except (AttributeError, OSError, ValueError):    # no real descriptors (embedded)
            yield
            return
        sys.__stdout__.flush()
        saved = os.dup(stdout_fd)
        try:
            os.dup2(sink.fileno(), stdout_fd)
            yield
        finally:
            sys.__stdout__.flush()
            os.dup2(saved, stdout_fd)
            os.close(saved)


def one_line(error: BaseException | str) -> str:
    """An SDK message on one line, without the blank lines and indentation some add."""
    return " ".join(str(error).split())


def units_per_metre(metres_per_unit: float) -> float:
    """Depth units per metre (the dataset's ``depth_scale``) from an SDK's metres per unit.

    SDKs report the scale as a float32 (RealSense's 0.001 is 0.0010000000475), so the
    result is rounded to a thousandth of a unit: 1000.0, not 999.99995.
    """
    if not (math.isfinite(metres_per_unit) and metres_per_unit > 0):
        raise FrameError(f"depth scale must be a positive number of metres, got "
                         f"{metres_per_unit!r}")
    return round(1.0 / metres_per_unit, 3)


def intrinsics_from_fov(width: int, height: int, horizontal_fov_rad: float,
                        vertical_fov_rad: float) -> Intrinsics:
    """Pinhole intrinsics of a stream that reports only its fields of view (OpenNI2).

    Parameters
    ----------
    width, height : int
        Image size (px).
    horizontal_fov_rad, vertical_fov_rad : float
        Full fields of view (rad).

    Returns
    -------
    Intrinsics
        ``fx = (width / 2) / tan(hfov / 2)``, ``fy`` likewise, principal point at the
        image centre ``((width - 1) / 2, (height - 1) / 2)``.
    """
    for name, fov in (("horizontal", horizontal_fov_rad), ("vertical", vertical_fov_rad)):
        if not (math.isfinite(fov) and 0 < fov < math.pi):
            raise FrameError(f"{name} field of view must lie in (0, pi) rad, got {fov!r}")
    fx = (width / 2.0) / math.tan(horizontal_fov_rad / 2.0)
    fy = (height / 2.0) / math.tan(vertical_fov_rad / 2.0)
    return Intrinsics(fx, fy, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))


def as_bytes(buffer) -> np.ndarray:
    """Any C-contiguous buffer (bytes, ndarray, ctypes array, SDK frame data) as flat
    uint8, without copying when it can."""
    if isinstance(buffer, np.ndarray):
        return np.ascontiguousarray(buffer).reshape(-1).view(np.uint8)
    view = memoryview(buffer)
    if view.ndim != 1 or view.format != "B":
        view = view.cast("B")
    return np.frombuffer(view, dtype=np.uint8)


def _rows(buffer, width: int, height: int, bytes_per_pixel: int,
          stride: int | None, what: str) -> np.ndarray:
    """View a packed or row-padded buffer as (height, width * bytes_per_pixel) uint8 rows."""
    data = as_bytes(buffer)
    row_bytes = width * bytes_per_pixel
    stride = row_bytes if stride in (None, 0) else int(stride)
    if stride < row_bytes:
        raise FrameError(f"{what}: row stride {stride} B is shorter than a {width} px row "
                         f"({row_bytes} B)")
    needed = stride * (height - 1) + row_bytes
    if data.size < needed:
        raise FrameError(f"{what}: buffer holds {data.size} B, a {width}x{height} image needs "
                         f"{needed} B")
    if stride == row_bytes:
        return data[:height * row_bytes].reshape(height, row_bytes)
    return np.lib.stride_tricks.as_strided(data, shape=(height, row_bytes),
                                           strides=(stride, 1), writeable=False)


def depth_to_metres(buffer, width: int, height: int, depth_units_per_metre: float,
                    stride: int | None = None, mirrored: bool = False) -> np.ndarray:
    """Raw 16-bit depth of an SDK frame as metres.

    Parameters
    ----------
    buffer : bytes-like or ndarray
        Little-endian uint16 depth in device units, row-major, 0 = no reading.
    width, height : int
        Image size (px).
    depth_units_per_metre : float
        Device units per metre (1000 for millimetres, 10000 for 100 um).
    stride : int, optional
        Bytes from one row to the next when rows are padded; ``None`` = packed.
    mirrored : bool
        The SDK delivered the image flipped left to right; flip it back.

    Returns
    -------
    ndarray, shape (height, width), float32
        Depth along the optical axis (m), ``raw / depth_units_per_metre`` (the same
        division a dataset reader does, so a recorded frame reads back bit for bit);
        0 = no reading. A copy: the SDK may reuse its buffer.
    """
    if not (math.isfinite(depth_units_per_metre) and depth_units_per_metre > 0):
        raise FrameError(f"depth units per metre must be positive, got {depth_units_per_metre!r}")
    if isinstance(buffer, np.ndarray) and buffer.dtype not in (np.uint8, np.uint16):
        raise FrameError(f"depth buffer must be uint16 device units, got {buffer.dtype}")
    rows = _rows(buffer, width, height, 2, stride, "depth frame")
    raw = np.ascontiguousarray(rows).view("<u2").reshape(height, width)
    if mirrored:
        raw = raw[:, ::-1]
    return (raw.astype(np.float32) / np.float32(depth_units_per_metre)).astype(np.float32)


# Colour layouts an SDK may deliver: bytes per pixel and the OpenCV code to RGB.
COLOR_LAYOUTS: dict[str, tuple[float, int | None]] = {
    "rgb": (3, None),
    "bgr": (3, cv2.COLOR_BGR2RGB),
    "rgba": (4, cv2.COLOR_RGBA2RGB),
    "bgra": (4, cv2.COLOR_BGRA2RGB),
    "gray": (1, cv2.COLOR_GRAY2RGB),
    "yuyv": (2, cv2.COLOR_YUV2RGB_YUYV),
    "uyvy": (2, cv2.COLOR_YUV2RGB_UYVY),
    "nv12": (1.5, cv2.COLOR_YUV2RGB_NV12),
    "nv21": (1.5, cv2.COLOR_YUV2RGB_NV21),
    "i420": (1.5, cv2.COLOR_YUV2RGB_I420),
    "mjpeg": (0, None),
}


def color_to_rgb(buffer, width: int, height: int, pixel_format: str,
                 stride: int | None = None, mirrored: bool = False) -> np.ndarray:
    """Raw colour of an SDK frame as an RGB image.

    Parameters
    ----------
    buffer : bytes-like or ndarray
        The frame's bytes: interleaved pixels (``rgb``, ``bgr``, ``rgba``, ``bgra``,
        ``gray``), packed YUV 4:2:2 (``yuyv``, ``uyvy``), planar YUV 4:2:0 (``nv12``,
        ``nv21``, ``i420``, packed only) or a JPEG image (``mjpeg``).
    width, height : int
        Image size (px).
    pixel_format : str
        One of :data:`COLOR_LAYOUTS`.
    stride : int, optional
        Bytes from one row to the next for interleaved layouts; ``None`` = packed.
    mirrored : bool
        The SDK delivered the image flipped left to right; flip it back.

    Returns
    -------
    ndarray, shape (height, width, 3), uint8
        RGB, a copy of the SDK's memory.
    """
    if pixel_format not in COLOR_LAYOUTS:
        raise CameraError(f"colour format {pixel_format!r} is not supported (supported: "
                          f"{', '.join(COLOR_LAYOUTS)})")
    bytes_per_pixel, code = COLOR_LAYOUTS[pixel_format]
    if pixel_format == "mjpeg":
        image = cv2.imdecode(as_bytes(buffer), cv2.IMREAD_COLOR)
        if image is None:
            raise FrameError("colour frame: the JPEG image does not decode")
        if image.shape[:2] != (height, width):
            raise FrameError(f"colour frame: the JPEG image is {image.shape[1]}x"
                             f"{image.shape[0]}, the stream says {width}x{height}")
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    elif bytes_per_pixel == 1.5:
        if width % 2 or height % 2:
            raise FrameError(f"colour frame: {pixel_format} needs an even image size, got "
                             f"{width}x{height}")
        rows = _rows(buffer, width, height * 3 // 2, 1, None, "colour frame")
        rgb = cv2.cvtColor(np.ascontiguousarray(rows), code)
    else:
        rows = _rows(buffer, width, height, int(bytes_per_pixel), stride, "colour frame")
        pixels = np.ascontiguousarray(rows).reshape(height, width, int(bytes_per_pixel))
        if code is None:
            rgb = pixels.copy()
        elif pixel_format == "gray":
            rgb = cv2.cvtColor(pixels[..., 0], code)
        else:
            rgb = cv2.cvtColor(pixels, code)
    if mirrored:
        rgb = unmirror(rgb)
    return rgb


def unmirror(image: np.ndarray) -> np.ndarray:
    """Flip an image left to right (what a mirrored OpenNI2 stream needs), as a copy.

    Parameters
    ----------
    image : ndarray, shape (H, W) or (H, W, C)

    Returns
    -------
    ndarray, same shape and dtype
        ``out[v, u] = image[v, W - 1 - u]``.
    """
    return np.ascontiguousarray(image[:, ::-1])


class CameraBase:
    """Context-manager support and frame numbering shared by the hardware cameras.

    Subclasses set ``device`` (a name for messages, e.g. ``RealSense 123456``),
    ``intrinsics`` and ``depth_scale`` (depth units per metre of the device, the
    dataset's ``depth_scale``), and implement ``read`` and ``close``.
    """

    device: str = "camera"
    depth_scale: float | None = None

    def __enter__(self):
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _next_frame_id(self) -> str:
        index = getattr(self, "_frames_read", 0)
        self._frames_read = index + 1
        return f"{index:06d}"

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.device}>"
