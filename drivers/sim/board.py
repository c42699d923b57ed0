"""A ChArUco board held in front of the simulated rig's camera, for lens calibration.

:func:`record_board` records ``frames`` views of the board at random poses (tilted
up to :data:`MAX_TILT_DEG`, spread over the image) through the camera the seed draws
(:meth:`RigErrors.for_seed <drivers.sim.profile.RigErrors.for_seed>`: the camera that
``calibrate``, ``record`` and ``run`` with that seed have), so that
``calibrate-camera`` on them recovers its true intrinsics and distortion.

A view is rendered as the camera would see it: OpenCV's board image (``generateImage``)
is warped by the pose's homography into the padded pinhole render of the true focal
length (supersampled, then averaged down: the pixels integrate the print), the
board's plane gives the depth, and :class:`~drivers.sim.camera.SimCamera`'s sensor
model does the rest (principal offset, lens distortion, depth errors and noise, blur
and colour noise). ``truth.json`` is that of :mod:`drivers.sim.record` (``camera``,
``errors``) with ``board`` (its parameters) and each frame's ``T_cam_board`` (4 x 4,
m): board points to the camera frame, in OpenCV's board frame (origin at the outer
corner of the first square, x along the columns, y along the rows, z into the board).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from drivers.dataset import DatasetWriter
from drivers.errors import DriverError
from drivers.frames import Intrinsics
from drivers.rigs import RigSpec
from drivers.sim.camera import LensWarp, SimCamera, true_intrinsics
from drivers.sim.profile import ErrorProfile, RigErrors
from drivers.sim.record import camera_truth

MAX_TILT_DEG = 40.0          # the board's largest tilt against the image plane
MAX_ROLL_DEG = 25.0          # its largest turn about the camera's axis
SIZE_RANGE = (0.45, 0.8)     # the board's extent in the image, fraction of the image's
CENTRE_RANGE = (0.15, 0.85)  # where its centre is, fractions of the image's width and height
MIN_SEEN = 0.6               # of its inner corners in the image
EDGE_PX = 4                  # ... this far inside it
POSE_TRIES = 200
TEXTURE_SQUARE_PX = 96       # texture pixels per square
MARGIN_SQUARES = 0.5         # the print's white margin around the squares
SUPERSAMPLE = 4              # render samples per pixel and axis
INK, PAPER, BACKGROUND = 35, 215, 105      # 8-bit levels of the lit print and the room
BOARD_STREAM = 0xB0A7D       # the views' entropy next to the seed (not the rig's streams)


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board: ``cols`` x ``rows`` squares of ``square`` m, markers of
    ``marker`` m from OpenCV's ``dictionary`` (e.g. ``"DICT_6X6_250"``)."""

    cols: int
    rows: int
    square: float
    marker: float
    dictionary: str

    def board(self):
        """The ``cv2.aruco.CharucoBoard`` (OpenCV's current pattern)."""
        value = getattr(cv2.aruco, self.dictionary, None)
        if not self.dictionary.startswith("DICT_") or not isinstance(value, int):
            raise DriverError(f"unknown ArUco dictionary {self.dictionary!r}")
        if not 0 < self.marker < self.square:
            raise DriverError(f"the marker ({self.marker} m) must be smaller than the square "
                              f"({self.square} m)")
        board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square, self.marker,
                                       cv2.aruco.getPredefinedDictionary(value))
        board.setLegacyPattern(False)
        return board

    @property
    def extent(self) -> tuple[float, float]:
        """Width and height of the squares (m)."""
        return self.cols * self.square, self.rows * self.square


