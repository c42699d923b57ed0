"""G-code lines as Marlin reads them: assembly, line numbers, checksums, words.

Pure parsing, no state beyond a line being assembled: :class:`LineReader` cuts
the host's bytes into lines, :func:`strip_line_number` runs Marlin's
line-number and checksum checks, :func:`parse_command` splits a command into
its code and words.

- A line ends at LF or CR. Comments after ``;`` are dropped before the checksum
  is checked, as in Marlin; a backslash takes the next byte literally (``\\;``
  is no comment), a backspace (0x08) erases the byte before it, and a NUL ends
  the line's text (Marlin's buffer is a C string). A line longer than
  ``MAX_CMD_SIZE`` (96) is cut to 95 characters. Bytes are read as Latin-1, so
  no input can fail to decode.
- Codes and words are upper case only (Marlin 2.1's default: no
  ``GCODE_CASE_INSENSITIVE``, and ``FASTER_GCODE_PARSER`` skips lower-case words).
- ``N<n> ... *<checksum>``: the checksum is the XOR of every byte before ``*``.
  A bad checksum, a line out of sequence or a numbered line without checksum is
  refused (:class:`LineError`); a line numbered as the last line taken or the one
  before it is dropped without a word (:class:`DuplicateLine`: Marlin's "a resend
  request was already in transit"). An unnumbered line's checksum is dropped
  unchecked, as Marlin's parser does.
"""

from __future__ import annotations

import re
from collections.abc import Iterator

MAX_CMD_SIZE = 96               # Marlin's longest line, terminator included

_LINE_NUMBER_RE = re.compile(r"N\s*([-+]?\d*)", re.IGNORECASE)
_M110_NUMBER_RE = re.compile(r"M110\s*N\s*([-+]?\d+)", re.IGNORECASE)
_LEADING_INT_RE = re.compile(r"\s*([-+]?\d+)")
_WORD_RE = re.compile(r"([A-Z]) *([-+]?(?:\d+(?:\.\d*)?|\.\d+))?")
_CODE_RE = re.compile(r"([GMT]) *(\d+)")
# Marlin's emergency parser, byte by byte: blanks, an optional N with digits, '-' and
# blanks, then M, blanks, and the code; whatever follows up to the line end is ignored.
_EMERGENCY_RE = re.compile(r" *(?:N[-0-9 ]*)?M *112")
_QUICK_STOP_RE = re.compile(r" *(?:N[-0-9 ]*)?M *410")
_MOVE_RE = re.compile(r"(?:N *[-+]?\d* *)?G *0*[01](?![\d.])")

# Marlin's messages for a refused line; the last good line's number follows each.
ERR_LINE_NO = "Line Number is not Last Line Number+1, Last Line: "
ERR_CHECKSUM = "checksum mismatch, Last Line: "
ERR_NO_CHECKSUM = "No Checksum with line number, Last Line: "

Params = dict[str, float | None]


class LineError(ValueError):
    """A line Marlin refuses; the message is one of the ``ERR_*`` texts."""


class DuplicateLine(LineError):
    """A line numbered as one already taken (or the one before): Marlin drops it silently."""


class LineReader:
    """Cuts the host's bytes into lines, dropping comments and cutting long lines."""

    def __init__(self):
        self._rx = bytearray()
        self._in_comment = False               # a comment, or the rest of a long line
        self._escaped = False

    def lines(self, data: bytes) -> Iterator[str]:
        """The lines ``data`` completes, stripped; empty ones left out, as Marlin skips
        them (a line of a NUL and more is not empty: ``Unknown command: ""``).

        Bytes after the last line end stay for the next call.
        """
        for byte in data:
            if byte in (0x0A, 0x0D):
                raw = bytes(self._rx)
                self._rx.clear()
                self._in_comment = self._escaped = False
                if raw:
                    yield raw.split(b"\0", 1)[0].decode("latin-1").lstrip(" ")
            elif self._in_comment:
                continue
            elif self._escaped:
                self._escaped = False
                self._take(byte)
            elif byte == 0x5C:                    # '\\': the next byte is taken as it is
                self._escaped = True
            elif byte == 0x3B:                    # ';' starts a comment
                self._in_comment = True
            else:
                self._take(byte)

    def _take(self, byte: int) -> None:
        if byte == 0x08:                          # backspace
            del self._rx[-1:]
            return
        self._rx.append(byte)
        if len(self._rx) >= MAX_CMD_SIZE - 1:     # longer lines are cut, as Marlin does
            self._in_comment = True


