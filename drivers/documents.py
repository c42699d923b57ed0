"""Reading the JSON and YAML files a user hands the drivers, without tracebacks.

Python's parsers fail on hostile files in ways no caller expects: ``RecursionError``
on deep nesting, ``ValueError`` past the int/str digit limit, ``datetime`` errors on a
YAML date such as ``2001-13-45``, and YAML aliases can build cycles or structures
far deeper than the text. :func:`parse_json` and :func:`parse_yaml` turn every such
case into :class:`DocumentError` and return only plain trees: nesting at most
:data:`MAX_DEPTH` deep, integers within 64 bits, finite floats (unless allowed),
valid Unicode strings, no cycles.

:class:`Fields` then reads the values of such a tree, checking each one's type and
range; every reader of the drivers' files (rig files, ``camera.json``, registration
files) validates through it, raising its own error with the field's dotted path.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import reprlib
from pathlib import Path
from typing import NoReturn

import numpy as np
import yaml

from drivers.errors import DriverError

MAX_DEPTH = 64                  # nesting; the project's files need fewer than 8 levels
MAX_INTEGER_BITS = 64
_MAX_INTEGER_TEXT = 40          # characters of an integer literal checked before int()
_SHOWN = reprlib.Repr()
_SHOWN.maxstring = _SHOWN.maxother = 40
_SHOWN.maxlevel, _SHOWN.maxlist, _SHOWN.maxdict = 2, 4, 4


class DocumentError(DriverError, ValueError):
    """A JSON or YAML file is unreadable or not a plain document; the message is the reason."""


def shown(value: object) -> str:
    """A short ``repr`` for messages: YAML aliases can make a value of a small file huge."""
    text = _SHOWN.repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _where(labels: list) -> str:
    if not labels:
        return "at the top level"
    text = "".join(f"[{label}]" if isinstance(label, int) else f".{label}" for label in labels)
    text = text.lstrip(".")
    return "at " + (text if len(text) <= 60 else text[:57] + "...")


def _label(key: object) -> object:
    if isinstance(key, str) and key.isprintable() and len(key) <= 40:
        return key
    return shown(key)


def _leaf_fault(value: object, allow_nonfinite: bool) -> str | None:
    """Why a scalar is not acceptable, or None."""
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, int):
        if value.bit_length() > MAX_INTEGER_BITS - 1:
            return f"an integer does not fit in {MAX_INTEGER_BITS} bits"
    elif isinstance(value, float):
        if not allow_nonfinite and not math.isfinite(value):
            return f"a number is {value} (not finite)"
    elif isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            return "a string is not valid Unicode (a lone surrogate)"
    elif not isinstance(value, bytes | datetime.date):
        return f"unexpected {type(value).__name__}"
    return None


def _children(value: object):
    """An iterator of ``(label, child, is_key)`` of a container, or None for a leaf.

    A mapping's keys come first, as leaves without a label of their own.
    """
    if isinstance(value, dict):
        return iter([(None, key, True) for key in value]
                    + [(_label(key), item, False) for key, item in value.items()])
    if isinstance(value, list):
        return iter([(index, item, False) for index, item in enumerate(value)])
    if isinstance(value, set | frozenset):
        return iter([(None, item, True) for item in value])
    return None


class _TreeCheck:
    """One walk of :func:`check_tree`: a stack of the open containers, each as
    ``[container, label, children, height so far]``."""

    def __init__(self, allow_nonfinite: bool) -> None:
        self.allow_nonfinite = allow_nonfinite
        self.heights: dict[int, int] = {}   # id of an inspected container -> its nesting height
        self.active: set[int] = set()       # containers on the current path (a cycle returns here)
        self.stack: list[list] = []

    def where(self, label: object = None) -> str:
        return _where([frame[1] for frame in self.stack[1:]]
                      + ([] if label is None else [label]))

    def leaf(self, value: object, where: str) -> None:
        fault = _leaf_fault(value, self.allow_nonfinite)
        if fault:
            raise DocumentError(f"{fault} {where}")

    def enter(self, value: object, label: object) -> int | None:
        """The height of ``value`` if known at once, else None after pushing it."""
        children = _children(value)
        if children is None:
            self.leaf(value, self.where(label))
            return 0
        identity = id(value)
        if identity in self.active:
            raise DocumentError(f"the document refers to itself {self.where(label)}")
        known = self.heights.get(identity)            # a container adds at least a level
        if len(self.stack) + (known or 1) > MAX_DEPTH:
            raise DocumentError(f"nested deeper than {MAX_DEPTH} levels {self.where(label)}")
        if known is not None:
            return known
        self.active.add(identity)
        self.stack.append([value, label, children, 0])
        return None

    def leave(self) -> None:
        """Close the innermost container, passing its height to the one around it."""
        value, _, _, height = self.stack.pop()
        self.active.discard(id(value))
        self.heights[id(value)] = height + 1
        if self.stack:
            self.stack[-1][3] = max(self.stack[-1][3], height + 1)

    def run(self, document: object) -> None:
        self.enter(document, None)
        while self.stack:
            frame = self.stack[-1]
            child = next(frame[2], None)
            if child is None:
                self.leave()
            elif child[2]:                      # keys are leaves: check them in place
                self.leaf(child[1], "in a key " + self.where())
            else:
                height = self.enter(child[1], child[0])
                if height is not None:
                    frame[3] = max(frame[3], height)


def check_tree(document: object, allow_nonfinite: bool = False) -> object:
    """Return ``document`` if it is a plain tree (see the module's docstring).

    Iterative, and each container is inspected once however many aliases share it,
    so neither a deep nor an alias-multiplied document costs more than its size.

    Raises
    ------
    DocumentError
        Naming the first offending element and where it is.
    """
    _TreeCheck(allow_nonfinite).run(document)
    return document


def _bounded_int(text: str) -> int:
    if len(text) > _MAX_INTEGER_TEXT:           # int() of thousands of digits raises ValueError
        raise DocumentError(f"an integer of {len(text)} digits does not fit in "
                            f"{MAX_INTEGER_BITS} bits")
    return int(text)


def parse_json(text: str | bytes, allow_nonfinite: bool = False) -> object:
    """Parse JSON text (bytes must be UTF-8) into a plain tree.

    ``allow_nonfinite`` accepts ``NaN`` and ``Infinity`` (which Python's ``json.dumps``
    writes for unknown values).

    Raises
    ------
    DocumentError
        Not UTF-8, not JSON, or not a plain tree; the message is one line.
    """
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise DocumentError(f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    try:
        document = json.loads(text, parse_int=_bounded_int)
    except RecursionError:
        raise DocumentError(f"nested deeper than {MAX_DEPTH} levels") from None
    except json.JSONDecodeError as exc:
        raise DocumentError(f"not valid JSON ({exc})") from None
    return check_tree(document, allow_nonfinite)


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's safe loader with a nesting limit (its composer recurses per level) and
    integers checked for length before ``int()``."""

    def compose_node(self, parent, index):
        self._depth = getattr(self, "_depth", 0) + 1
        try:
            if self._depth > MAX_DEPTH:
                mark = self.peek_event().start_mark
                raise DocumentError(f"nested deeper than {MAX_DEPTH} levels (line "
                                    f"{mark.line + 1})")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_yaml_int(self, node):
        value = self.construct_scalar(node)
        if len(value) > _MAX_INTEGER_TEXT:
            raise DocumentError(f"an integer of {len(value)} characters (line "
                                f"{node.start_mark.line + 1}) does not fit in "
                                f"{MAX_INTEGER_BITS} bits")
        return super().construct_yaml_int(node)


_BoundedLoader.add_constructor("tag:yaml.org,2002:int", _BoundedLoader.construct_yaml_int)


def parse_yaml(text: str | bytes, allow_nonfinite: bool = True) -> object:
    """Parse one YAML document (PyYAML's safe subset) into a plain tree.

    Non-finite floats (``.nan``, ``.inf``) are allowed by default, so that a validator
    can name the field that holds one.

    Raises
    ------
    DocumentError
        Not YAML, not a plain tree, or a value PyYAML cannot construct; one line.
    """
    try:
        document = yaml.load(text, Loader=_BoundedLoader)  # noqa: S506 (a SafeLoader)
    except DocumentError:
        raise
    except RecursionError:
        raise DocumentError(f"nested deeper than {MAX_DEPTH} levels") from None
    except yaml.YAMLError as exc:
        raise DocumentError(" ".join(str(exc).split())) from None
    except (ValueError, TypeError, OverflowError) as exc:   # e.g. the date 2001-13-45
        raise DocumentError(f"a value cannot be read ({exc})") from None
    return check_tree(document, allow_nonfinite)


def read_document(path: str | os.PathLike, kind: str = "json",
                  allow_nonfinite: bool | None = None) -> object:
    """Read and parse the JSON or YAML file ``path`` (see :func:`parse_json`).

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist (callers say what to do about it).
    DocumentError
        When it cannot be read or parsed.
    """
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise DocumentError(f"unreadable ({exc.strerror or exc})") from None
    if kind == "yaml":
        return parse_yaml(data, True if allow_nonfinite is None else allow_nonfinite)
    return parse_json(data, bool(allow_nonfinite))


def read_fields(path: str | os.PathLike, error: type[Exception], what: str, *, missing: str,
                unreadable: str) -> Fields:
    """The JSON file ``path`` as :class:`Fields` that refuse with ``error``.

    Parameters
    ----------
    path : path-like
    error : type of Exception
        The reader's own error class.
    what : str
        The document in words, for :class:`Fields`.
    missing, unreadable : str
        What the refusal says after ``"PATH: "`` when the file does not exist, and when it
        cannot be read or parsed (``{reason}`` in it is replaced by why).
    """
    try:
        document = read_document(path)
    except FileNotFoundError:
        raise error(f"{path}: {missing}") from None
    except DocumentError as exc:
        raise error(f"{path}: " + unreadable.format(reason=exc)) from None
    return Fields(document, error, str(path), what)

def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _is_integer(value: object, integral_floats: bool) -> bool:
    if isinstance(value, float):
        return integral_floats and math.isfinite(value) and value == int(value)
    return isinstance(value, int) and not isinstance(value, bool)


_MISSING = object()              # get() without a default
_ABSENT = object()


class Fields:
    """Typed reads of the fields of a parsed document, each refusal one line naming its field.

    Fields are named by dotted paths into nested mappings (``camera.range_mm``); a
    refusal raises ``error("SOURCE: FIELD: reason")``, e.g. ``vicra.yaml:
    joints.z.limits: must be [low, high] with low < high, got [100, 50]``.

    Parameters
    ----------
    document : object
        What :func:`parse_json` or :func:`parse_yaml` returned; must be a mapping.
    error : type of Exception
        The reader's own error (``RigError``, ``DatasetError``, ``CameraError``), so that
        callers catch what they caught before.
    source : str
        The file, as messages start with it.
    what : str
        The document in words, e.g. ``"a rig file"``.
    form : str
        What ``what`` must be: ``"a JSON object"`` or ``"a YAML mapping"``.

    Raises
    ------
    error
        When ``document`` is not a mapping.
    """

    def __init__(self, document: object, error: type[Exception] = DocumentError,
                 source: str = "document", what: str = "the document",
                 form: str = "a JSON object") -> None:
        self.error, self.source, self.what = error, source, what
        if not isinstance(document, dict):
            raise error(f"{source}: {what} must be {form}")
        self.document = document

    def fail(self, key: str, reason: str) -> NoReturn:
        """Refuse the field ``key`` for ``reason``."""
        raise self.error(f"{self.source}: {key}: {reason}")

    def require(self, keys: tuple[str, ...]) -> None:
        """Refuse a document that lacks any of the top-level ``keys``, naming them all."""
        missing = [key for key in keys if key not in self.document]
        if missing:
            raise self.error(f"{self.source}: {self.what} lacks {', '.join(missing)}")

    def only(self, keys: tuple[str, ...]) -> None:
        """Refuse top-level keys other than ``keys`` (a misspelt key would be ignored)."""
        unknown = sorted(str(key) for key in set(self.document) - set(keys))
        if unknown:
            raise self.error(f"{self.source}: unknown keys {', '.join(unknown)} (known: "
                             f"{', '.join(keys)})")

    def has(self, key: str) -> bool:
        """Whether the dotted path ``key`` leads to a value."""
        return self.get(key, _ABSENT) is not _ABSENT

    def get(self, key: str, default: object = _MISSING) -> object:
        """The value at the dotted path ``key``, or ``default`` (refused when not given)."""
        node: object = self.document
        for part in key.split("."):
            if not isinstance(node, dict) or part not in node:
                if default is not _MISSING:
                    return default
                self.fail(key, "missing")
            node = node[part]
        return node

    def number(self, key: str, low: float | None = None, high: float | None = None) -> float:
        """A finite number within ``low``..``high`` (both included)."""
        value = self.get(key)
        if not _is_number(value):
            self.fail(key, f"must be a number, got {shown(value)}")
        if low is not None and value < low:
            self.fail(key, f"must be at least {low:g}, got {shown(value)}")
        if high is not None and value > high:
            self.fail(key, f"must be at most {high:g}, got {shown(value)}")
        return float(value)

    def positive(self, key: str) -> float:
        """A finite number above 0."""
        value = self.number(key)
        if value <= 0:
            self.fail(key, f"must be positive, got {value:g}")
        return value

    def integer(self, key: str, low: int, high: int | None = None,
                integral_floats: bool = False) -> int:
        """An integer within ``low``..``high`` (both included); ``integral_floats`` also
        takes ``640.0`` (what some JSON writers make of an integer)."""
        value = self.get(key)
        if not (_is_integer(value, integral_floats) and value >= low
                and (high is None or value <= high)):
            bounds = f">= {low}" if high is None else f"in {low}..{high}"
            self.fail(key, f"must be an integer {bounds}, got {shown(value)}")
        return int(value)

    def text(self, key: str) -> str:
        """A non-empty string."""
        value = self.get(key)
        if not isinstance(value, str) or not value:
            self.fail(key, f"must be a non-empty string, got {shown(value)}")
        return value

    def choice(self, key: str, options: tuple[str, ...]) -> str:
        """One of ``options``."""
        value = self.get(key)
        if value not in options:
            self.fail(key, f"must be one of {', '.join(options)}, got {shown(value)}")
        return value

    def interval(self, key: str, low: float | None = None) -> tuple[float, float]:
        """``[low, high]`` with low < high, finite, none below ``low``."""
        value = self.get(key)
        if (not isinstance(value, list) or len(value) != 2
                or not all(_is_number(v) for v in value) or value[0] >= value[1]):
            self.fail(key, f"must be [low, high] with low < high, got {shown(value)}")
        if low is not None and value[0] < low:
            self.fail(key, f"must not go below {low:g}, got {shown(value)}")
        return float(value[0]), float(value[1])

    def numbers(self, key: str, length: int, form: str | None = None,
                positive_integers: bool = False) -> tuple:
        """A list of ``length`` finite numbers (or positive integers), as a tuple.

        ``form`` says what the list holds, e.g. ``"[x, y, z] in mm"``.
        """
        value = self.get(key)
        if not self._is_list(value, length, positive_integers):
            wanted = f"a list of {length} {'positive integers' if positive_integers else 'numbers'}"
            self.fail(key, f"must be {form or wanted}, got {shown(value)}")
        return tuple(value) if positive_integers else tuple(float(v) for v in value)

    def matrix(self, key: str, rows: int, columns: int) -> np.ndarray:
        """A ``rows`` x ``columns`` matrix of finite numbers, given as a list of rows."""
        value = self.get(key)
        if not (isinstance(value, list) and len(value) == rows
                and all(self._is_list(row, columns) for row in value)):
            self.fail(key, f"must be a {rows}x{columns} matrix (a list of {rows} rows of "
                           f"{columns} numbers), got {shown(value)}")
        return np.array(value, dtype=float)

    @staticmethod
    def _is_list(value: object, length: int, positive_integers: bool = False) -> bool:
        if not isinstance(value, list) or len(value) != length:
            return False
        if positive_integers:
            return all(_is_integer(v, False) and v > 0 for v in value)
        return all(_is_number(v) for v in value)
