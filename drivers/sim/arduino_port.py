"""A simulated board's serial port that resets the board on every open, as an Arduino does.

A real Arduino Mega reboots when a host opens its USB serial port (the DTR line
pulses its reset): the driver sees the boot banner, and a board halted by
``M112`` comes back. The simulated boards of :mod:`drivers.sim.boards` do not:
their harness makes a pseudo-terminal and the firmware keeps running whoever
opens it. :class:`ResettingPort` puts a pseudo-terminal of its own in front of
the board's: every ``open()`` of it (seen through inotify) restarts the board,
and bytes are relayed both ways between the host and the board as it runs.
"""

from __future__ import annotations

import errno
import logging
import os
import select
import termios
import threading
import tty

from drivers.errors import DriverError
from drivers.sim.boards import Board
from drivers.sim.firmware.pty_server import OpenWatch

_log = logging.getLogger(__name__)

POLL_MS = 50


class ResettingPort:
    """A pseudo-terminal in front of ``board``'s that restarts the board on every open.

    Parameters
    ----------
    board : Board
        A running simulated board; this port restarts it (:meth:`Board.restart`)
        each time a host opens :attr:`port`, and closes nothing of it.

    What the board says while no host holds the port open is dropped, as it is
    on a USB serial port nobody reads. Use as a context manager, or ``close()``.
    """

    def __init__(self, board: Board):
        self.board = board
        master, slave = os.openpty()
        try:
            tty.setraw(slave)        # raw stays set on the tty while the master is open
            self.port = os.ttyname(slave)
        finally:
            os.close(slave)
        os.set_blocking(master, False)
        self._host = master
        self._watch = OpenWatch.create(self.port)       # before any host can open the port
        if self._watch is None:
            os.close(master)
            raise DriverError("a resetting serial port needs inotify (Linux)")
        self._hosts = 0
        self._board_fd: int | None = None
        self.resets = 0
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._relay, name="arduino-port", daemon=True)
        self._thread.start()

    def __enter__(self) -> ResettingPort:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop relaying and close this port (the board is its owner's to close)."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._thread.join()            # a restart under way finishes first (bounded by Board)
        self._close_board_fd()
        self._watch.close()
        os.close(self._host)

    # --- relay thread ---------------------------------------------------------------------
    def _relay(self) -> None:
        try:
            while not self._closed.is_set():
                self._relay_once()
        except Exception:                          # reported; the host then sees silence
            _log.exception("the resetting port stopped relaying")

    def _relay_once(self) -> None:
        poller = select.poll()
        poller.register(self._watch.fileno(), select.POLLIN)
        if self._hosts:                            # no host: the master reports a hang-up
            poller.register(self._host, select.POLLIN)
        if self._board_fd is not None:
            poller.register(self._board_fd, select.POLLIN)
        try:
            events = dict(poller.poll(POLL_MS))
        except InterruptedError:
            return
        if self._watch.fileno() in events:
            opens, closes = self._watch.read()
            self._hosts = max(self._hosts + opens - closes, 0)
            if opens:
                self._reset()                     # every open is a reset, as DTR is
                return
        if events.get(self._host, 0) & select.POLLIN:
            data = self._read(self._host)
            if data and self._board_fd is not None:
                self._write(self._board_fd, data)
        if self._board_fd is not None and events.get(self._board_fd, 0):
            data = self._read(self._board_fd)
            if data is None:                       # the harness is gone: nothing answers
                self._close_board_fd()
            elif data and self._hosts:
                self._write(self._host, data)

    def _reset(self) -> None:
        """Restart the board and open its new pseudo-terminal before the firmware speaks."""
        self._close_board_fd()
        self.board.restart()
        if self._closed.is_set():
            return
        fd = os.open(self.board.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(fd, termios.TCSANOW)     # not TCSAFLUSH: that drops the boot's first bytes
        self._board_fd = fd
        self.resets += 1

    def _close_board_fd(self) -> None:
        fd, self._board_fd = self._board_fd, None
        if fd is not None:
            os.close(fd)

    @staticmethod
    def _read(fd: int) -> bytes | None:
        """What is there to read: b"" for nothing yet, None when the other end is gone."""
        try:
            return os.read(fd, 4096)
        except BlockingIOError:
            return b""
        except OSError as error:                  # EIO: no process holds the other end
            if error.errno != errno.EIO:
                raise
            return None

    def _write(self, fd: int, data: bytes) -> None:
        """All of ``data``, waiting for room (a host that stops reading stalls only us)."""
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        while data and not self._closed.is_set():
            try:
                data = data[os.write(fd, data):]
            except BlockingIOError:
                poller.poll(POLL_MS)
            except OSError as error:
                if error.errno != errno.EIO:
                    raise
                return                             # the reader went away: nothing to deliver
