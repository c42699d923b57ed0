"""Calibration files: the result, the measurements it came from, the rig and camera it
belongs to, and a quality report; versioned JSON, written atomically.

A file of another rig or camera, or of a newer format, is refused with a message
that says to recalibrate (or upgrade), never silently used.

This module holds, for its one file, the rules that ``drivers/documents.py`` holds for
the drivers' files (the layers keep ``calibration`` from importing ``drivers``): the
same limits on the parsed tree (:func:`parse_document`: nesting, integer size, valid
Unicode; NaN allowed, as it stands for unknown values), then a check of the few
fields it reads, each refusal one line of :class:`CalibrationFileError`.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "pointgrasp-calibration"
VERSION = 1


class CalibrationFileError(ValueError):
    """A calibration file is unreadable, of another rig or camera, or of a newer format."""


def _plain(value):
    """JSON-ready copy: arrays to lists, numpy scalars to floats."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


# The limits of drivers/documents.py (see the module's docstring). A calibration file
# nests 5 levels deep.
MAX_DEPTH = 64
MAX_INTEGER_BITS = 64
_MAX_INTEGER_TEXT = 40          # int() of thousands of digits raises ValueError


def _bounded_int(text: str) -> int:
    if len(text) > _MAX_INTEGER_TEXT:
        raise ValueError(f"an integer of {len(text)} digits does not fit in "
                         f"{MAX_INTEGER_BITS} bits")
    value = int(text)
    if value.bit_length() > MAX_INTEGER_BITS - 1:
        raise ValueError(f"an integer does not fit in {MAX_INTEGER_BITS} bits")
    return value


def parse_document(data: bytes) -> object:
    """Parse a calibration file's bytes (UTF-8 JSON) into a plain tree.

    NaN stands for unknown values (``json.dumps`` writes it). Nesting deeper than
    :data:`MAX_DEPTH` (which would exhaust the parser's recursion, or that of whoever
    walks the result), over-long integers and strings that are not valid Unicode are
    refused.

    Raises
    ------
    ValueError
        With a one-line reason.
    """
    try:
        document = json.loads(data.decode("utf-8-sig"), parse_int=_bounded_int)
    except RecursionError:
        raise ValueError(f"nested deeper than {MAX_DEPTH} levels") from None
    except UnicodeDecodeError as error:
        raise ValueError(f"not UTF-8 text ({error.reason} at byte {error.start})") from None
    pending = [(document, 0)]            # iterative: the depth is what is being checked
    while pending:
        value, depth = pending.pop()
        if isinstance(value, dict | list):
            if depth >= MAX_DEPTH:
                raise ValueError(f"nested deeper than {MAX_DEPTH} levels")
            children = [*value, *value.values()] if isinstance(value, dict) else value
            pending.extend((child, depth + 1) for child in children)
        elif isinstance(value, str):
            try:
                value.encode("utf-8")
            except UnicodeEncodeError:
                raise ValueError("a string is not valid Unicode (a lone surrogate)") from None
    return document


@dataclass
class CalibrationRecord:
    """Everything a calibration file holds.

    Attributes
    ----------
    rig : str
        The rig's name (from its rig file).
    camera : dict
        Intrinsics (``width height fx fy cx cy``) and the camera's model or serial.
    method : str
    result : dict
        The method's result (e.g. ``z_axis`` and ``point`` in the camera frame, m).
    measurements : dict
        The data it came from (arrays as lists), so it can be recomputed or audited.
    quality : dict
        Residuals and the predicted positioning error over the workspace.
    created : float
        Unix time.
    """

    rig: str
    camera: dict
    method: str
    result: dict
    measurements: dict = field(default_factory=dict)
    quality: dict = field(default_factory=dict)
    created: float = field(default_factory=time.time)

    def to_dict(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "rig": self.rig, "camera": self.camera,
                "method": self.method, "created": self.created, "result": _plain(self.result),
                "quality": _plain(self.quality), "measurements": _plain(self.measurements)}


def write_calibration(path: str | Path, record: CalibrationRecord) -> Path:
    """Write ``record`` to ``path`` atomically (a temporary file, fsync, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = (json.dumps(record.to_dict(), indent=1) + "\n").encode()
    # Named as drivers.files.write_atomically names its own, so that a run folder's
    # clean-up knows a leftover of a killed write for what it is.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_calibration(path: str | Path, rig: str | None = None,
                     camera: dict | None = None) -> CalibrationRecord:
    """Read a calibration file, checking it belongs to ``rig`` and ``camera`` when given.

    Raises
    ------
    CalibrationFileError
        Unreadable, not a calibration, a newer format, another rig, or other intrinsics.
    """
    path = Path(path)
    try:
        data = parse_document(path.read_bytes())
    except FileNotFoundError:
        raise CalibrationFileError(f"{path}: no such calibration file: run `pointgrasp "
                                   f"calibrate` first") from None
    except (OSError, ValueError) as error:
        reason = getattr(error, "strerror", None) or str(error).splitlines()[0]
        raise CalibrationFileError(f"{path}: not a readable calibration file "
                                   f"({reason})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CalibrationFileError(f"{path}: not a pointgrasp calibration file")
    version = data.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version > VERSION:
        raise CalibrationFileError(f"{path}: calibration format {version!r} is newer than this "
                                   f"pointgrasp reads ({VERSION}): upgrade, or recalibrate")
    try:
        record = CalibrationRecord(data["rig"], data["camera"], data["method"], data["result"],
                                   data.get("measurements", {}), data.get("quality", {}),
                                   float(data["created"]))
    except (KeyError, TypeError, ValueError) as error:
        raise CalibrationFileError(f"{path}: incomplete calibration file ({error})") from None
    if not (isinstance(record.camera, dict) and isinstance(record.result, dict)
            and isinstance(record.measurements, dict) and isinstance(record.quality, dict)):
        raise CalibrationFileError(f"{path}: malformed calibration file (camera, result, "
                                   f"measurements and quality must be objects)")
    if rig is not None and record.rig != rig:
        raise CalibrationFileError(f"{path}: this calibration belongs to rig {record.rig!r}, not "
                                   f"{rig!r}: recalibrate (calibrate --force replaces it)")
    if camera is not None:
        for key in ("width", "height", "fx", "fy", "cx", "cy"):
            stored = record.camera.get(key)
            if not isinstance(stored, int | float) or isinstance(stored, bool):
                raise CalibrationFileError(f"{path}: malformed calibration file (camera {key} "
                                           f"is {stored!r})")
            if key in camera and not np.isclose(stored, camera[key], rtol=1e-6):
                raise CalibrationFileError(f"{path}: made with another camera ({key} "
                                           f"{record.camera.get(key)} != {camera[key]}): "
                                           f"recalibrate")
    return record
