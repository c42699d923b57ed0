"""``pointgrasp calibrate``: hand-eye calibration of a rig, kept while it still holds."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pointgrasp.cli import options, output
from pointgrasp.errors import UsageError

NAME = "calibrate"
HELP = "hand-eye calibration of a SCARA rig (the shoulder axis)"
DESCRIPTION = """Move the arm, measure the marker and the supporting plane, fit the
shoulder axis in the camera frame and write a calibration file, with the depth sensor's
bend and scale and the colour lens (--lens FILE from calibrate-camera; the simulated rig
measures its own from board views). An existing file is kept while the supporting plane
has not moved in the camera's view; when it has (the camera was moved), it recalibrates."""
DRIVES_ROBOT = True


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``calibrate``; :func:`run` runs it."""
    options.add_rig_options(parser, "sim, sim:dobot, sim:FILE.yaml (simulated; default sim), or "
                            "vicra, dobot, FILE.yaml (hardware: with --port and --camera)")
    parser.add_argument("--method", choices=("least_squares", "two_step", "three_point"),
                        default="least_squares",
                        help="SCARA: least_squares or two_step; Dobot: least_squares or "
                             "three_point (default least_squares)")
    parser.add_argument("--out", default="out/calibration.json", metavar="FILE")
    parser.add_argument("--force", action="store_true", help="recalibrate even if valid")
    parser.add_argument("--lens", metavar="FILE",
                        help="the camera.json calibrate-camera wrote: calibrate with that lens "
                             "and keep it in the file (the simulated rig measures its own "
                             "from board views)")
    options.add_seed(parser, "simulated rig seed")
    options.add_profile(parser)
    options.add_json(parser)


def run(args: argparse.Namespace) -> int:
    """Keep ``--out`` while it holds (unless ``--force``), else calibrate and write it."""
    from calibration.store import write_calibration
    from pointgrasp.markers.detection import MarkerDetector
    from pointgrasp.tasks.calibrate import calibrate_rig
    from pointgrasp.tasks.lens import read_lens
    from pointgrasp.tasks.rigs import open_rig
    from pointgrasp.tasks.run import json_ready

    with open_rig(args.rig, args.seed, args.profile, port=args.port, camera=args.camera,
                  firmware=args.firmware,
                  baudrate=args.baudrate) as rig:
        spec = rig.spec
        methods = (("least_squares", "two_step") if spec.kind == "scara"
                   else ("least_squares", "three_point"))
        if args.method not in methods:
            raise UsageError(f"--method {args.method}: the {spec.name} rig's methods are "
                             f"{', '.join(methods)}")
        out = Path(args.out)
        reason = _why_recalibrate(args, out, rig)
        if reason is None:
            return options.EXIT_OK
        detector = MarkerDetector(spec.marker.dictionary, spec.marker.size)
        lens = None if args.lens is None else read_lens(args.lens)
        record, summary = calibrate_rig(rig, detector, args.method, args.seed, lens)
        write_calibration(out, record)
    summary = {"calibration": str(out), "status": "calibrated", "reason": reason, **summary}
    if args.json:
        output.print_json(json_ready(summary))
    else:
        truth = ", ".join(f"{k.removeprefix('simulated_')} {v:.3f}" for k, v in summary.items()
                          if k.startswith("simulated_"))
        depth = (f"; depth scale {summary['depth_scale']:.4f} +- "
                 f"{summary['depth_scale_std']:.4f}" if "depth_scale_std" in summary else "")
        lens = summary.get("lens")
        depth += (f"; lens fx {lens['fx']:.1f} fy {lens['fy']:.1f} cx {lens['cx']:.1f} "
                  f"cy {lens['cy']:.1f} px" if lens else "")
        print(f"{out}: {summary['method']} calibration ({reason}){depth}"
              + (f"; on the simulated rig it is {truth}" if truth else ""))
    return options.EXIT_OK


def _why_recalibrate(args: argparse.Namespace, out: Path, rig) -> str | None:
    """Why ``out`` is to be (re)written, or None (said on stdout) when it still holds."""
    from pointgrasp.tasks.calibrate import check_stored

    if not out.exists():
        return "no calibration yet"
    if args.force:
        return "forced"
    # Another rig's file, a newer format or a damaged one is not overwritten unasked.
    stored, reason = check_stored(out, rig)
    if stored is not None:
        print(json.dumps({"calibration": str(out), "status": "valid"}) if args.json
              else f"{out}: still valid (the supporting plane has not moved); "
                   f"--force recalibrates")
        return None
    print(f"pointgrasp: {reason}; recalibrating", file=sys.stderr)
    return reason
