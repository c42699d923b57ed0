"""Hardware cameras without the hardware.

What runs everywhere: the missing-SDK errors, the conversion of raw SDK buffers into
frames, software registration against an analytic plane, the camera factory, and
recording end to end through the dataset camera.

What runs where an SDK is installed (each skips without it):

- pyrealsense2: a recording written by the SDK's own recorder from a software device
  (no camera needed) plays back through :class:`RealSenseCamera` (alignment by
  ``rs.align``, intrinsics, depth scale, end of recording, a stalled stream), and a
  pipeline with no camera fails with our error.
- pyorbbecsdk (pyorbbecsdk2): frame sets made by the SDK go through the SDK's
  AlignFilter and our conversion; a pipeline with no camera fails with our error.
- openni + Debian's libOpenNI2 (package libopenni2-0): OpenNI2's Dummy device driver
  streams real frames through :class:`OpenNICamera` (software registration, mode
  choice, timeouts), in a subprocess since OpenNI2 loads once per process; each
  subprocess also exits through OpenNI2's shutdown, so a camera that is closed at once or
  left open must leave the Dummy driver's frame threads stopped before their streams go.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.cameras import (
    CameraError,
    CameraTimeout,
    DatasetReplayCamera,
    EndOfRecording,
    MissingSDKError,
    SoftwareRegistration,
    color_to_rgb,
    depth_to_metres,
    intrinsics_from_fov,
    open_camera,
    read_registration_file,
    rgbd_from_openni,
    units_per_metre,
    unmirror,
)
from drivers.cameras.base import import_sdk
from drivers.cameras.openni2 import resolve_openni_lib
from drivers.dataset import DatasetCamera, read_camera_json
from drivers.errors import DriverError, FrameError
from drivers.files import MANIFEST_NAME
from drivers.frames import Intrinsics, RGBDFrame
from drivers.record import record
from tests.conftest import write_synthetic_dataset

REPO = Path(__file__).resolve().parents[2]


# --------------------------------------------------------------------------- missing SDKs

def make_absent(monkeypatch, module: str) -> bool:
    """Make ``module`` unimportable; True when it really is absent here.

    Where the SDK is installed, a ``None`` entry in ``sys.modules`` makes ``import``
    raise ImportError exactly as for a missing module (the documented mechanism).
    """
    top = module.split(".")[0]
    if importlib.util.find_spec(top) is None:
        return True
    for name in [m for m in sys.modules if m == top or m.startswith(f"{top}.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, top, None)
    return False


@pytest.mark.parametrize("name, module, hint, options", [
    ("realsense", "pyrealsense2", "install pointgrasp[realsense] (pip install pyrealsense2)", {}),
    ("astra", "openni", "install pointgrasp[openni] (pip install openni)",
     {"openni_lib": "/nonexistent"}),
    ("orbbec", "pyorbbecsdk", "install pointgrasp[orbbec] (pip install pyorbbecsdk2)", {}),
])
def test_a_missing_sdk_is_a_one_line_error_naming_the_extra(monkeypatch, name, module, hint,
                                                            options):
    make_absent(monkeypatch, module)
    with pytest.raises(MissingSDKError) as caught:
        open_camera(name, **options)
    message = str(caught.value)
    assert hint in message and "\n" not in message
    assert caught.value.__cause__ is None and caught.value.__suppress_context__


def test_an_sdk_that_is_installed_but_broken_says_so(tmp_path, monkeypatch):
    (tmp_path / "brokensdk").mkdir()
    (tmp_path / "brokensdk" / "__init__.py").write_text(
        "raise ImportError('libusb-1.0.so.0: cannot open shared object file', name='_native')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(MissingSDKError, match="installed but does not load .*libusb.*"
                                              "pip install brokensdk"):
        import_sdk("brokensdk", extra="x", package="brokensdk")


def test_an_sdk_banner_is_kept_off_the_output(tmp_path, monkeypatch, capfd):
    (tmp_path / "noisysdk.py").write_text(
        "import os\nprint('python banner', flush=True)\nos.write(1, b'C banner\\n')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    import_sdk("noisysdk", extra="x", package="noisysdk", quiet_stdout=True)
    out, err = capfd.readouterr()
    assert out == "" and "banner" not in err
    print("stdout works again")
    assert capfd.readouterr().out == "stdout works again\n"


# --------------------------------------------------------------------------- conversions

def test_depth_buffers_become_metres_exactly():
    raw = np.array([[0, 1, 1000], [65535, 500, 2]], dtype=np.uint16)
    expected = raw.astype(np.float32) / np.float32(1000.0)
    depth = depth_to_metres(raw.tobytes(), 3, 2, 1000.0)
    assert depth.dtype == np.float32 and np.array_equal(depth, expected)
    assert np.array_equal(depth_to_metres(raw, 3, 2, 1000.0), expected)       # an array too
    assert np.array_equal(depth_to_metres(raw.tobytes(), 3, 2, 10000.0),
                          raw.astype(np.float32) / np.float32(10000.0))
    # Rows padded to 8 bytes with garbage (a stride), and a mirrored sensor.
    padded = np.full((2, 8), 0xAB, np.uint8)
    padded[:, :6] = raw.view(np.uint8).reshape(2, 6)
    assert np.array_equal(depth_to_metres(padded.tobytes(), 3, 2, 1000.0, stride=8), expected)
    assert np.array_equal(depth_to_metres(raw.tobytes(), 3, 2, 1000.0, mirrored=True),
                          expected[:, ::-1])


def test_depth_buffers_that_do_not_fit_are_refused():
    with pytest.raises(FrameError, match="holds 10 B.*needs 12 B"):
        depth_to_metres(bytes(10), 3, 2, 1000.0)
    with pytest.raises(FrameError, match="stride 4 B is shorter"):
        depth_to_metres(bytes(12), 3, 2, 1000.0, stride=4)
    with pytest.raises(FrameError, match="uint16"):
        depth_to_metres(np.zeros((2, 3), np.float32), 3, 2, 1000.0)
    with pytest.raises(FrameError, match="positive"):
        depth_to_metres(bytes(12), 3, 2, 0.0)


def test_colour_buffers_become_rgb_exactly():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (4, 6, 3), dtype=np.uint8)
    buffer = bytearray(rgb.tobytes())
    out = color_to_rgb(buffer, 6, 4, "rgb")
    assert out.dtype == np.uint8 and np.array_equal(out, rgb)
    buffer[:3] = b"\x00\x00\x00"                 # the SDK reuses its buffer: ours is a copy
    assert np.array_equal(out, rgb)
    assert np.array_equal(color_to_rgb(rgb[..., ::-1].tobytes(), 6, 4, "bgr"), rgb)
    alpha = np.full((4, 6, 1), 7, np.uint8)
    assert np.array_equal(color_to_rgb(np.concatenate([rgb, alpha], 2), 6, 4, "rgba"), rgb)
    assert np.array_equal(color_to_rgb(np.concatenate([rgb[..., ::-1], alpha], 2).tobytes(),
                                       6, 4, "bgra"), rgb)
    gray = rgb[..., 0]
    assert np.array_equal(color_to_rgb(gray.tobytes(), 6, 4, "gray"), np.repeat(gray[..., None],
                                                                                 3, axis=2))
    padded = np.zeros((4, 20), np.uint8)
    padded[:, :18] = rgb.reshape(4, 18)
    assert np.array_equal(color_to_rgb(padded.tobytes(), 6, 4, "rgb", stride=20), rgb)
    assert np.array_equal(color_to_rgb(rgb.tobytes(), 6, 4, "rgb", mirrored=True),
                          rgb[:, ::-1])


def test_yuv_and_jpeg_colour_decode():
    # Neutral chroma (U = V = 128): every pixel is grey, brighter where Y is.
    luma = np.array([[16, 60, 120, 235], [235, 120, 60, 16]], np.uint8)
    yuyv = np.stack([luma, np.full_like(luma, 128)], axis=2)     # Y0 U Y1 V ...
    uyvy = yuyv[..., ::-1]                                       # U Y0 V Y1 ...
    out = color_to_rgb(yuyv.tobytes(), 4, 2, "yuyv")
    assert np.array_equal(out, color_to_rgb(uyvy.tobytes(), 4, 2, "uyvy"))
    assert np.all(out[..., 0] == out[..., 1]) and np.all(out[..., 1] == out[..., 2])
    assert np.all(np.diff(out[0, :, 0].astype(int)) > 0)
    planes = np.concatenate([np.repeat(luma, 1, 0), np.full((1, 4), 128, np.uint8)])  # 4:2:0
    for layout in ("nv12", "nv21", "i420"):
        decoded = color_to_rgb(planes.tobytes(), 4, 2, layout)
        assert np.array_equal(decoded, out), layout
    flat = np.zeros((8, 16, 3), np.uint8)
    flat[:] = (10, 120, 250)
    jpeg = cv2.imencode(".jpg", cv2.cvtColor(flat, cv2.COLOR_RGB2BGR),
                        [cv2.IMWRITE_JPEG_QUALITY, 100])[1]
    assert np.abs(color_to_rgb(jpeg.tobytes(), 16, 8, "mjpeg").astype(int) - flat).max() <= 3
    with pytest.raises(FrameError, match="JPEG image is 16x8"):
        color_to_rgb(jpeg.tobytes(), 32, 8, "mjpeg")
    with pytest.raises(FrameError, match="does not decode"):
        color_to_rgb(b"not a jpeg", 16, 8, "mjpeg")
    with pytest.raises(FrameError, match="even image size"):
        color_to_rgb(bytes(100), 5, 3, "nv12")
    with pytest.raises(CameraError, match="'bayer' is not supported"):
        color_to_rgb(bytes(8), 2, 2, "bayer")


def test_unmirror_flips_left_to_right():
    image = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)
    flipped = unmirror(image)
    assert flipped.flags.c_contiguous
    for u in range(4):
        assert np.array_equal(flipped[:, u], image[:, 3 - u])
    assert np.array_equal(unmirror(flipped), image)


def test_depth_scales_and_fields_of_view():
    assert units_per_metre(float(np.float32(0.001))) == 1000.0      # not 999.99995
    assert units_per_metre(0.0001) == 10000.0
    assert units_per_metre(0.00025) == 4000.0
    with pytest.raises(FrameError):
        units_per_metre(0.0)
    k = intrinsics_from_fov(640, 480, 2 * math.atan(320 / 500), 2 * math.atan(240 / 510))
    assert k.width == 640 and k.height == 480
    assert math.isclose(k.fx, 500.0) and math.isclose(k.fy, 510.0)
    assert (k.cx, k.cy) == (319.5, 239.5)
    with pytest.raises(FrameError, match="horizontal field of view"):
        intrinsics_from_fov(640, 480, 0.0, 1.0)


# --------------------------------------------------------------- software registration

COLOR_K = Intrinsics(140.0, 140.0, 79.5, 59.5, 160, 120)
DEPTH_K = Intrinsics(150.0, 150.0, 101.0, 74.0, 200, 150)     # wider, and finer than colour


def rotation_y(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def pixel_rays(k: Intrinsics) -> np.ndarray:
    """Rays through every pixel centre at z = 1, shape (H, W, 3)."""
    v, u = np.mgrid[0:k.height, 0:k.width]
    return np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], axis=2)


def test_software_registration_reproduces_a_tilted_plane():
    # A plane tilted 17 degrees, 1.2 m in front of the colour camera: normal . p = offset.
    normal = np.array([0.0, -0.3, -1.0]) / np.linalg.norm([0.0, -0.3, -1.0])
    offset = normal @ np.array([0.0, 0.0, 1.2])
    T_color_depth = np.eye(4)
    T_color_depth[:3, :3] = rotation_y(math.radians(2.0))
    T_color_depth[:3, 3] = [0.025, 0.002, 0.001]
    R, t = T_color_depth[:3, :3], T_color_depth[:3, 3]
    # The depth camera sees the same plane: normal . (R z r + t) = offset.
    rays_depth = pixel_rays(DEPTH_K)
    z_depth = (offset - normal @ t) / (rays_depth @ (R.T @ normal))
    raw = np.round(z_depth * 1000.0).astype(np.uint16)             # millimetre device units
    depth = depth_to_metres(raw.tobytes(), DEPTH_K.width, DEPTH_K.height, 1000.0)
    color = np.zeros((COLOR_K.height, COLOR_K.width, 3), np.uint8)

    frame = rgbd_from_openni(depth, color, COLOR_K, SoftwareRegistration(DEPTH_K, T_color_depth),
                             1.5, "000007")

    truth = offset / (pixel_rays(COLOR_K) @ normal)
    assert isinstance(frame, RGBDFrame) and frame.intrinsics == COLOR_K
    assert (frame.timestamp, frame.id) == (1.5, "000007")
    assert frame.valid_depth.mean() > 0.99
    error = np.abs(frame.depth - truth)[frame.valid_depth]
    # Millimetre quantisation plus half a colour pixel along a slope of ~2.6 mm/px.
    assert error.max() < 0.004 and np.median(error) < 0.0015


def test_device_registered_depth_passes_through():
    depth = np.linspace(0.5, 1.5, COLOR_K.width * COLOR_K.height, dtype=np.float32)
    depth = depth.reshape(COLOR_K.height, COLOR_K.width)
    color = np.zeros((COLOR_K.height, COLOR_K.width, 3), np.uint8)
    assert np.array_equal(rgbd_from_openni(depth, color, COLOR_K, None, 0.0, "0").depth, depth)
    with pytest.raises(FrameError, match="registered depth is 200x150 but colour is 160x120"):
        rgbd_from_openni(np.zeros((150, 200), np.float32), color, COLOR_K, None, 0.0, "0")


def test_registration_files(tmp_path):
    T = np.eye(4)
    T[0, 3] = 0.025
    path = tmp_path / "astra.json"
    path.write_text(json.dumps({"color": {"fx": 570.3, "fy": 570.3, "cx": 319.5, "cy": 239.5,
                                          "width": 640, "height": 480},
                                "T_color_depth": T.tolist()}))
    options = read_registration_file(path)
    assert options["color_intrinsics"] == Intrinsics(570.3, 570.3, 319.5, 239.5, 640, 480)
    assert np.array_equal(options["T_color_depth"], T) and "depth_intrinsics" not in options
    path.write_text(json.dumps({"T_color_depth": [[1, 0], [0, 1]]}))
    with pytest.raises(CameraError, match="4x4"):
        read_registration_file(path)
    path.write_text(json.dumps({"extrinsics": []}))
    with pytest.raises(CameraError, match="unknown keys extrinsics"):
        read_registration_file(path)
    path.write_text(json.dumps({"depth": {"fx": 1.0}}))
    with pytest.raises(CameraError, match="astra.json: depth.width: missing"):
        read_registration_file(path)
    with pytest.raises(CameraError, match="no such calibration file"):
        read_registration_file(tmp_path / "missing.json")


def test_openni_library_folders(tmp_path, monkeypatch):
    monkeypatch.delenv("OPENNI2_REDIST64", raising=False)
    monkeypatch.delenv("OPENNI2_REDIST", raising=False)
    with pytest.raises(CameraError, match="pass openni_lib, or set OPENNI2_REDIST64"):
        resolve_openni_lib(None)
    with pytest.raises(CameraError, match="no such OpenNI2 redist folder"):
        resolve_openni_lib(tmp_path / "missing")
    with pytest.raises(CameraError, match="holds no libOpenNI2.so"):
        resolve_openni_lib(tmp_path)
    (tmp_path / "libOpenNI2.so.0").write_bytes(b"")
    with pytest.raises(CameraError, match="must be named libOpenNI2.so"):
        resolve_openni_lib(tmp_path / "libOpenNI2.so.0")
    (tmp_path / "libOpenNI2.so").write_bytes(b"")
    assert resolve_openni_lib(tmp_path / "libOpenNI2.so") == tmp_path.resolve()
    monkeypatch.setenv("OPENNI2_REDIST64", str(tmp_path))
    assert resolve_openni_lib(None) == tmp_path.resolve()


# ------------------------------------------------------------------------- the factory

def test_open_camera_names_and_options(tmp_path):
    with pytest.raises(CameraError, match="unknown camera 'kinect' .*astra, dataset, orbbec"):
        open_camera("kinect")
    with pytest.raises(CameraError, match="takes no option serial .*device, playback"):
        open_camera("realsense", serial="123")
    with pytest.raises(CameraError, match="needs a folder: dataset:PATH"):
        open_camera("dataset")
    with pytest.raises(CameraError, match="takes no ':PATH' suffix"):
        open_camera("realsense:/tmp")
    with pytest.raises(CameraError, match="a device or a playback file, not both"):
        open_camera("astra", device="Dummy", playback="x.oni")
    with pytest.raises(DriverError, match="no such dataset folder"):
        open_camera(f"dataset:{tmp_path / 'missing'}", device=None)   # None options drop


# ---------------------------------------------------------------------------- recording

def read_all(camera) -> list[RGBDFrame]:
    return [camera.load(i) for i in camera.ids]


def test_record_replays_a_dataset_bit_for_bit(tmp_path):
    source = tmp_path / "source"
    write_synthetic_dataset(source, frames=3, seed=2, objects=2,
                            intrinsics=Intrinsics.from_fov(96, 72, 60.0))
    ticks = []
    with open_camera(f"dataset:{source}") as camera:
        assert isinstance(camera, DatasetReplayCamera) and camera.depth_scale == 1000.0
        assert record(camera, tmp_path / "copy", 3, progress=ticks.append) == 3
    assert ticks == [1, 1, 1]
    assert read_camera_json(tmp_path / "copy" / "camera.json") == \
        read_camera_json(source / "camera.json")
    originals, copies = read_all(DatasetCamera(source)), read_all(DatasetCamera(tmp_path / "copy"))
    assert [f.id for f in copies] == ["000000", "000001", "000002"]
    for original, copy in zip(originals, copies, strict=True):
        assert np.array_equal(original.color, copy.color)
        assert np.array_equal(original.depth, copy.depth)


def test_record_stops_where_a_recording_ends(tmp_path):
    write_synthetic_dataset(tmp_path / "source", frames=2, seed=1, objects=1,
                            intrinsics=Intrinsics.from_fov(64, 48, 60.0))
    camera = open_camera("dataset", path=tmp_path / "source")
    assert record(camera, tmp_path / "copy", 5) == 2
    assert len(DatasetCamera(tmp_path / "copy")) == 2
    with pytest.raises(EndOfRecording, match="ended after 2 frames"):
        camera.read()
    assert record(camera, tmp_path / "none", 0) == 0 and not (tmp_path / "none").exists()
    for frames in (-1, True, 2.5):
        with pytest.raises(DriverError, match="whole number"):
            record(camera, tmp_path / "bad", frames)


class FailingCamera:
    """Delivers ``good`` frames of a dataset, then times out like an unplugged camera."""

    def __init__(self, root: Path, good: int) -> None:
        self.dataset = DatasetReplayCamera(root)
        self.intrinsics = self.dataset.intrinsics
        self.depth_scale = self.dataset.depth_scale
        self.good = good
        self.reads = 0

    def read(self) -> RGBDFrame:
        self.reads += 1
        if self.reads > self.good:
            raise CameraTimeout("RealSense 123456: no frame within 5 s (unplugged or stalled?)")
        return self.dataset.read()

    def close(self) -> None:
        pass


def test_a_camera_failing_midway_keeps_what_was_recorded(tmp_path):
    write_synthetic_dataset(tmp_path / "source", frames=4, seed=3, objects=1,
                            intrinsics=Intrinsics.from_fov(64, 48, 60.0))
    camera = FailingCamera(tmp_path / "source", good=2)
    with pytest.raises(CameraTimeout, match="RealSense 123456"):
        record(camera, tmp_path / "copy", 4)
    kept = DatasetCamera(tmp_path / "copy")
    assert kept.ids == ["000000", "000001"]
    originals = read_all(DatasetCamera(tmp_path / "source"))[:2]
    for original, copy in zip(originals, read_all(kept), strict=True):
        assert np.array_equal(original.depth, copy.depth)
    # No half-written files (their temporary names start with a dot, as the manifest's).
    leftovers = [p for p in (tmp_path / "copy").rglob(".*") if p.name != MANIFEST_NAME]
    assert leftovers == []


class FineDepthCamera:
    """A camera with 0.1 mm depth units (like a RealSense D405)."""

    intrinsics = Intrinsics.from_fov(8, 6, 60.0)
    depth_scale = 10000.0

    def __init__(self) -> None:
        raw = np.arange(48, dtype=np.uint16).reshape(6, 8) * 1234
        self.depth = depth_to_metres(raw, 8, 6, self.depth_scale)

    def read(self) -> RGBDFrame:
        return RGBDFrame(np.zeros((6, 8, 3), np.uint8), self.depth, self.intrinsics)

    def close(self) -> None:
        pass


def test_record_keeps_the_device_depth_scale(tmp_path):
    camera = FineDepthCamera()
    assert record(camera, tmp_path / "fine", 1) == 1
    assert read_camera_json(tmp_path / "fine" / "camera.json").depth_scale == 10000.0
    assert np.array_equal(DatasetCamera(tmp_path / "fine").load("000000").depth, camera.depth)


# ------------------------------------------------------------------------ pyrealsense2

RS_SIZE = (64, 48)
RS_DEPTH_F, RS_COLOR_F = 50.0, 55.0
RS_BASELINE_M = 0.1              # large, so that alignment leaves a strip of colour uncovered
RS_PLANES_MM = (1000, 1250, 800)


def rs_colour(index: int) -> np.ndarray:
    return np.random.default_rng(index).integers(0, 256, (RS_SIZE[1], RS_SIZE[0], 3),
                                                  dtype=np.uint8)


def write_realsense_recording(path: Path, color_format: str = "rgb8",
                              planes_mm: tuple[int, ...] = RS_PLANES_MM,
                              missing: frozenset[tuple[str, int]] = frozenset()) -> None:
    """A recording of fronto-parallel planes by librealsense's own recorder, fed from a
    software device (the SDK's device-free source of frames); frame ``i`` of stream
    ``"depth"`` or ``"color"`` is left out where ``(stream, i)`` is in ``missing`` (as
    when a camera drops it)."""
    rs = pytest.importorskip("pyrealsense2")
    width, height = RS_SIZE

    def intrinsics(f):
        k = rs.intrinsics()
        k.width, k.height, k.ppx, k.ppy, k.fx, k.fy = width, height, 31.5, 23.5, f, f
        k.model, k.coeffs = rs.distortion.none, [0.0] * 5
        return k

    device = rs.software_device()
    device.register_info(rs.camera_info.serial_number, "SOFT0001")
    depth_sensor, color_sensor = device.add_sensor("Depth"), device.add_sensor("Color")
    streams = []
    for sensor, kind, fmt, bpp, f, uid in (
            (depth_sensor, rs.stream.depth, rs.format.z16, 2, RS_DEPTH_F, 0),
            (color_sensor, rs.stream.color, getattr(rs.format, color_format), 3, RS_COLOR_F, 1)):
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid = kind, 0, uid
        stream.width, stream.height, stream.fps = width, height, 30
        stream.bpp, stream.fmt = bpp, fmt
        stream.intrinsics = intrinsics(f)
        streams.append(sensor.add_video_stream(stream))
    depth_sensor.add_read_only_option(rs.option.depth_units, 0.001)
    depth_to_color = rs.extrinsics()
    depth_to_color.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    depth_to_color.translation = [RS_BASELINE_M, 0.0, 0.0]
    streams[0].register_extrinsics_to(streams[1], depth_to_color)
    device.create_matcher(rs.matchers.default)
    recorder = rs.recorder(str(path), device)
    for sensor, profile in zip((depth_sensor, color_sensor), streams, strict=True):
        sensor.open(profile)
        sensor.start(lambda frame: None)
    for index, plane_mm in enumerate(planes_mm):
        color = rs_colour(index)
        if color_format == "bgr8":
            color = color[..., ::-1].copy()
        images = (np.full((height, width), plane_mm, np.uint16), color)
        for sensor, profile, image, name in zip((depth_sensor, color_sensor), streams,
                                                images, ("depth", "color"), strict=True):
            if (name, index) in missing:
                continue
            frame = rs.software_video_frame()
            frame.pixels, frame.bpp = image, image.itemsize * (image.size // (width * height))
            frame.stride = width * frame.bpp
            frame.timestamp, frame.frame_number = index * 33.0, index
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.profile = profile.as_video_stream_profile()
            if sensor is depth_sensor:
                frame.depth_units = 0.001
            sensor.on_video_frame(frame)
        time.sleep(0.02)
    for sensor in (depth_sensor, color_sensor):
        sensor.stop()
        sensor.close()
    del recorder                                    # the file is complete once it is gone


def uncovered_colour_columns(baseline_m: float) -> np.ndarray:
    """Colour columns whose ray misses the depth camera's image (edges of its pixels)."""
    u = np.arange(RS_SIZE[0])
    x_depth = (u - 31.5) / RS_COLOR_F - baseline_m            # at z = 1, in the depth frame
    return (x_depth < (-0.5 - 31.5) / RS_DEPTH_F) | (x_depth > (RS_SIZE[0] - 0.5 - 31.5) /
                                                     RS_DEPTH_F)


@pytest.fixture(scope="module")
def realsense_recordings(tmp_path_factory):
    pytest.importorskip("pyrealsense2")
    root = tmp_path_factory.mktemp("realsense")
    paths = {}
    for fmt in ("rgb8", "bgr8"):
        paths[fmt] = root / f"planes-{fmt}.db3"
        write_realsense_recording(paths[fmt], fmt)
    paths["long"] = root / "planes-long.db3"
    write_realsense_recording(paths["long"], "rgb8", planes_mm=(1000,) * 12)
    paths["gaps"] = root / "planes-gaps.db3"
    write_realsense_recording(paths["gaps"], "rgb8", planes_mm=RS_GAPS_PLANES_MM,
                              missing=RS_GAPS_MISSING)
    return paths


# Colour starts a frame late, depth frame 2 and colour frame 3 are dropped: only frames
# 1 and 4 have both.
RS_GAPS_PLANES_MM = (1000, 1250, 800, 900, 1100)
RS_GAPS_MISSING = frozenset({("color", 0), ("depth", 2), ("color", 3)})


def read_recording(path: Path) -> list[RGBDFrame]:
    with open_camera("realsense", playback=path, timeout_s=1.0) as camera:
        frames = []
        with pytest.raises(EndOfRecording):
            while True:
                frames.append(camera.read())
    return frames


def assert_plane(frame: RGBDFrame, plane_mm: int) -> None:
    """Depth of exactly this plane (the depth frame of the colour frame's instant)."""
    assert set(np.unique(frame.depth[frame.depth > 0])) == {np.float32(plane_mm / 1000.0)}


@pytest.mark.parametrize("color_format", ["rgb8", "bgr8"])
def test_realsense_playback_aligns_depth_to_colour(realsense_recordings, color_format):
    path = realsense_recordings[color_format]
    with open_camera("realsense", playback=path, timeout_s=1.0) as camera:
        assert camera.intrinsics == Intrinsics(RS_COLOR_F, RS_COLOR_F, 31.5, 23.5, *RS_SIZE)
        assert camera.depth_scale == 1000.0
        frames = [camera.read() for _ in RS_PLANES_MM]
        started = time.monotonic()
        with pytest.raises(EndOfRecording, match="ended after 3 frames"):
            camera.read()
        assert time.monotonic() - started < 3.0
    holes = uncovered_colour_columns(RS_BASELINE_M)
    assert holes[:2].all() and not holes[2:].any()              # the first two columns
    for index, (frame, plane_mm) in enumerate(zip(frames, RS_PLANES_MM, strict=True)):
        assert frame.id == f"{index:06d}" and math.isclose(frame.timestamp, index * 0.033)
        assert np.array_equal(frame.color, rs_colour(index))
        assert_plane(frame, plane_mm)
        # rs.align at z = 1 m leaves exactly the uncovered columns empty; nearer planes
        # shift further (the strip widens with baseline / z), farther ones less.
        if plane_mm == 1000:
            assert np.array_equal(frame.depth == 0, np.broadcast_to(holes, frame.depth.shape))
            # Our software registration agrees with the SDK's on the same geometry.
            T = np.eye(4)
            T[0, 3] = RS_BASELINE_M
            k_depth = Intrinsics(RS_DEPTH_F, RS_DEPTH_F, 31.5, 23.5, *RS_SIZE)
            ours = SoftwareRegistration(k_depth, T).apply(
                np.full(frame.depth.shape, 1.0, np.float32), camera.intrinsics)
            assert np.array_equal(ours == 0, frame.depth == 0)


def test_realsense_recording_to_a_dataset(realsense_recordings, tmp_path):
    with open_camera("realsense", playback=realsense_recordings["rgb8"]) as camera:
        assert record(camera, tmp_path / "rs", 10) == 3
    info = read_camera_json(tmp_path / "rs" / "camera.json")
    assert info.depth_scale == 1000.0 and info.intrinsics.fx == RS_COLOR_F
    first = DatasetCamera(tmp_path / "rs").load("000000")
    assert np.array_equal(first.color, rs_colour(0))
    assert set(np.unique(first.depth)) == {0.0, 1.0}


def test_realsense_playback_is_the_same_every_time(realsense_recordings):
    """Every play gives every frame once, in order, with its own depth (the pipeline of
    both streams used to pair all colour frames with the last depth frame now and then,
    when the recording had played before its colour sensor started)."""
    for _ in range(5):
        frames = read_recording(realsense_recordings["long"])
        assert [f.id for f in frames] == [f"{i:06d}" for i in range(12)]
        for index, frame in enumerate(frames):
            assert math.isclose(frame.timestamp, index * 0.033)
            assert np.array_equal(frame.color, rs_colour(index))
            assert_plane(frame, 1000)


def test_realsense_playback_skips_frames_without_a_partner(realsense_recordings):
    frames = read_recording(realsense_recordings["gaps"])
    assert [f.id for f in frames] == ["000000", "000001"]
    for frame, index in zip(frames, (1, 4), strict=True):
        assert math.isclose(frame.timestamp, index * 0.033)
        assert np.array_equal(frame.color, rs_colour(index))
        assert_plane(frame, RS_GAPS_PLANES_MM[index])


def test_realsense_stalled_stream_times_out_naming_the_device(realsense_recordings):
    with open_camera("realsense", playback=realsense_recordings["long"],
                     timeout_s=0.2) as camera:
        # Paused before it starts (on the first read), the depth stream delivers nothing,
        # as if unplugged. (Pausing a playing recording waits up to 10 s in the SDK.)
        camera._recording.depth.playback.pause()
        started = time.monotonic()
        with pytest.raises(CameraTimeout, match=r"RealSense recording .*planes-long.db3: no "
                                                r"frame within 0.2 s"):
            camera.read()
        assert time.monotonic() - started < 2.0


def test_realsense_errors_without_a_camera(tmp_path):
    rs = pytest.importorskip("pyrealsense2")
    with pytest.raises(CameraError, match="no such RealSense recording"):
        open_camera("realsense", playback=tmp_path / "missing.bag")
    (tmp_path / "junk.db3").write_text("not a recording")
    with pytest.raises(CameraError, match="junk.db3: not a readable RealSense recording"):
        open_camera("realsense", playback=tmp_path / "junk.db3")
    if len(rs.context().query_devices()):
        pytest.skip("a RealSense camera is connected")
    with pytest.raises(CameraError, match="^no RealSense camera is connected$"):
        open_camera("realsense")
    with pytest.raises(CameraError, match="no RealSense camera with serial 0042 is connected"):
        open_camera("realsense", device="0042")


# ------------------------------------------------------------------------- pyorbbecsdk

@pytest.fixture(scope="module")
def ob():
    if importlib.util.find_spec("pyorbbecsdk") is None:
        pytest.skip("pyorbbecsdk (pyorbbecsdk2) is not installed")
    from drivers.cameras.orbbec import import_orbbec
    return import_orbbec()


def orbbec_frame_set(ob, depth_mm: np.ndarray, color: np.ndarray, color_format: str,
                     baseline_mm: float):
    """A depth + colour frame set made by the SDK, with pinhole profiles."""
    height, width = depth_mm.shape
    depth = ob.Frame.create_video_frame(ob.OBFrameType.DEPTH_FRAME, ob.OBFormat.Y16, width,
                                        height)
    colour = ob.Frame.create_video_frame(ob.OBFrameType.COLOR_FRAME,
                                         getattr(ob.OBFormat, color_format), width, height)
    depth.update_data(depth_mm.astype(np.uint16).tobytes())
    colour.update_data(color.tobytes())
    profiles = [f.get_stream_profile().as_video_stream_profile() for f in (depth, colour)]
    for profile, f in zip(profiles, (RS_DEPTH_F, RS_COLOR_F), strict=True):
        k = ob.OBCameraIntrinsic()
        k.fx, k.fy, k.cx, k.cy, k.width, k.height = f, f, 31.5, 23.5, width, height
        profile.set_intrinsic(k)
        distortion = ob.OBCameraDistortion()
        distortion.model = ob.OBCameraDistortionModel.NONE
        profile.set_distortion(distortion)
    extrinsic = ob.OBExtrinsic()
    extrinsic.rot = np.eye(3, dtype=np.float32)
    extrinsic.transform = np.array([baseline_mm, 0.0, 0.0], np.float32)    # millimetres
    profiles[0].bind_extrinsic_to(profiles[1], extrinsic)
    frames = ob.Frame.create_frame_set()
    frames.push_frame(depth)
    frames.push_frame(colour)
    return frames, profiles[1]


def test_orbbec_align_filter_frames_become_rgbd(ob):
    from drivers.cameras.orbbec import intrinsics_from_orbbec, rgbd_from_orbbec
    color = rs_colour(5)
    frames, color_profile = orbbec_frame_set(ob, np.full((48, 64), 1000), color, "RGB",
                                             RS_BASELINE_M * 1000.0)
    intrinsics = intrinsics_from_orbbec(color_profile)
    assert intrinsics == Intrinsics(RS_COLOR_F, RS_COLOR_F, 31.5, 23.5, *RS_SIZE)
    align = ob.AlignFilter(align_to_stream=ob.OBStreamType.COLOR_STREAM)
    frame, depth_units = rgbd_from_orbbec(frames, align, intrinsics, 2.0, "000003")
    assert depth_units == 1000.0 and (frame.timestamp, frame.id) == (2.0, "000003")
    assert np.array_equal(frame.color, color)
    holes = np.broadcast_to(uncovered_colour_columns(RS_BASELINE_M), frame.depth.shape)
    assert np.array_equal(frame.depth == 0, holes)               # as rs.align and ours
    assert np.all(frame.depth[~holes] == 1.0)


def test_orbbec_hardware_aligned_bgr_frames(ob):
    from drivers.cameras.orbbec import rgbd_from_orbbec
    color = rs_colour(6)
    depth_mm = np.arange(48 * 64).reshape(48, 64) % 4000
    frames, _ = orbbec_frame_set(ob, depth_mm, color[..., ::-1].copy(), "BGR", 0.0)
    k = Intrinsics(RS_COLOR_F, RS_COLOR_F, 31.5, 23.5, *RS_SIZE)
    frame, _ = rgbd_from_orbbec(frames, None, k, 0.0, "0")
    assert np.array_equal(frame.color, color)
    assert np.array_equal(frame.depth, depth_mm.astype(np.float32) / np.float32(1000.0))


def test_orbbec_errors_without_a_camera(ob, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(CameraError, match="no such Orbbec recording"):
        open_camera("orbbec", playback=tmp_path / "missing.bag")
    with pytest.raises(CameraError, match="align must be one of software, hardware"):
        open_camera("orbbec", align="magic")
    if ob.Context().query_devices().get_count():
        pytest.skip("an Orbbec camera is connected")
    with pytest.raises(CameraError, match="^no Orbbec camera is connected$"):
        open_camera("orbbec")
    assert list(tmp_path.iterdir()) == []                   # the SDK wrote no Log/ folder


def test_orbbec_import_keeps_stdout_clean(ob):
    result = subprocess.run([sys.executable, "-c", "from drivers.cameras.orbbec import "
                             "import_orbbec; import_orbbec()"], cwd=REPO, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout == ""


# ----------------------------------------------------------------------------- OpenNI2

DEBIAN_OPENNI = Path("/usr/lib/x86_64-linux-gnu")


@pytest.fixture(scope="module")
def dummy_openni_redist(tmp_path_factory):
    """A redist folder laid out like Orbbec's, holding Debian's libOpenNI2 and only its
    Dummy device driver (the other drivers probe USB and crash on shutdown here)."""
    if importlib.util.find_spec("openni") is None:
        pytest.skip("the openni package is not installed")
    library = DEBIAN_OPENNI / "libOpenNI2.so.0"
    dummy = DEBIAN_OPENNI / "OpenNI2" / "Drivers" / "libDummyDevice.so.0"
    if not (library.is_file() and dummy.is_file()):
        pytest.skip("Debian's libopenni2-0 is not installed")
    root = tmp_path_factory.mktemp("openni-redist")
    (root / "OpenNI2" / "Drivers").mkdir(parents=True)
    (root / "libOpenNI2.so").symlink_to(library)
    (root / "OpenNI2" / "Drivers" / dummy.name).symlink_to(dummy)
    return root


OPENNI_SCRIPT = """
import json, os, sys
import numpy as np
from drivers.cameras import CameraError, open_camera
from drivers.frames import Intrinsics

scenario, redist, other_redist, out = sys.argv[1:5]
K = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
results = {}

def attempt(**options):
    try:
        open_camera("astra", **{"openni_lib": redist, **options}).close()
        return "opened"
    except CameraError as exc:
        return f"{type(exc).__name__}: {exc}"

if scenario == "stream":
    # The depth camera 5 cm to the left of the colour camera.
    T_color_depth = np.eye(4)
    T_color_depth[0, 3] = 0.05
    with open_camera("astra", openni_lib=redist, device="Dummy", width=320, height=240,
                     color_intrinsics=K, depth_intrinsics=K,
                     T_color_depth=T_color_depth) as camera:
        results["camera"] = [camera.device, camera.registration_mode, camera.depth_scale]
        frames = [camera.read() for _ in range(3)]
        camera.timeout_s = 0.001
        try:
            camera.read()
            camera.read()
            results["timeout"] = "no timeout"
        except CameraError as exc:
            results["timeout"] = f"{type(exc).__name__}: {exc}"
    results["ids"] = [f.id for f in frames]
    results["timestamps"] = [f.timestamp for f in frames]
    results["shapes"] = [[list(f.color.shape), f.color.dtype.str, f.depth.dtype.str]
                         for f in frames]
    # A sideways shift keeps every depth in whole millimetres ...
    results["millimetres"] = bool(all(
        np.array_equal(f.depth, (np.round(f.depth * 1000) / 1000).astype(np.float32))
        for f in frames))
    results["readings"] = int(sum(f.valid_depth.sum() for f in frames))
    # ... and leaves the colour image's leftmost columns empty (fx * 0.05 m / z >= 3.75 px
    # for z <= 4 m).
    results["left_columns"] = int(sum(f.valid_depth[:, :3].sum() for f in frames))
elif scenario == "open and close":
    # Closed at once, before the driver's frame threads may have run.
    results["outcome"] = attempt(device="Dummy", width=320, height=240, color_intrinsics=K,
                                 depth_intrinsics=K)
elif scenario == "left open":
    # Never closed: the exit hooks close the camera, then shut OpenNI2 down.
    camera = open_camera("astra", openni_lib=redist, device="Dummy", width=320, height=240,
                         color_intrinsics=K, depth_intrinsics=K)
    results["outcome"] = camera.read().id
elif scenario == "dropped":
    # Dropped unclosed: the camera's finaliser closes it before its streams' run.
    import gc
    from drivers.cameras import openni2 as driver
    camera = open_camera("astra", openni_lib=redist, device="Dummy", width=320, height=240,
                         color_intrinsics=K, depth_intrinsics=K)
    camera.read()
    del camera
    gc.collect()
    results["outcome"] = f"{len(driver._open_cameras)} open"
elif scenario == "no device":
    results["error"] = attempt()
elif scenario == "device registration":
    results["error"] = attempt(device="Dummy", width=320, height=240, registration="device")
elif scenario == "wrong mode":
    results["error"] = attempt(device="Dummy", width=640, height=480)
elif scenario == "no field of view":
    results["error"] = attempt(device="Dummy", width=320, height=240)
elif scenario == "second library":
    attempt()
    results["error"] = attempt(openni_lib=other_redist, device="Dummy")
with open(out, "w") as handle:
    json.dump(results, handle)
"""


def run_openni_scenario(scenario: str, redist: Path, tmp_path: Path) -> dict:
    """Run one scenario in a process of its own (OpenNI2 loads once per process, and the
    Dummy driver serves a reopened device badly); a crash there, at exit included, fails
    the test naming the signal, with the child's Python stack (faulthandler)."""
    other = tmp_path / "other-redist"
    if not other.exists():
        other.mkdir()
        (other / "libOpenNI2.so").symlink_to(redist / "libOpenNI2.so")
    script = tmp_path / "openni_dummy.py"
    script.write_text(textwrap.dedent(OPENNI_SCRIPT))
    out = tmp_path / f"{scenario.replace(' ', '-')}.json"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    result = subprocess.run([sys.executable, "-X", "faulthandler", str(script), scenario,
                             str(redist), str(other), str(out)], cwd=tmp_path, env=env,
                            capture_output=True, text=True, timeout=120)
    if result.returncode < 0:
        pytest.fail(f"the {scenario!r} process died of {signal.Signals(-result.returncode).name}"
                    f" ({'results written' if out.exists() else 'no results'}):\n"
                    f"{result.stderr}")
    assert result.returncode == 0, result.stderr
    return json.loads(out.read_text())


def test_openni_dummy_device_streams_through_software_registration(dummy_openni_redist,
                                                                   tmp_path):
    results = run_openni_scenario("stream", dummy_openni_redist, tmp_path)
    assert results["camera"] == ["Table Tennis (Dummy)", "software", 1000.0]
    assert results["ids"] == ["000000", "000001", "000002"]
    # Seconds from the device's microseconds, one Dummy frame every 33 ms. A reader slowed
    # by a loaded machine misses a frame now and then (OpenNI2 keeps only the newest), so
    # the steps are whole multiples of 33 ms, not always one.
    steps = np.diff(results["timestamps"]) / 0.033
    assert np.all(steps > 0.5) and np.allclose(steps, np.rint(steps), atol=0.05)
    assert results["shapes"] == [[[240, 320, 3], "|u1", "<f4"]] * 3
    assert results["millimetres"] and results["readings"] > 0
    assert results["left_columns"] == 0
    assert results["timeout"].startswith("CameraTimeout: Table Tennis (Dummy): no ")


@pytest.mark.parametrize("scenario, message", [
    ("no device", "CameraError: no OpenNI2 camera found (is the Astra plugged in"),
    ("device registration", "cannot register depth to colour; use registration='software'"),
    ("wrong mode", "no depth mode 640x480@30 in a supported format (offered: 320x240@30)"),
    ("no field of view", "the colour stream reports no field of view; pass color_intrinsics"),
    ("second library", "OpenNI2 is already loaded from"),
])
def test_openni_dummy_device_errors(dummy_openni_redist, tmp_path, scenario, message):
    assert message in run_openni_scenario(scenario, dummy_openni_redist, tmp_path)["error"]


@pytest.mark.parametrize("scenario, outcome", [("open and close", "opened"),
                                               ("left open", "000000"),
                                               ("dropped", "0 open")])
def test_openni_dummy_device_stops_before_openni2_shuts_down(dummy_openni_redist, tmp_path,
                                                             scenario, outcome):
    # The Dummy driver frees a stream its frame thread still runs in; before close()
    # waited for the threads, these crashed the process about one run in three.
    assert run_openni_scenario(scenario, dummy_openni_redist, tmp_path)["outcome"] == outcome
