"""What both fake firmwares share: the pseudo-terminal server, boots, pacing, faults.

:class:`PtyFirmware` serves one pseudo-terminal from background threads and boots
a :class:`Board` (one boot of a firmware's protocol) each time a host opens the
port; :class:`Pacer` paces simulated time against the wall clock;
:class:`FaultBook` holds the faults a test arms on a fake board.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import queue
import random
import select
import struct
import threading
import time
import tty
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from drivers.sim.arm import SimArm

_log = logging.getLogger(__name__)

POLL_MS = 50                    # how often the serial thread looks at the port
JOIN_S = 5.0                    # how long shutting down waits for a board's threads
_HANGUP_WAIT_S = 0.02           # how often a port nobody holds open is looked at again


class Pacer:
    """Paces simulated time against the wall clock: ``time_scale`` wall s per simulated s."""

    def __init__(self, time_scale: float, abort: threading.Event):
        self._scale = time_scale
        self._abort = abort
        self._deadline = 0.0

    def wait(self, sim_seconds: float) -> bool:
        """Wait out ``sim_seconds`` of simulated time; False when aborted meanwhile."""
        if self._scale > 0:
            now = time.monotonic()
            self._deadline = max(self._deadline, now) + sim_seconds * self._scale
            self._abort.wait(self._deadline - now)
        return not self._abort.is_set()


class FaultBook:
    """Faults armed on a fake board, taken by the board's threads as they strike.

    One-shot faults spoil ``count`` answers, to one command or to any; lasting
    faults hold until :meth:`clear`. The noise bytes come from one seeded
    generator, so a seed gives the same garbage every run. Thread-safe.
    """

    def __init__(self, seed: int):
        self._lock = threading.Lock()
        self._pending: list[list] = []             # [fault, command or None, count left]
        self._lasting: set[str] = set()
        self._rng = random.Random(seed)

    def arm(self, fault: str, count: int = 1, command: int | None = None) -> None:
        """Arm a one-shot ``fault`` for the next ``count`` answers (to ``command`` only)."""
        with self._lock:
            self._pending.append([fault, command, count])

    def hold(self, fault: str) -> None:
        """Arm a lasting ``fault``."""
        with self._lock:
            self._lasting.add(fault)

    def holds(self, fault: str) -> bool:
        """Whether the lasting ``fault`` is armed."""
        return fault in self._lasting

    def take(self, *faults: str, command: int | None = None) -> str | None:
        """The first armed one-shot fault among ``faults`` that applies to ``command``.

        That fault is used once (disarmed when its count is spent); None when no
        such fault is armed.
        """
        with self._lock:
            for entry in self._pending:
                if entry[0] in faults and entry[1] in (None, command):
                    entry[2] -= 1
                    if not entry[2]:
                        self._pending.remove(entry)
                    return entry[0]
        return None

    def clear(self) -> None:
        """Forget every armed fault."""
        with self._lock:
            self._pending.clear()
            self._lasting.clear()

    def noise(self, size: int) -> bytes:
        """``size`` seeded random bytes: line noise."""
        with self._lock:
            return self._rng.randbytes(size)


class Board:
    """One boot of a firmware: what a reset wipes. Subclasses hold the protocol."""

    def start(self) -> None:
        """Print what the board prints at boot and start its threads."""

    def feed(self, data: bytes) -> None:
        """Bytes from the host, in order, from the serial thread."""

    def shutdown(self) -> None:
        """Stop the board's threads (a reset or close)."""


class OpenWatch:
    """Counts opens and closes of a path through inotify (Linux).

    A pseudo-terminal's master only sees whether some host holds the port open,
    so a close and a quick reopen can pass unnoticed between two polls. inotify
    reports every ``open()``, which is what resets an Arduino (its DTR pulse).
    """

    _IN_OPEN = 0x20
    _IN_CLOSE = 0x08 | 0x10                  # IN_CLOSE_WRITE | IN_CLOSE_NOWRITE
    _EVENT = struct.Struct("iIII")           # wd, mask, cookie, name length

    def __init__(self, fd: int):
        self._fd = fd

    @classmethod
    def create(cls, path: str) -> OpenWatch | None:
        """A watch on ``path``, or None where inotify is unavailable."""
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
            fd = libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
        except (OSError, AttributeError):
            return None
        if fd < 0:
            return None
        if libc.inotify_add_watch(fd, os.fsencode(path), cls._IN_OPEN | cls._IN_CLOSE) < 0:
            os.close(fd)
            return None
        return cls(fd)

    def fileno(self) -> int:
        return self._fd

    def read(self) -> tuple[int, int]:
        """Opens and closes since the last call."""
        opens = closes = 0
        while True:
            try:
                data = os.read(self._fd, 4096)
            except (BlockingIOError, InterruptedError):
                return opens, closes
            offset = 0
            while offset + self._EVENT.size <= len(data):
                _wd, mask, _cookie, name_length = self._EVENT.unpack_from(data, offset)
                offset += self._EVENT.size + name_length
                opens += bool(mask & self._IN_OPEN)
                closes += bool(mask & self._IN_CLOSE)

    def close(self) -> None:
        os.close(self._fd)


