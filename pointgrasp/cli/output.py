"""What the commands share when they print: the progress bar and the JSON document."""

from __future__ import annotations

import json
import sys


def progress_bar(iterable=None, *, desc: str, unit: str = "frame", total: int | None = None):
    """A tqdm bar on stderr, shown only on a terminal (``disable=None``).

    Parameters
    ----------
    iterable : iterable, optional
        What to iterate over; without it, call the bar's ``update`` (as ``progress``).
    desc, unit : str
        The bar's label and the name of one step.
    total : int, optional
        The number of steps, where ``iterable`` does not say.
    """
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, unit=unit, disable=None, file=sys.stderr)


def print_json(document) -> None:
    """Write ``document`` to stdout as one line of JSON."""
    json.dump(document, sys.stdout)
    sys.stdout.write("\n")


def print_skipped(frame_id: str, reason: Exception) -> None:
    """Say on stderr that one frame of a dataset was skipped (the others go on)."""
    print(f"pointgrasp: frame {frame_id} skipped: {reason}", file=sys.stderr)
