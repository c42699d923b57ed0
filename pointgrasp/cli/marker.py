"""``pointgrasp marker``: ArUco markers measured with depth fusion in a dataset."""

from __future__ import annotations

import argparse
from pathlib import Path

from pointgrasp.cli import options, output

NAME = "marker"
HELP = "measure ArUco markers with depth fusion in a dataset"
DESCRIPTION = """ArUco pose (IPPE_SQUARE, two-fold ambiguity resolved by depth), depth
around the centre, and their fusion (paper 002, eqs 1-2). Positions in the camera frame,
metres."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``marker``; :func:`run` runs it."""
    parser.add_argument("dataset", help="dataset folder")
    options.add_marker_options(parser)
    parser.add_argument("--id", type=int, default=None, help="only this marker id")
    parser.add_argument("--overlay", metavar="DIR", help="write an overlay PNG per frame")
    parser.add_argument("--calibration", metavar="FILE",
                        help="a calibration file (pointgrasp calibrate or calibrate-camera): "
                             "take out the depth bend and scale it measured, use its "
                             "intrinsics and distortion when it holds a lens")
    options.add_json(parser, "print one JSON document")


def run(args: argparse.Namespace) -> int:
    """Measure every frame; exit 2 when some frame was skipped (the others are reported)."""
    from drivers.dataset import DatasetCamera
    from drivers.errors import DriverError
    from pointgrasp.errors import PointgraspError
    from pointgrasp.markers.detection import MarkerDetector
    from pointgrasp.markers.overlay import draw_markers
    from pointgrasp.perception.overlay import write_image
    from pointgrasp.tasks.camera_correction import load_correction

    camera = DatasetCamera(args.dataset)
    correction = load_correction(args.calibration, camera.intrinsics)
    detector = MarkerDetector(args.dictionary, args.size, refine=args.refine,
                              noise=correction.noise())
    if args.overlay:
        Path(args.overlay).mkdir(parents=True, exist_ok=True)
    frames, failures = [], 0
    for frame_id in output.progress_bar(camera.ids, desc="marker"):
        try:
            frame = correction.apply(camera.load(frame_id))
            found = detector.measure(frame)
        except (DriverError, PointgraspError) as exc:   # one bad frame; the others go on
            failures += 1
            output.print_skipped(frame_id, exc)
            continue
        if args.overlay:
            write_image(Path(args.overlay) / f"{frame_id}.png", draw_markers(frame, found))
        markers = [m.to_dict() for m in found.markers.values()
                   if args.id is None or m.id == args.id]
        rejected = [{"id": i, "reason": r} for i, r in found.rejected
                    if args.id is None or i == args.id]
        frames.append({"id": frame_id, "markers": markers, "rejected": rejected})
        if not args.json:
            _print_frame(frame_id, markers, rejected)
    if args.json:
        output.print_json({"frames": frames})
    return options.EXIT_BAD_INPUT if failures else options.EXIT_OK


def _print_frame(frame_id: str, markers: list[dict], rejected: list[dict]) -> None:
    """A line per measured marker (camera frame, m) and per rejected one, or "no marker"."""
    for m in markers:
        x, y, z = m["position"]
        depth = "no depth" if m["depth_z"] is None else f"depth {m['depth_z']:.3f}"
        print(f"frame {frame_id}: marker {m['id']} at ({x:+.4f}, {y:+.4f}, {z:.4f}) m "
              f"+-{1000 * m['sigma'][2]:.1f} mm in z, {m['status']} (ArUco z "
              f"{m['position_rgb'][2]:.4f}, {depth})")
    for r in rejected:
        print(f"frame {frame_id}: marker {r['id']} rejected: {r['reason']}")
    if not markers and not rejected:
        print(f"frame {frame_id}: no marker")
