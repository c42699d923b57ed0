"""Recorded RGB-D datasets: the project's folder layout and TUM RGB-D folders.

Project layout (see ARCHITECTURE.md)::

    DATASET/camera.json   {"width", "height", "fx", "fy", "cx", "cy", "depth_scale",
                          optional "distortion": [k1, k2, p1, p2, k3]}
    DATASET/color/ID.png|jpg
    DATASET/depth/ID.png  uint16, registered to colour, 0 = no reading

``depth_scale`` is depth units per metre (1000 for millimetres).

TUM RGB-D layout: ``rgb.txt`` and ``depth.txt`` list ``timestamp path`` pairs;
depth is uint16 with 5000 units per metre, registered to colour. The
intrinsics come from a ``camera.json`` beside them when there is one, else from
the Freiburg camera named in the folder name, else from the ROS default.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from drivers.documents import Fields, read_fields
from drivers.errors import DatasetError, FrameError
from drivers.files import OwnedFolder
from drivers.frames import Intrinsics, RGBDFrame

COLOR_SUFFIXES = (".png", ".jpg", ".jpeg")
TUM_DEPTH_SCALE = 5000.0
# Published TUM RGB-D colour intrinsics (fx, fy, cx, cy) per Freiburg sensor.
TUM_INTRINSICS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
TUM_DEFAULT_INTRINSICS = (525.0, 525.0, 319.5, 239.5)
TUM_MAX_TIME_DIFFERENCE_S = 0.02
MAX_IMAGE_SIDE = 65535            # px: PNG and every RGB-D sensor stay far below it


@dataclass(frozen=True)
class CameraInfo:
    """Contents of ``camera.json``: colour intrinsics and the depth PNG scale."""

    intrinsics: Intrinsics
    depth_scale: float

    def to_json(self) -> dict:
        k = self.intrinsics
        document = {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy,
                    "cx": k.cx, "cy": k.cy, "depth_scale": self.depth_scale}
        if k.distortion:
            document["distortion"] = list(k.distortion)
        return document


CAMERA_JSON_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "depth_scale")


def read_camera_json(path: Path) -> CameraInfo:
    """Parse a ``camera.json``; raise :class:`DatasetError` naming what is wrong."""
    fields = read_fields(path, DatasetError, "camera.json", missing="camera.json is missing",
                         unreadable="camera.json: {reason}")
    fields.require(CAMERA_JSON_KEYS)
    return CameraInfo(read_intrinsics(fields), fields.positive("depth_scale"))


def read_intrinsics(fields: Fields, prefix: str = "") -> Intrinsics:
    """The intrinsics ``fx fy cx cy`` (px) and ``width height`` (px, integers; ``640.0``
    is taken for 640) of a document's object ``prefix`` (a dotted path ending in ``.``,
    or ``""`` for the top level), refused with ``fields``' error."""
    size = {key: fields.integer(prefix + key, low=1, high=MAX_IMAGE_SIDE, integral_floats=True)
            for key in ("width", "height")}
    return Intrinsics(fx=fields.positive(prefix + "fx"), fy=fields.positive(prefix + "fy"),
                      cx=fields.number(prefix + "cx"), cy=fields.number(prefix + "cy"), **size,
                      distortion=read_distortion(fields, prefix + "distortion"))


def read_distortion(fields: Fields, key: str) -> tuple[float, ...]:
    """The optional lens distortion at ``key``: OpenCV's ``[k1, k2, p1, p2, k3]`` (4, 5
    or 8 numbers), ``()`` when absent or null."""
    if fields.get(key, None) is None:
        return ()
    value = fields.get(key)
    length = len(value) if isinstance(value, list) and len(value) in (4, 5, 8) else 5
    return fields.numbers(key, length, form="[k1, k2, p1, p2, k3] (4, 5 or 8 numbers)")


def display_name(name: str) -> str:
    """``name`` as it can be printed and written to JSON: a file name that is not valid
    UTF-8 (Python holds its bytes as lone surrogates) shows them as ``\\xNN``."""
    return os.fsencode(name).decode("utf-8", "backslashreplace")


def is_valid_name(name: str) -> bool:
    """Whether a file name (as :func:`os.fsdecode` gives it) is valid UTF-8."""
    return display_name(name) == name


