"""``pointgrasp synth``: a synthetic tabletop dataset with its ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path

from pointgrasp.cli import options, output

NAME = "synth"
HELP = "generate a synthetic tabletop dataset with ground truth"
DESCRIPTION = """Render random tables with boxes and cylinders through an Astra-like depth
model; writes the dataset layout plus truth.json."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``synth``; :func:`run` runs it."""
    parser.add_argument("out", help="dataset folder to write")
    parser.add_argument("--frames", type=options.positive_int, default=4)
    parser.add_argument("--objects", type=options.positive_int, default=4)
    options.add_seed(parser)
    options.add_json(parser)


def run(args: argparse.Namespace) -> int:
    """Write the frames (frame ``i`` seeded by ``[seed, i]``) and truth.json."""
    import numpy as np

    from drivers.dataset import DatasetWriter
    from drivers.synthetic import ASTRA_INTRINSICS, random_tabletop, render

    out = Path(args.out)
    writer = DatasetWriter(out, ASTRA_INTRINSICS, depth_scale=1000.0)
    truth = {}
    for index in output.progress_bar(range(args.frames), desc="synth"):
        rng = np.random.default_rng([args.seed, index])
        scene = random_tabletop(rng, n_objects=args.objects)
        frame_id = f"{index:06d}"
        writer.write(render(scene, rng=rng, frame_id=frame_id))
        truth[frame_id] = scene.truth()
    writer.owner.write_json(out / "truth.json", {"frames": truth})
    if args.json:
        output.print_json({"dataset": str(out), "frames": args.frames})
    else:
        print(f"wrote {args.frames} frames to {out}")
    return options.EXIT_OK
