"""A fault-injecting serial proxy: a pseudo-terminal between a driver and a board.

:class:`FaultProxy` opens a new pseudo-terminal (``.port``, the path the driver
opens) and relays bytes both ways between it and the board's own port (the fake's
or the simulated board's pseudo-terminal) from one thread. A test arms faults on
it, each for the next matching line (or frame) once or ``count`` times, all
deterministic (the random ones drawn from ``seed``):

- :meth:`~FaultProxy.corrupt`: one bit of the next host line flipped inside its
  command (never its line number or terminator), so Marlin's checksum catches it;
- :meth:`~FaultProxy.drop`: the next host line never reaches the board;
- :meth:`~FaultProxy.stray`: an ``ok`` the board never sent, toward the host;
- :meth:`~FaultProxy.delay`: the next board reply held back ``seconds`` (what
  follows it waits behind it, in order);
- :meth:`~FaultProxy.close_host`: the host side closed, the port vanishes mid-run.

Two relay modes. ``"lines"`` (Marlin): both directions are relayed as whole lines
(``\\n``-terminated), so that an injected line never lands inside another. ``"bytes"``
(open-dobot's binary frames): bytes go on as they come; a *frame* is what the host
sends after the board last spoke (request and reply), and faults address its bytes
by offset.

Everything that passed is in :attr:`FaultProxy.log` (:class:`Passage`); tests wait on
it with :meth:`FaultProxy.wait_for`, with deadlines, never with sleeps.
"""

from __future__ import annotations

import contextlib
import errno
import os
import random
import re
import select
import threading
import time
import tty
from collections import deque
from dataclasses import dataclass, field

__all__ = ["FaultProxy", "Passage", "HOST", "BOARD"]

