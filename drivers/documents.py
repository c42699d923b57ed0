"""Reading the JSON and YAML files a user hands the drivers, without tracebacks.

Python's parsers fail on hostile files in ways no caller expects: ``RecursionError``
on deep nesting, ``ValueError`` past the int/str digit limit, ``datetime`` errors on a
YAML date such as ``2001-13-45``, and YAML aliases can build cycles or structures
far deeper than the text. :func:`parse_json` and :func:`parse_yaml` turn every such
case into :class:`DocumentError` and return only plain trees: nesting at most
:data:`MAX_DEPTH` deep, integers within 64 bits, finite floats (unless allowed),
valid Unicode strings, no cycles.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import reprlib
from pathlib import Path

import yaml

from drivers.errors import DriverError

MAX_DEPTH = 64                  # nesting; the project's files need fewer than 8 levels
MAX_INTEGER_BITS = 64
_MAX_INTEGER_TEXT = 40          # characters of an integer literal checked before int()
_shown = reprlib.Repr()
_shown.maxstring = _shown.maxother = 40


class DocumentError(DriverError, ValueError):
    """A JSON or YAML file is unreadable or not a plain document; the message is the reason."""


def _where(labels: list) -> str:
    if not labels:
        return "at the top level"
    text = "".join(f"[{label}]" if isinstance(label, int) else f".{label}" for label in labels)
    text = text.lstrip(".")
    return "at " + (text if len(text) <= 60 else text[:57] + "...")


def _label(key: object) -> object:
    if isinstance(key, str) and key.isprintable() and len(key) <= 40:
        return key
    return _shown.repr(key)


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


def check_tree(document: object, allow_nonfinite: bool = False) -> object:
    """Return ``document`` if it is a plain tree (see the module's docstring).

    Iterative, and each container is inspected once however many aliases share it,
    so neither a deep nor an alias-multiplied document costs more than its size.

    Raises
    ------
    DocumentError
        Naming the first offending element and where it is.
    """
    heights: dict[int, int] = {}        # id of an inspected container -> its nesting height
    active: set[int] = set()            # containers on the current path (a cycle returns here)
    stack: list[list] = []              # [container, label, children, height so far]

    def enter(value: object, label: object) -> int | None:
        """The height of ``value`` if known at once, else None after pushing it."""
        def where() -> str:
            return _where([frame[1] for frame in stack[1:]] + ([] if label is None else [label]))

        if isinstance(value, dict):
            children = iter([(None, key, True) for key in value]
                            + [(_label(key), item, False) for key, item in value.items()])
        elif isinstance(value, list):
            children = iter([(index, item, False) for index, item in enumerate(value)])
        elif isinstance(value, set | frozenset):
            children = iter([(None, item, True) for item in value])
        else:
            fault = _leaf_fault(value, allow_nonfinite)
            if fault:
                raise DocumentError(f"{fault} {where()}")
            return 0
        identity = id(value)
        if identity in active:
            raise DocumentError(f"the document refers to itself {where()}")
        if identity in heights:
            if len(stack) + heights[identity] > MAX_DEPTH:
                raise DocumentError(f"nested deeper than {MAX_DEPTH} levels {where()}")
            return heights[identity]
        if len(stack) >= MAX_DEPTH:
            raise DocumentError(f"nested deeper than {MAX_DEPTH} levels {where()}")
        active.add(identity)
        stack.append([value, label, children, 0])
        return None

    enter(document, None)
    while stack:
        frame = stack[-1]
        child = next(frame[2], None)
        if child is None:
            stack.pop()
            active.discard(id(frame[0]))
            heights[id(frame[0])] = height = frame[3] + 1
            if stack:
                stack[-1][3] = max(stack[-1][3], height)
            continue
        label, value, is_key = child
        if is_key:                                 # keys are leaves: check them in place
            fault = _leaf_fault(value, allow_nonfinite)
            if fault:
                raise DocumentError(f"{fault} in a key {_where([f[1] for f in stack[1:]])}")
            continue
        child_height = enter(value, label)
        if child_height is not None:
            frame[3] = max(frame[3], child_height)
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