class PtyFirmware:
    """A pseudo-terminal served from background threads, with boots on connection.

    The serial thread watches the port: every ``open()`` of it (seen through
    inotify, or where that is missing, as the end of the master's hang-up) boots
    the board, as DTR resets an Arduino. The serial thread then hands every byte
    the host sends to the board. A writer thread sends the board's output, so no
    board thread ever blocks on a host that does not read.

    Parameters
    ----------
    arm : SimArm
        The simulated arm the boards drive.
    time_scale : float
        Wall-clock seconds per simulated second (>= 0).
    boot_delay_s : float
        Wall-clock time from a host opening the port to the board starting (>= 0).
    reset_on_connect : bool
        Boot on every connection, or only on the first.
    name : str
        Prefix of the threads' names.
    seed : int
        Seed of the fault noise (:class:`FaultBook`).
    """

    def __init__(self, arm: SimArm, *, time_scale: float, boot_delay_s: float,
                 reset_on_connect: bool, name: str, seed: int):
        if not time_scale >= 0:
            raise ValueError(f"time_scale must be >= 0, got {time_scale}")
        if not boot_delay_s >= 0:
            raise ValueError(f"boot_delay_s must be >= 0, got {boot_delay_s}")
        self.arm = arm
        self.time_scale = float(time_scale)
        self.boot_delay_s = float(boot_delay_s)
        self.reset_on_connect = reset_on_connect
        self._faults = FaultBook(seed)
        master, slave = os.openpty()
        try:
            tty.setraw(slave)   # raw stays set on the tty while the master is open
            self._port = os.ttyname(slave)
        finally:
            os.close(slave)     # so a host opening the port is seen as the hang-up ending
        os.set_blocking(master, False)
        self._fd = master
        self._watch = OpenWatch.create(self._port)   # before any host can open the port
        self._hosts = 0                               # hosts holding the port (inotify)
        self._closed = threading.Event()
        self._connected = threading.Event()
        self._output: queue.Queue[bytes] = queue.Queue()
        self._board: Board | None = None
        self._boots = 0
        self._serial_thread = threading.Thread(target=self._serve, name=f"{name}-serial",
                                               daemon=True)
        self._writer_thread = threading.Thread(target=self._write_output, name=f"{name}-tx",
                                               daemon=True)
        self._writer_thread.start()
        self._serial_thread.start()

    @property
    def port(self) -> str:
        """Path of the pseudo-terminal to open as a serial port (e.g. ``/dev/pts/3``)."""
        return self._port

    @property
    def boots(self) -> int:
        """How many times the board has booted (once per connection with auto-reset)."""
        return self._boots

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the threads and close the pseudo-terminal; idempotent."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._serial_thread.join(JOIN_S)
        self._writer_thread.join(JOIN_S)
        try:
            os.close(self._fd)
        except OSError:
            pass

    # --- for boards -----------------------------------------------------------------------
    def _send(self, data: bytes) -> None:
        """Queue bytes for the host (any thread); dropped while no host is connected."""
        if data:
            self._output.put(data)

    def _make_board(self) -> Board:
        raise NotImplementedError

    # --- serial thread --------------------------------------------------------------------
    def _serve(self) -> None:
        poller = select.poll()
        poller.register(self._fd, select.POLLIN)
        if self._watch is not None:
            poller.register(self._watch.fileno(), select.POLLIN)
        try:
            while not self._closed.is_set():
                try:
                    events = dict(poller.poll(POLL_MS))
                except InterruptedError:
                    continue
                if not self._handle_events(events):
                    return
        finally:
            if self._watch is not None:
                self._watch.close()
            if self._board is not None:
                self._board.shutdown()

    def _handle_events(self, events: dict[int, int]) -> bool:
        """One poll's events: opens first (each boots), then the port's state, then input.

        Returns False once the pseudo-terminal is gone.
        """
        watch = self._watch
        if watch is not None and watch.fileno() in events and self._count_hosts(watch):
            return True                          # booted: input waits for the next poll
        mask = events.get(self._fd, 0)
        if mask & select.POLLNVAL:
            return False
        if mask & (select.POLLHUP | select.POLLERR):
            if watch is None:
                self._connected.clear()          # nobody holds the port open
            self._closed.wait(_HANGUP_WAIT_S)
        elif watch is None and not self._connected.is_set():
            self._connected.set()                # the hang-up ended: a host opened the port
            self._boot()
        elif mask & select.POLLIN:
            self._read_input()
        return True

    def _count_hosts(self, watch: OpenWatch) -> bool:
        """Follow the opens and closes inotify saw; True when they booted the board."""
        opens, closes = watch.read()
        self._hosts = max(self._hosts + opens - closes, 0)
        if self._hosts:
            self._connected.set()
        else:
            self._connected.clear()
        if opens:
            self._boot()                         # every open is a reset, as DTR is
        return bool(opens)

    def _read_input(self) -> None:
        """Hand what the host sent to the board."""
        try:
            data = os.read(self._fd, 4096)
        except OSError:                          # nothing after all, or EIO: the host closed
            return
        if data and self._board is not None:
            try:
                self._board.feed(data)
            except Exception:                    # a bug must not kill the serial thread
                _log.exception("firmware failed on input %r", data[:64])

    def _boot(self, force: bool = False) -> None:
        if self._board is not None and not (self.reset_on_connect or force):
            return
        if self._board is not None:
            self._board.shutdown()
            self._board = None
        if self._closed.wait(self.boot_delay_s):
            return
        # Output queued before the reset (to the previous host) is lost with it.
        while True:
            try:
                self._output.get_nowait()
            except queue.Empty:
                break
        try:
            self._board = self._make_board()
            self._boots += 1
            self._board.start()
        except Exception:                        # a bug must not kill the serial thread
            _log.exception("firmware failed to boot")

    # --- writer thread --------------------------------------------------------------------
    def _write_output(self) -> None:
        poller = select.poll()
        poller.register(self._fd, select.POLLOUT)
        while not self._closed.is_set():
            try:
                data = self._output.get(timeout=POLL_MS / 1000)
            except queue.Empty:
                continue
            while data and not self._closed.is_set() and self._connected.is_set():
                try:
                    data = data[os.write(self._fd, data):]
                except (BlockingIOError, InterruptedError):
                    poller.poll(POLL_MS)
                except OSError:
                    break