def is_emergency_stop(line: str) -> bool:
    """Whether ``line`` is M112, which Marlin's emergency parser acts on at once."""
    return bool(_EMERGENCY_RE.match(line))


def is_quick_stop(line: str) -> bool:
    """Whether ``line`` is M410 (quick stop), which the emergency parser acts on too."""
    return bool(_QUICK_STOP_RE.match(line))


def is_move(line: str) -> bool:
    """Whether ``line`` is a G0 or G1 move."""
    return bool(_MOVE_RE.match(line))


def checksum(text: str) -> int:
    """XOR of the bytes of a Latin-1 line, as Marlin checks it."""
    value = 0
    for char in text:
        value ^= ord(char)
    return value


def line_number_as_sent(line: str) -> str | None:
    """The digits after a numbered line's ``N`` as the host sent them; None if unnumbered."""
    if line[:1] != "N":                        # as Marlin's ok_to_send reads it
        return None
    return _LINE_NUMBER_RE.match(line).group(1)


def strip_line_number(line: str, last_line: int) -> tuple[str, int]:
    """A line's command after Marlin's line-number and checksum checks.

    Parameters
    ----------
    line : str
        A line from :class:`LineReader` (not empty).
    last_line : int
        The number of the last line taken.

    Returns
    -------
    command : str
        The line without its number and checksum.
    last_line : int
        The new last line number: this line's, when numbered (M110's own ``N``
        for an M110 that has one).

    Raises
    ------
    LineError
        The line is refused; the host is to resend ``last_line + 1``.
    DuplicateLine
        The line repeats the last one taken or the one before: it is to be dropped.
    """
    star = line.rfind("*")
    if line[:1] != "N":                         # Marlin wants a capital N to start the line
        return (line[:star].strip() if star >= 0 else line), last_line
    number_match = _LINE_NUMBER_RE.match(line)
    number_text = number_match.group(1)
    is_m110 = "M110" in line.upper()
    if is_m110:                                # Marlin takes M110's own N if it has one
        m110 = _M110_NUMBER_RE.search(line)
        if m110:
            number_text = m110.group(1)
    number = int(number_text) if number_text not in ("", "+", "-") else 0
    if number != last_line + 1 and not is_m110:
        if last_line - 1 <= number <= last_line:
            raise DuplicateLine(ERR_LINE_NO)
        raise LineError(ERR_LINE_NO)
    if star < 0:
        raise LineError(ERR_NO_CHECKSUM)
    given = _LEADING_INT_RE.match(line, star + 1)   # strtol: no digits reads as 0
    if (int(given.group(1)) if given else 0) != checksum(line[:star]):
        raise LineError(ERR_CHECKSUM)
    return line[number_match.end():star].strip(), number


def parse_command(command: str) -> tuple[str | None, Params]:
    """A command's code (``"G1"``, ``"M280"``: leading zeros dropped) and its words.

    Returns
    -------
    code : str or None
        None when the command starts with no G, M or T code.
    params : dict
        Letter (upper case) to value, None for a letter without a number; the
        first of a repeated letter counts.
    """
    match = _CODE_RE.match(command)
    if match is None:
        return None, {}
    params: Params = {}
    for word in _WORD_RE.finditer(command, match.end()):
        letter = word.group(1).upper()
        if letter not in params:
            params[letter] = float(word.group(2)) if word.group(2) else None
    return match.group(1).upper() + str(int(match.group(2))), params
