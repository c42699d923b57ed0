"""``pointgrasp calibrate-camera``: the lens's intrinsics and distortion from board photos."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from pointgrasp.cli import options, output
from pointgrasp.errors import UsageError

NAME = "calibrate-camera"
HELP = "calibrate the camera's lens from photos of a ChArUco board or a chessboard"
DESCRIPTION = """Find the board's corners in each image (OpenCV's CharucoDetector, or
findChessboardCornersSB), fit fx fy cx cy and the distortion k1 k2 p1 p2 k3
(calibrateCameraExtended), drop the views whose re-projection error stands out (beyond
the median plus 3 scaled MADs, one at a time) and warn when the views do not cover the
image or tilt enough. COLSxROWS counts squares (5x7 has 4x6 inner corners). With --out
it writes camera.json (the dataset contract, with "distortion"); its depth_scale is kept
from the camera.json already there, else 1000 (depth PNGs in millimetres)."""

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
IMAGE_SUBFOLDERS = ("color", "images")    # a dataset's, and a common photo set's
DEFAULT_DEPTH_SCALE = 1000.0        # depth units per metre: millimetres


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``calibrate-camera``; :func:`run` runs it."""
    parser.add_argument("images", nargs="+", metavar="IMAGES",
                        help="image files, or folders of them (.png, .jpg, ...; a folder "
                             "without any: its color/ or images/ folder, as in a dataset)")
    board = parser.add_mutually_exclusive_group(required=True)
    board.add_argument("--charuco", metavar="COLSxROWS", help="ChArUco board: squares")
    board.add_argument("--chessboard", metavar="COLSxROWS", help="chessboard: squares")
    parser.add_argument("--square", type=options.positive_float, required=True, metavar="M",
                        help="side of a square, m")
    parser.add_argument("--marker", type=options.positive_float, metavar="M",
                        help="ChArUco: side of a marker, m")
    parser.add_argument("--dictionary", metavar="NAME",
                        help="ChArUco: OpenCV ArUco dictionary, e.g. DICT_6X6_250")
    parser.add_argument("--out", metavar="FILE",
                        help="write camera.json here (a folder: FOLDER/camera.json); "
                             "depth_scale from the file already there, else 1000 (mm)")
    options.add_json(parser, "print one JSON document")


def run(args: argparse.Namespace) -> int:
    """Calibrate; exit 2 (one line) on bad input or too few usable views."""
    from calibration.lens import calibrate_lens, detect_views

    spec = board_spec(args)
    images = read_images(image_paths(args.images))
    detection = detect_views(images, spec)
    result = calibrate_lens(detection.views, detection.image_size)
    document = {**result.to_dict(), "legacy_pattern": detection.legacy,
                "skipped": [{"image": name, "reason": why} for name, why in detection.skipped]}
    if args.out:
        out = write_camera_json(Path(args.out), result)
        document["out"] = str(out)
    for warning in result.warnings:
        print(f"pointgrasp: warning: {warning}", file=sys.stderr)
    if args.json:
        output.print_json(document)
    else:
        _print_summary(document)
    return options.EXIT_OK


def board_spec(args: argparse.Namespace):
    """The :class:`~calibration.lens.BoardSpec` of ``--charuco`` or ``--chessboard``."""
    from calibration.lens import BoardSpec, BoardSpecError, parse_grid

    option, text = (("--charuco", args.charuco) if args.charuco is not None
                    else ("--chessboard", getattr(args, "chessboard", None)))
    if option == "--charuco" and (args.marker is None or args.dictionary is None):
        raise UsageError("--charuco needs --marker and --dictionary")
    if option == "--chessboard" and (args.marker is not None or args.dictionary is not None):
        raise UsageError("--marker and --dictionary are for --charuco, not --chessboard")
    try:
        cols, rows = parse_grid(text)
    except BoardSpecError as exc:
        raise UsageError(f"{option} {text}: {exc}") from None
    try:
        return BoardSpec(cols, rows, args.square, args.marker, args.dictionary)
    except BoardSpecError as exc:
        raise UsageError(str(exc)) from None


def _natural_key(path: Path):
    """Sort ``2.png`` before ``10.png``."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", str(path))]


def _folder_images(folder: Path) -> list[Path]:
    """The folder's images in natural order, else those of its ``color/`` (a dataset) or
    ``images/`` folder."""
    for candidate in (folder, *(folder / name for name in IMAGE_SUBFOLDERS)):
        if not candidate.is_dir():
            continue
        found = sorted((p for p in candidate.iterdir()
                        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES),
                       key=_natural_key)
        if found:
            return found
    return []


def image_paths(arguments: list[str]) -> list[Path]:
    """The image files named, folders expanded to their images in natural order (a
    folder without images: those of its ``color/`` or ``images/`` folder)."""
    paths = []
    for argument in arguments:
        path = Path(argument)
        if path.is_dir():
            found = _folder_images(path)
            if not found:
                raise UsageError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) in it "
                                 f"or in its {' or '.join(IMAGE_SUBFOLDERS)} folder")
            paths.extend(found)
        elif path.is_file():
            paths.append(path)
        else:
            raise UsageError(f"{path}: no such file or folder")
    return paths


def read_images(paths: list[Path]) -> list[tuple[str, object]]:
    """Each image as ``(name, grey uint8 array)``; an unreadable one is bad input."""
    import cv2
    import numpy as np

    images = []
    for path in paths:
        data = np.fromfile(path, dtype=np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
        if image is None:
            raise UsageError(f"{path}: not a readable image")
        images.append((str(path), image))
    return images


def write_camera_json(out: Path, result) -> Path:
    """Write the camera.json contract at ``out`` (or ``out/camera.json`` for a folder),
    keeping the depth_scale of the camera.json already there; returns its path."""
    from drivers.dataset import read_camera_json
    from drivers.files import write_json

    if out.is_dir():
        out = out / "camera.json"
    depth_scale = (read_camera_json(out).depth_scale if out.exists()
                   else DEFAULT_DEPTH_SCALE)
    document = {"width": result.width, "height": result.height, "fx": result.fx,
                "fy": result.fy, "cx": result.cx, "cy": result.cy,
                "depth_scale": depth_scale, "distortion": list(result.distortion)}
    write_json(out, document, indent=2)
    return out


def _print_summary(document: dict) -> None:
    std = document["std"]
    print(f"camera {document['width']}x{document['height']} px: "
          + ", ".join(f"{k} {document[k]:.2f} +-{std[k]:.2f}" for k in ("fx", "fy", "cx", "cy"))
          + " px")
    print("distortion " + " ".join(
        f"{k} {v:+.5f} +-{std[k]:.5f}"
        for k, v in zip(("k1", "k2", "p1", "p2", "k3"), document["distortion"], strict=True)))
    print(f"RMS {document['rms_px']:.3f} px over {document['views_used']} views "
          f"({document['views_rejected']} rejected); coverage "
          f"{100 * document['coverage']:.0f} %, tilts up to "
          f"{document['tilt_spread_deg']:.0f} degrees apart")
    for view in document["views"]:
        if not view["used"]:
            print(f"{view['image']}: rejected: {view['reason']}")
    for view in document["skipped"]:
        print(f"{view['image']}: skipped: {view['reason']}")
    if "out" in document:
        print(f"wrote {document['out']}")