class BoardScene:
    """The board in front of the camera: what :class:`SimCamera` renders through.

    ``pose`` (``T_cam_board``, 4 x 4) is where the board is; set it before each read.
    """

    def __init__(self, rig: RigSpec, spec: CharucoSpec, seed: int,
                 profile: ErrorProfile, noise_rng: np.random.Generator):
        self.rig, self.spec, self.seed, self.profile = rig, spec, seed, profile
        self.errors = RigErrors.for_seed(profile, seed)
        self.lock = threading.RLock()
        self.time_s = 0.0
        self.noise_rng = noise_rng
        self.warp = LensWarp(self.true_intrinsics(), self.errors.principal_offset_px,
                             profile.principal_point_error_px)
        self.pose = np.eye(4)
        margin = round(MARGIN_SQUARES * TEXTURE_SQUARE_PX)
        size = (spec.cols * TEXTURE_SQUARE_PX + 2 * margin,
                spec.rows * TEXTURE_SQUARE_PX + 2 * margin)
        image = spec.board().generateImage(size, marginSize=margin, borderBits=1)
        self.texture = (INK + image.astype(np.float32) * ((PAPER - INK) / 255.0)).astype(
            np.uint8)
        # Texture index (a, b) -> board point (m): pixel centres at a + 0.5 from its edge.
        s = spec.square / TEXTURE_SQUARE_PX
        self._board_from_texture = np.array([[s, 0.0, (0.5 - margin) * s],
                                             [0.0, s, (0.5 - margin) * s], [0.0, 0.0, 1.0]])
        self.camera = SimCamera(self)

    def true_intrinsics(self) -> Intrinsics:
        return true_intrinsics(self.rig, self.errors)

    def pinhole(self) -> Intrinsics:
        """The padded render's pinhole intrinsics (true focal length, centred)."""
        k = self.true_intrinsics()
        width, height = self.warp.render_size
        return Intrinsics(k.fx, k.fy, (width - 1) / 2, (height - 1) / 2, width, height)

    def render(self) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free colour and depth of the board at :attr:`pose`, padded."""
        k = self.pinhole()
        R, t = self.pose[:3, :3], self.pose[:3, 3]
        image_from_board = k.K @ np.column_stack([R[:, 0], R[:, 1], t])
        homography = image_from_board @ self._board_from_texture
        # Supersampled index U covers u = (U + 0.5) / S - 0.5 of the render.
        S = SUPERSAMPLE
        fine = np.array([[S, 0.0, S / 2 - 0.5], [0.0, S, S / 2 - 0.5], [0.0, 0.0, 1.0]])
        grey = cv2.warpPerspective(self.texture, fine @ homography, (k.width * S, k.height * S),
                                   flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                   borderValue=BACKGROUND)
        grey = cv2.resize(grey, (k.width, k.height), interpolation=cv2.INTER_AREA)
        inside = cv2.warpPerspective(np.ones(self.texture.shape, np.uint8), homography,
                                     (k.width, k.height), flags=cv2.INTER_NEAREST)
        # Depth along the optical axis where each pixel's ray meets the board's plane.
        normal = R[:, 2]
        u, v = np.meshgrid(np.arange(k.width), np.arange(k.height))
        facing = normal[0] * (u - k.cx) / k.fx + normal[1] * (v - k.cy) / k.fy + normal[2]
        depth = np.where(inside > 0, (normal @ t) / facing, 0.0).astype(np.float32)
        return np.repeat(grey[..., None], 3, axis=2), depth

    def close(self) -> None:
        """Nothing to free: the board needs no renderer."""


def _rotation(rng: np.random.Generator) -> np.ndarray:
    """A tilt about an axis in the image plane, after a turn about the optical axis."""
    axis_angle = rng.uniform(0.0, 2 * np.pi)
    tilt = math.radians(rng.uniform(0.0, MAX_TILT_DEG))
    roll = math.radians(rng.uniform(-MAX_ROLL_DEG, MAX_ROLL_DEG))
    axis = np.array([math.cos(axis_angle), math.sin(axis_angle), 0.0])
    return (Rotation.from_rotvec(tilt * axis) * Rotation.from_rotvec([0.0, 0.0, roll])
            ).as_matrix()


def board_pose(rng: np.random.Generator, spec: CharucoSpec, k: Intrinsics) -> np.ndarray:
    """A random ``T_cam_board`` (4 x 4, m) that shows at least :data:`MIN_SEEN` of the
    board's inner corners to the true camera ``k`` (distortion included): the board a
    random size, anywhere in the image and partly beyond its edges, as a person waving
    it about would hold it, so that a set of views reaches the image's corners."""
    width, height = spec.extent
    inner = np.array([[i * spec.square, j * spec.square, 0.0] for j in range(1, spec.rows)
                      for i in range(1, spec.cols)])
    centre = np.array([width / 2, height / 2, 0.0])
    size = np.array([k.width, k.height])
    for _ in range(POSE_TRIES):
        R = _rotation(rng)
        extent = rng.uniform(*SIZE_RANGE)
        distance = k.fx * max(width / (extent * k.width), height / (extent * k.height))
        x, y = k.undistort(rng.uniform(CENTRE_RANGE[0] * size, CENTRE_RANGE[1] * size)[None])[0]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = distance * np.array([x, y, 1.0]) - R @ centre
        seen = inner @ R.T + T[:3, 3]
        if np.any(seen[:, 2] <= 0.05):
            continue
        pixels = k.project(seen)
        inside = np.all((pixels >= EDGE_PX) & (pixels <= size - 1 - EDGE_PX), axis=1)
        if np.mean(inside) >= MIN_SEEN:
            return T
    raise DriverError(f"no pose of the {spec.cols}x{spec.rows} board shows it to the camera")