def _decode_image(path: Path, frame_id: str, what: str) -> np.ndarray | None:
    """Decode an image file, or None when it is not a readable image.

    The file is read by Python and decoded from memory: OpenCV's ``imread`` crashes
    the process on a path that is not valid UTF-8.
    """
    try:
        with open(path, "rb") as handle:
            data = np.frombuffer(handle.read(), dtype=np.uint8)
    except FileNotFoundError:
        raise FrameError(f"frame {frame_id}: {what} {display_name(str(path))} is missing") \
            from None
    except (OSError, ValueError) as exc:
        raise FrameError(f"frame {frame_id}: {what} {display_name(str(path))} is unreadable "
                         f"({getattr(exc, 'strerror', None) or exc})") from None
    if data.size == 0:
        return None
    try:
        return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    except cv2.error:                   # e.g. a header claiming more pixels than OpenCV allows
        return None


def read_color(path: Path, frame_id: str) -> np.ndarray:
    """Read a colour image as RGB uint8, shape (H, W, 3)."""
    image = _decode_image(path, frame_id, "colour image")
    shown = display_name(str(path))
    if image is None:
        raise FrameError(f"frame {frame_id}: colour image {shown} is unreadable or truncated")
    if image.dtype != np.uint8:
        raise FrameError(f"frame {frame_id}: colour image {shown} is {image.dtype}, not 8-bit")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    else:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image


def read_depth(path: Path, frame_id: str, depth_scale: float) -> np.ndarray:
    """Read a uint16 depth PNG as float32 metres, shape (H, W); 0 = no reading."""
    raw = _decode_image(path, frame_id, "depth image")
    shown = display_name(str(path))
    if raw is None:
        raise FrameError(f"frame {frame_id}: depth image {shown} is unreadable or truncated")
    if raw.ndim != 2:
        raise FrameError(f"frame {frame_id}: depth image {shown} has {raw.shape[2]} channels, "
                         "expected one")
    if raw.dtype != np.uint16:
        raise FrameError(f"frame {frame_id}: depth image {shown} is {raw.dtype}, expected uint16")
    return (raw.astype(np.float32) / np.float32(depth_scale)).astype(np.float32)