HOST = "host"        # host to board
BOARD = "board"      # board to host
POLL_S = 0.05        # the relay thread looks at its deadlines at least this often
JOIN_S = 2.0
# A flipped byte must stay a plain G-code character: no terminator, comment or checksum
# mark, which would change how Marlin splits the line rather than what its checksum sees.
_SAFE = frozenset(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789 .-")
# What Marlin's emergency parser acts on before any checksum: a flip must not make one.
_EMERGENCY = re.compile(rb"M(108|112|410|876)(?![\d.])|[SPR]000")
_NUMBER = re.compile(rb"\s*N-?\d+ ?")       # a numbered line's prefix, left alone


@dataclass(frozen=True)
class Passage:
    """One line (or chunk, in bytes mode) that reached the proxy.

    Attributes
    ----------
    time : float
        ``time.monotonic()`` when it reached the proxy (s).
    direction : str
        :data:`HOST` (host to board) or :data:`BOARD` (board to host).
    data : bytes
        What went on: the corrupted bytes, ``b""`` for a dropped line or for board
        output while the host side is closed.
    original : bytes
        What came in (an injected line: the same as ``data``).
    fault : str or None
        ``"corrupt"``, ``"drop"``, ``"stray"``, ``"delay"``, ``"close"`` (the host side
        closed here: an empty entry), ``"closed"`` (board output after that), or None.
    """

    time: float
    direction: str
    data: bytes
    original: bytes
    fault: str | None = None


@dataclass
class _Fault:
    kind: str
    count: int
    match: re.Pattern[bytes] | None     # the host line it strikes (or fires after)
    options: dict = field(default_factory=dict)

    def matches(self, line: bytes) -> bool:
        return self.match is None or self.match.search(line) is not None


def _pattern(text: bytes | str | None) -> re.Pattern[bytes] | None:
    if text is None:
        return None
    return re.compile(text.encode() if isinstance(text, str) else text)


class FaultProxy:
    """A pseudo-terminal in the middle: relays a board's port, with faults on demand.

    Parameters
    ----------
    upstream : str
        The board's port (a pseudo-terminal path), opened raw once, at construction:
        a board that boots on open (the fake) boots then.
    mode : str
        ``"lines"`` (Marlin's text protocol) or ``"bytes"`` (binary frames).
    seed : int
        Seed of the random choices (which bit of a line a corruption flips).

    The proxy keeps its own end of the new terminal open, so the port stays raw and
    output that comes before a driver opens it waits there (pyserial discards it
    when it opens the port, as a USB serial adapter would have lost it).

    Examples
    --------
    >>> with FaultProxy(board.port) as proxy:                     # doctest: +SKIP
    ...     proxy.corrupt(match=rb" G1 ")
    ...     robot = MarlinRobot(rig, proxy.port)
    """

    def __init__(self, upstream: str, *, mode: str = "lines", seed: int = 0):
        if mode not in ("lines", "bytes"):
            raise ValueError(f"mode must be 'lines' or 'bytes', got {mode!r}")
        self.mode = mode
        self.upstream = upstream
        self.log: list[Passage] = []
        self._rng = random.Random(seed)
        self._cv = threading.Condition()       # guards log, faults and the queues
        self._faults: list[_Fault] = []
        self._to_board = bytearray()
        self._to_host: deque[list] = deque()   # [release_at, bytes, passage index]
        self._partial = {HOST: b"", BOARD: b""}
        self._delays: deque[float] = deque()   # s, for the next board lines
        self._frame_at = 0                     # bytes mode: offset in the host's frame
        self._close_asked = False
        self._host_open = True
        self._stopping = False
        self._board = os.open(upstream, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(self._board)
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)
            self.port = os.ttyname(self._slave)
        except BaseException:
            os.close(self._board)
            raise
        os.set_blocking(self._master, False)
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._thread = threading.Thread(target=self._relay, name="fault-proxy", daemon=True)
        self._thread.start()

    # --- context --------------------------------------------------------------------------
    def __enter__(self) -> FaultProxy:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop relaying and close both sides (idempotent)."""
        with self._cv:
            if self._stopping:
                return
            self._stopping = True
        self._wake()
        self._thread.join(JOIN_S)
        for fd in (self._board, self._wake_r, self._wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._close_host_fds()

    # --- arming ---------------------------------------------------------------------------
    def corrupt(self, match: bytes | str | None = None, count: int = 1, *,
                index: int | None = None, bit: int | None = None) -> None:
        """Flip one bit of the next ``count`` host lines that ``match`` (a regex) finds.

        Lines mode: the flipped byte lies in the command, after the line number, and
        is chosen (with its bit) from ``seed`` unless ``index`` (offset in the line) and
        ``bit`` (0-7) are given; it stays a plain G-code character and makes no
        emergency command, so Marlin's checksum is what catches it. Bytes mode:
        ``index`` is the byte of the next frame to flip (required), ``bit`` default 0.
        """
        if self.mode == "bytes" and index is None:
            raise ValueError("bytes mode: corrupt() needs the frame's byte index")
        self._arm(_Fault("corrupt", count, _pattern(match), {"index": index, "bit": bit}))

    def drop(self, match: bytes | str | None = None, count: int = 1, *,
             size: int | None = None) -> None:
        """Drop the next ``count`` host lines that ``match`` finds; the board never sees them.

        Bytes mode: the next frame's first ``size`` bytes (required) are dropped.
        """
        if self.mode == "bytes" and size is None:
            raise ValueError("bytes mode: drop() needs the number of bytes to drop")
        self._arm(_Fault("drop", count, _pattern(match), {"size": size}))

    def stray(self, text: bytes = b"ok\n", *, after: bytes | str | None = None,
              count: int = 1) -> None:
        """Send ``text`` to the host as if the board had: now (``after`` None), or right
        after each of the next ``count`` host lines that ``after`` finds has gone on
        (so before anything the board answers to it)."""
        if after is None:
            for _ in range(count):
                self._arm(_Fault("stray", 1, None, {"text": bytes(text), "now": True}))
        else:
            self._arm(_Fault("stray", count, _pattern(after), {"text": bytes(text)}))

    def delay(self, seconds: float, *, after: bytes | str | None = None,
              count: int = 1) -> None:
        """Hold the next board line back ``seconds`` (what comes after it waits behind it):
        the next ``count`` board lines from now (``after`` None), or the first board line
        after each of the next ``count`` host lines that ``after`` finds."""
        if not seconds >= 0:
            raise ValueError(f"seconds must be >= 0, got {seconds}")
        if after is None:
            with self._cv:
                self._delays.extend([float(seconds)] * count)
            return
        self._arm(_Fault("delay", count, _pattern(after), {"seconds": float(seconds)}))

    def close_host(self, *, after: bytes | str | None = None) -> None:
        """Close the host side: the port vanishes; now, or once the next host line that
        ``after`` finds has gone on to the board."""
        if after is None:
            with self._cv:
                self._close_asked = True
            self._wake()
        else:
            self._arm(_Fault("close", 1, _pattern(after)))

    def armed(self) -> list[str]:
        """The faults still armed, by kind (one entry per fault, whatever its count)."""
        with self._cv:
            return [f.kind for f in self._faults] + ["delay"] * len(self._delays)

    @property
    def host_open(self) -> bool:
        """Whether the host side (``.port``) still exists."""
        return self._host_open

    def _arm(self, fault: _Fault) -> None:
        if fault.count < 1:
            raise ValueError(f"count must be >= 1, got {fault.count}")
        with self._cv:
            self._faults.append(fault)
        self._wake()

    # --- reading the log ------------------------------------------------------------------
    def passages(self, direction: str | None = None, fault: str | None = None) -> list[Passage]:
        """What passed so far, in order; only one direction's or one fault's if given."""
        with self._cv:
            return [p for p in self.log if (direction is None or p.direction == direction)
                    and (fault is None or p.fault == fault)]

    def seen(self, direction: str, pattern: bytes | str) -> bool:
        """Whether any line (chunk) from ``direction`` matched ``pattern`` on its way in."""
        regex = _pattern(pattern)
        return any(regex.search(p.original) for p in self.passages(direction))

    def wait_for(self, condition, timeout_s: float) -> bool:
        """Wait until ``condition(proxy)`` holds or ``timeout_s`` passed; its last value.

        Woken by every passage, so a generous timeout costs nothing when it comes true.
        """
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while not condition(self):
                left = deadline - time.monotonic()
                if left <= 0:
                    return bool(condition(self))
                self._cv.wait(min(left, POLL_S))
            return True

    # --- relay thread ---------------------------------------------------------------------
    def _wake(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")

    def _relay(self) -> None:
        board_alive = True
        while True:
            with self._cv:
                if self._stopping:
                    return
                self._fire_now()
                timeout = self._poll_timeout()
                want_host_out = self._host_open and self._due_for_host()
                want_board_out = bool(self._to_board) and board_alive
            fds = [(self._wake_r, select.POLLIN)]
            if board_alive:
                fds.append((self._board, select.POLLIN
                            | (select.POLLOUT if want_board_out else 0)))
            if self._host_open:
                fds.append((self._master, select.POLLIN
                            | (select.POLLOUT if want_host_out else 0)))
            poller = select.poll()
            for fd, mask in fds:
                poller.register(fd, mask)
            events = dict(poller.poll(timeout * 1000))
            if events.pop(self._wake_r, 0):
                with contextlib.suppress(OSError):
                    os.read(self._wake_r, 4096)
            board_alive = self._service(events, board_alive)

    def _service(self, events: dict[int, int], board_alive: bool) -> bool:
        """Read and write what poll said is ready; False once the board's port is gone."""
        host_mask = events.get(self._master, 0) if self._host_open else 0
        board_mask = events.get(self._board, 0) if board_alive else 0
        if host_mask & select.POLLIN:
            data = self._read(self._master)
            if data:
                self._from_host(data)
        if board_mask & select.POLLIN:
            data = self._read(self._board)
            if data:
                self._from_board(data)
        if board_mask & (select.POLLHUP | select.POLLERR | select.POLLNVAL):
            board_alive = False              # the board's process ended
        with self._cv:
            if board_alive:
                self._flush_board()
            if self._host_open:
                self._flush_host()
            self._cv.notify_all()
        return board_alive

    @staticmethod
    def _read(fd: int) -> bytes:
        try:
            return os.read(fd, 4096)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as error:              # EIO: the other end is gone
            if error.errno != errno.EIO:
                raise
            return b""

    def _poll_timeout(self) -> float:
        """Until the next held line is due, at most POLL_S (s)."""
        if self._to_host and self._host_open:
            return min(max(self._to_host[0][0] - time.monotonic(), 0.0), POLL_S)
        return POLL_S

    def _due_for_host(self) -> bool:
        return bool(self._to_host) and self._to_host[0][0] <= time.monotonic()

    def _fire_now(self) -> None:
        """Faults armed to strike at once: stray lines, and the host side's close."""
        for fault in [f for f in self._faults if f.options.get("now")]:
            self._faults.remove(fault)
            self._inject(fault.options["text"])
        if self._close_asked:
            self._close_asked = False
            self._do_close_host()

    # --- host to board --------------------------------------------------------------------
    def _from_host(self, data: bytes) -> None:
        with self._cv:
            if self.mode == "bytes":
                self._host_bytes(data)
                return
            data = self._partial[HOST] + data
            *lines, self._partial[HOST] = data.split(b"\n")
            for line in lines:
                self._host_line(line + b"\n")

    def _host_line(self, line: bytes) -> None:
        """One whole host line: its faults, then on to the board, then what fires after it."""
        now = time.monotonic()
        blank = not line.strip()
        fault = None if blank else self._take(("drop", "corrupt"), line)
        sent = line
        if fault is not None and fault.kind == "drop":
            sent = b""
        elif fault is not None:
            sent = self._flip_in_line(line, fault.options["index"], fault.options["bit"])
        self.log.append(Passage(now, HOST, sent, line, fault.kind if fault else None))
        self._to_board += sent
        if not blank:
            self._after(line)

    def _host_bytes(self, data: bytes) -> None:
        """Bytes mode: faults address the frame's bytes by offset."""
        start, self._frame_at = self._frame_at, self._frame_at + len(data)
        sent, kinds = bytearray(data), []
        for fault in list(self._faults):
            options = fault.options
            if fault.kind == "corrupt" and start <= options["index"] < self._frame_at:
                sent[options["index"] - start] ^= 1 << (options["bit"] or 0)
            elif fault.kind == "drop" and start == 0:
                del sent[:options["size"]]
            else:
                continue
            kinds.append(fault.kind)
            self._spend(fault)
        self.log.append(Passage(time.monotonic(), HOST, bytes(sent), data,
                                "+".join(kinds) or None))
        self._to_board += sent

    def _after(self, line: bytes) -> None:
        """Faults that fire once ``line`` has gone on: stray, delay, close."""
        for fault in list(self._faults):
            if fault.kind not in ("stray", "delay", "close") or fault.options.get("now"):
                continue
            if not fault.matches(line):
                continue
            self._spend(fault)
            if fault.kind == "stray":
                self._inject(fault.options["text"])
            elif fault.kind == "delay":
                self._delays.append(fault.options["seconds"])
            else:
                self._flush_board()          # the line reaches the board first
                self._do_close_host()

    def _take(self, kinds: tuple[str, ...], line: bytes) -> _Fault | None:
        for fault in self._faults:
            if fault.kind in kinds and fault.matches(line):
                self._spend(fault)
                return fault
        return None

    def _spend(self, fault: _Fault) -> None:
        fault.count -= 1
        if fault.count <= 0:
            self._faults.remove(fault)

    def _flip_in_line(self, line: bytes, index: int | None, bit: int | None) -> bytes:
        """``line`` with one bit flipped in its command (see :meth:`corrupt`)."""
        body = line.rstrip(b"\r\n")
        head = _NUMBER.match(body)
        first = head.end() if head else 0
        end = body.rfind(b"*") if b"*" in body else len(body)
        choices = [(i, b) for i in range(first, end) for b in range(8)
                   if self._flip_ok(body, i, b)]
        if index is not None or bit is not None:
            chosen = [(i, b) for i, b in choices
                      if (index is None or i == index) and (bit is None or b == bit)]
            if not chosen:
                raise ValueError(f"no safe flip at index {index} bit {bit} of {line!r}")
            choices = chosen
        if not choices:
            raise ValueError(f"no byte of {line!r} can be flipped safely")
        i, b = self._rng.choice(choices)
        flipped = bytearray(line)
        flipped[i] ^= 1 << b
        return bytes(flipped)

    @staticmethod
    def _flip_ok(body: bytes, index: int, bit: int) -> bool:
        value = body[index] ^ (1 << bit)
        if value not in _SAFE:
            return False
        flipped = body[:index] + bytes([value]) + body[index + 1:]
        return _EMERGENCY.search(flipped) is None

    def _flush_board(self) -> None:
        while self._to_board:
            try:
                taken = os.write(self._board, self._to_board)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:                  # the board's port is gone: nothing to do
                self._to_board.clear()
                return
            del self._to_board[:taken]

    # --- board to host --------------------------------------------------------------------
    def _from_board(self, data: bytes) -> None:
        with self._cv:
            self._frame_at = 0               # bytes mode: the host's next frame begins
            if self.mode == "bytes":
                self._board_piece(data)
                return
            data = self._partial[BOARD] + data
            *lines, self._partial[BOARD] = data.split(b"\n")
            for line in lines:
                self._board_piece(line + b"\n")

    def _board_piece(self, piece: bytes) -> None:
        now = time.monotonic()
        if not self._host_open:
            self.log.append(Passage(now, BOARD, b"", piece, "closed"))
            return
        release, fault = now, None
        if self._delays:
            release, fault = now + self._delays.popleft(), "delay"
        self.log.append(Passage(now, BOARD, piece, piece, fault))
        self._to_host.append([release, piece])

    def _inject(self, text: bytes) -> None:
        """A line the board never sent, behind what is already on its way to the host."""
        if not self._host_open:
            return
        self.log.append(Passage(time.monotonic(), BOARD, text, text, "stray"))
        self._to_host.append([time.monotonic(), text])

    def _flush_host(self) -> None:
        """Write what is due to the host, in order: a held line holds back what follows."""
        while self._to_host and self._to_host[0][0] <= time.monotonic():
            item = self._to_host[0]
            try:
                taken = os.write(self._master, item[1])
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._to_host.clear()
                return
            item[1] = item[1][taken:]
            if not item[1]:
                self._to_host.popleft()

    def _do_close_host(self) -> None:
        self.log.append(Passage(time.monotonic(), HOST, b"", b"", "close"))
        self._host_open = False
        self._to_host.clear()
        self._close_host_fds()

    def _close_host_fds(self) -> None:
        for name in ("_master", "_slave"):
            fd = getattr(self, name, None)
            if fd is not None:
                setattr(self, name, None)
                with contextlib.suppress(OSError):
                    os.close(fd)