def board_views(rig: RigSpec, seed: int, frames: int, spec: CharucoSpec,
                profile: ErrorProfile | str = "realistic"):
    """``frames`` views of the board held before the camera of ``seed``'s rig.

    Yields
    ------
    frame : RGBDFrame
        As the camera saw it (nominal intrinsics, ids ``000000``, ...).
    T_cam_board : ndarray, shape (4, 4)
        Where the board was (m).
    scene : BoardScene
        Its true camera and errors.
    """
    profile = ErrorProfile.named(profile) if isinstance(profile, str) else profile
    pose_seed, noise_seed = np.random.SeedSequence([seed, BOARD_STREAM]).spawn(2)
    scene = BoardScene(rig, spec, seed, profile, np.random.default_rng(noise_seed))
    rng = np.random.default_rng(pose_seed)
    for index in range(frames):
        scene.pose = board_pose(rng, spec, scene.true_intrinsics())
        frame = replace(scene.camera.read(), id=f"{index:06d}")
        yield frame, scene.pose.copy(), scene
        scene.time_s += 1.0


def record_board(out: Path, rig: RigSpec, seed: int, frames: int, spec: CharucoSpec,
                 profile: ErrorProfile | str = "realistic",
                 progress: Callable[[int], None] | None = None) -> dict:
    """Record ``frames`` views of the board into the dataset folder ``out``.

    Writes ``out/camera.json`` (the nominal intrinsics), ``color/``, ``depth/`` and
    ``out/truth.json`` (the module's docstring says what it holds; rewritten after
    every frame).

    Returns
    -------
    dict
        The contents of ``truth.json``.
    """
    out = Path(out)
    truth: dict[str, dict] = {}
    document: dict = {}
    writer = None
    for frame, T_cam_board, scene in board_views(rig, seed, frames, spec, profile):
        if writer is None:
            writer = DatasetWriter(out, frame.intrinsics, depth_scale=1000.0)
            document = {"rig": rig.name, "seed": seed,
                        "camera": camera_truth(scene.true_intrinsics()),
                        "errors": scene.errors.to_dict(), "board": asdict(spec),
                        "frames": truth}
        writer.write(frame)
        truth[frame.id] = {"T_cam_board": T_cam_board.tolist()}
        writer.owner.write_json(out / "truth.json", document)
        if progress is not None:
            progress(1)
    return document