class DatasetCamera:
    """Reads frames of a recorded dataset (project layout or TUM RGB-D).

    Parameters
    ----------
    root : path
        The dataset folder.

    Raises
    ------
    DatasetError
        When the folder or its camera description is missing or malformed, or
        when it holds no frames.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: no such dataset folder")
        if (self.root / "rgb.txt").is_file() and (self.root / "depth.txt").is_file():
            self.layout = "tum"
            self.info = _tum_camera_info(self.root)
            self._pairs, self._timestamps = _tum_pairs(self.root)
        else:
            self.layout = "project"
            self.info = read_camera_json(self.root / "camera.json")
            self._pairs = _project_pairs(self.root)
            self._timestamps = {}
        if not self._pairs:
            raise DatasetError(f"{self.root}: the dataset holds no frames")
        self._cursor = 0

    @property
    def intrinsics(self) -> Intrinsics:
        return self.info.intrinsics

    @property
    def ids(self) -> list[str]:
        """Frame ids in reading order."""
        return list(self._pairs)

    def __len__(self) -> int:
        return len(self._pairs)

    def load(self, frame_id: str) -> RGBDFrame:
        """Read one frame.

        Raises
        ------
        FrameError
            When a file is missing, unreadable, of the wrong type or size.
        """
        color_path, depth_path = self._pairs[frame_id]
        for path in (color_path, depth_path):
            if path is not None and not is_valid_name(path.name):
                raise FrameError(f"frame {frame_id}: the file name {path.parent.name}/"
                                 f"{display_name(path.name)} is not valid UTF-8: rename it")
        if color_path is None:
            raise FrameError(f"frame {frame_id}: no colour image")
        if depth_path is None:
            raise FrameError(f"frame {frame_id}: no depth image")
        color = read_color(color_path, frame_id)
        depth = read_depth(depth_path, frame_id, self.info.depth_scale)
        return RGBDFrame(color, depth, self.info.intrinsics,
                         self._timestamps.get(frame_id, 0.0), frame_id)

    def read(self) -> RGBDFrame:
        """The next frame in order (the :class:`~drivers.frames.Camera` protocol)."""
        if self._cursor >= len(self._pairs):
            raise DatasetError(f"{self.root}: no more frames")
        frame_id = self.ids[self._cursor]
        self._cursor += 1
        return self.load(frame_id)

    def close(self) -> None:
        pass


def _project_pairs(root: Path) -> dict[str, tuple[Path | None, Path | None]]:
    color_dir, depth_dir = root / "color", root / "depth"
    if not color_dir.is_dir() and not depth_dir.is_dir():
        raise DatasetError(f"{root}: neither color/ nor depth/ exists")
    # Hidden files are temporary files of an interrupted writer. Frame ids are the
    # names' printable forms (display_name), so that a name that is not UTF-8 is one
    # frame that load() refuses, not a string that breaks printing or JSON.
    colors: dict[str, Path] = {}
    for p in sorted(color_dir.glob("[!.]*")) if color_dir.is_dir() else []:
        if p.suffix.lower() in COLOR_SUFFIXES:
            frame_id = display_name(p.stem)
            if frame_id in colors:
                raise DatasetError(f"{display_name(str(color_dir))}: "
                                   f"{display_name(colors[frame_id].name)} and "
                                   f"{display_name(p.name)} are both frame {frame_id}")
            colors[frame_id] = p
    depths = {display_name(p.stem): p for p in sorted(depth_dir.glob("[!.]*.png"))} \
        if depth_dir.is_dir() else {}
    return {i: (colors.get(i), depths.get(i)) for i in sorted(set(colors) | set(depths))}


def _read_tum_list(path: Path) -> list[tuple[float, str]]:
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: unreadable ({exc})") from None
    entries = []
    for number, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            stamp = float(parts[0])
            if not math.isfinite(stamp):
                raise ValueError(stamp)
            entries.append((stamp, parts[1]))
        except (ValueError, IndexError):
            raise DatasetError(f"{path}:{number}: expected 'timestamp filename' with a finite "
                               f"timestamp") from None
    return entries


def _tum_pairs(root: Path):
    """Associate every colour image with the depth image nearest in time."""
    rgb = _read_tum_list(root / "rgb.txt")
    depth = _read_tum_list(root / "depth.txt")
    if not depth:
        return {}, {}
    depth_times = np.array([t for t, _ in depth])
    pairs, stamps = {}, {}
    for t, name in rgb:
        nearest = int(np.argmin(np.abs(depth_times - t)))
        if abs(depth_times[nearest] - t) > TUM_MAX_TIME_DIFFERENCE_S:
            continue
        frame_id = f"{t:.6f}"
        if frame_id in pairs:
            raise DatasetError(f"{root / 'rgb.txt'}: time stamp {frame_id} appears twice")
        pairs[frame_id] = (root / name, root / depth[nearest][1])
        stamps[frame_id] = t
    return pairs, stamps


def _tum_camera_info(root: Path) -> CameraInfo:
    if (root / "camera.json").is_file():
        return read_camera_json(root / "camera.json")
    fx, fy, cx, cy = next((v for k, v in TUM_INTRINSICS.items() if k in root.name),
                          TUM_DEFAULT_INTRINSICS)
    return CameraInfo(Intrinsics(fx, fy, cx, cy, 640, 480), TUM_DEPTH_SCALE)


class DatasetWriter:
    """Writes frames in the project's dataset layout, each file atomically.

    Parameters
    ----------
    root : path
        Dataset folder (created).
    intrinsics : Intrinsics
        Colour intrinsics of every frame.
    depth_scale : float
        Depth units per metre in the written PNGs (1000 = millimetres).
    owner : OwnedFolder, optional
        The manifest the files are listed in (a run's folder holding the dataset);
        by default ``root``'s own. A file of the layout that lies there already and
        is not in the manifest is never replaced (:class:`ForeignFileError`).
    """

    def __init__(self, root: str | os.PathLike, intrinsics: Intrinsics,
                 depth_scale: float = 1000.0, owner: OwnedFolder | None = None) -> None:
        self.root = Path(root)
        self.owner = owner or OwnedFolder(self.root)
        self.info = CameraInfo(intrinsics, float(depth_scale))
        self.owner.write_json(self.root / "camera.json", self.info.to_json(), indent=2)

    def write(self, frame: RGBDFrame) -> None:
        """Write ``frame`` as ``color/ID.png`` and ``depth/ID.png``."""
        if frame.intrinsics != self.info.intrinsics:
            raise FrameError(f"frame {frame.id}: intrinsics differ from the dataset's")
        depth_units = np.nan_to_num(frame.depth, nan=0.0) * self.info.depth_scale
        depth_units = np.clip(np.round(depth_units), 0, np.iinfo(np.uint16).max)
        ok_d, depth_png = cv2.imencode(".png", depth_units.astype(np.uint16))
        ok_c, color_png = cv2.imencode(".png", cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
        if not (ok_c and ok_d):
            raise FrameError(f"frame {frame.id}: PNG encoding failed")
        self.owner.write(self.root / "depth" / f"{frame.id}.png", depth_png.tobytes())
        self.owner.write(self.root / "color" / f"{frame.id}.png", color_png.tobytes())
