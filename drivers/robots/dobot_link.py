"""open-dobot's requests on a serial port: one frame, its reply, resends, deadlines.

:class:`DobotLink` is the part of :class:`~drivers.robots.dobot.DobotRobot` that
exchanges frames (:mod:`drivers.robots.dobot_protocol`) with the board:

- The board drops a frame with a bad CRC silently. So *no reply at all* most
  likely means the request was not taken: the driver sends 20 bytes of
  ``0xFF`` (they finish any partial frame the board holds, which then fails
  its CRC, and are dropped after it), clears its input and sends the request
  again, up to ``retries`` times. A reply that comes but is short or fails its
  CRC is different: for a command that queues something (``CMD_STEPS``) nobody
  knows whether the board took it, so that is a fault; queries and switches,
  which can be repeated safely, are simply sent again. A reply is only taken
  when its CRC chains from its own request's, so a late reply to a different
  request is never taken for this one's.
- Deadlines: every read and every drain has a total deadline. Before a request
  the driver drops what came unasked; a board that is still sending after
  :data:`DRAIN_LIMIT_S` babbles, which is a fault. With the default ``timeout_s``
  (:data:`~drivers.robots.dobot.DEFAULT_TIMEOUT_S`) and ``retries``, a board that
  babbles or stays silent once connected is a fault within 1 s. A host that is
  not scheduled for a while (a loaded machine) never makes a healthy board
  look silent or babbling: a read always looks once more after its deadline,
  and a drain needs bytes in two reads after its limit. Connecting is
  separate: the board resets as its port opens, and the driver asks
  ``CMD_READY`` for up to ``boot_timeout_s`` (5 s by default) before it gives
  up.
- Long replies are spaced: open-dobot 1.2.2 answers inside the loop that must
  end before the FPGA's next 20 ms frame (``processSerialBuffer``: a fixed
  budget of iterations, with the reply's bytes written out blocking), so two
  14-byte replies (``CMD_GET_COUNTERS``, ``CMD_GET_ACCELS``) in one frame make it
  miss the next frame, whose step report is then lost from the counters (and
  its slice runs a frame late). Measured on the simulated board: one such
  reply per frame is safe, two miss a frame. The driver sends one at least
  :data:`LONG_REPLY_GAP_S` (five frames) after the last one's reply, so never
  two in a frame, even on a board that runs at a fraction of real time for a
  while (a simulated one on a loaded machine: 40 ms was not enough there).
- Frames never follow other bytes closely unless a reply came between: 1.2.2
  reads serial bytes at any time but parses them only in ``processSerialBuffer``
  (about 16 ms of each 20 ms frame on the simulated board). Bytes that come in
  the gap are gathered together; the first whole frame's handler then resets
  the buffer (``cmdInBuffIndex = 0``), dropping what came behind it, and a
  leading ``0xFF`` drops them all. So a frame written right behind ``0xFF x 20``
  or another frame is lost about one time in three (measured on the simulated
  board: 19 of 60 ``CMD_READY`` behind ``0xFF x 20``, 9 of 25 emergency stops),
  while a stop written *before* its ``0xFF`` bytes is always taken (25 of 25). A
  frame after ``0xFF x 20`` waits at least :data:`RESYNC_QUIET_S` (a resend) or
  :data:`BURST_GAP_S` (a stop): by then the board has parsed the ``0xFF``.
- On a fault the driver sends ``CMD_EMERGENCY_STOP`` and ``0xFF x 20``, the stop
  again :data:`BURST_GAP_S` later (in case a partial frame on the board swallowed
  the first), raises a typed :class:`~drivers.robots.serial_link.RobotError`
  naming the port and the last command, and then refuses every call until a new
  one connects.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING

from drivers.robots.dobot_protocol import (
    REPLY_SIZE,
    RESYNC,
    SLICE_S,
    DobotCommand,
    DobotReplyError,
    check_reply,
    encode_frame,
)
from drivers.robots.serial_link import (
    RobotLinkError,
    RobotProtocolError,
    RobotStoppedError,
    RobotTimeoutError,
    SerialArm,
    send_whole,
)

if TYPE_CHECKING:
    from drivers.rigs import RigSpec

__all__ = ["BURST_GAP_S", "DobotLink", "DobotStats", "read_exactly"]

_log = logging.getLogger(__name__)

READ_POLL_S = 0.01                # pyserial read timeout: how often deadlines are checked
WRITE_TIMEOUT_S = 0.2             # a write the port does not take by then: the link failed
RESYNC_QUIET_S = 2 * READ_POLL_S  # after a resync, this much silence: the board is done
DRAIN_LIMIT_S = 0.2               # a board still sending unasked after this babbles: a fault
_DRAIN_CHUNK = 4096               # a drain's read: more than a healthy board ever owes
LONG_REPLY_GAP_S = 5 * SLICE_S    # between 14-byte replies: never two in one FPGA frame
BURST_GAP_S = 2 * SLICE_S         # a stop after 0xFF bytes: never in one gap of the board's
_LONG_REPLIES = (DobotCommand.GET_COUNTERS, DobotCommand.GET_ACCELS)



@dataclass
class DobotStats:
    """Counters of the link since connection."""

    requests: int = 0             # frames written, resends included
    resends: int = 0              # requests sent again after no or a bad reply
    queue_full: int = 0           # CMD_STEPS (or switches) refused with 0: sent again later
    slices: int = 0               # CMD_STEPS slices queued
    ambiguous: int = 0            # CMD_STEPS resent after no reply: maybe queued twice


def read_exactly(read: Callable[[int], bytes], size: int, deadline: float,
                 clock: Callable[[], float] = time.monotonic,
                 abort: Callable[[], bool] | None = None) -> bytes:
    """Gather ``size`` bytes from ``read`` (pyserial's, with its short timeout) by ``deadline``.

    Parameters
    ----------
    read : callable
        ``read(n)`` returns at most ``n`` bytes, possibly none (a timeout).
    size : int
        Bytes wanted; never more are asked for, so a later reply stays unread.
    deadline : float
        ``clock()`` time after which whatever came is returned (s); a read begun
        after it is the last, so at least one read is always made.
    clock : callable
        The time (s).
    abort : callable, optional
        Checked before each read: True returns whatever came at once.

    Returns
    -------
    bytes
        ``size`` bytes, or fewer when the deadline passed (or ``abort``) first.
    """
    data = bytearray()
    while len(data) < size and not (abort is not None and abort()):
        # Past the deadline, one last read: a host that was not scheduled until then
        # still takes what the board sent meanwhile instead of calling it silent.
        expired = clock() >= deadline
        data += read(size - len(data))
        if expired:
            break
    return bytes(data)


class DobotLink(SerialArm):
    """A :class:`~drivers.robots.serial_link.SerialArm` that exchanges open-dobot frames.

    The driver (:class:`~drivers.robots.dobot.DobotRobot`) opens the port with
    ``_open`` and sends its requests with ``_request``; :meth:`_check_stop` tells
    whether a stop came since a request's ``generation`` (``_stops`` then).

    Parameters
    ----------
    rig, port, position
        As for :class:`~drivers.robots.serial_link.SerialArm`.
    timeout_s : float
        How long one reply may take (s).
    retries : int
        How often a request without a (valid) reply is sent again.
    """

    def __init__(self, rig: RigSpec, port: str, position: Mapping[str, float] | None, *,
                 timeout_s: float, retries: int):
        super().__init__(rig, port, position)
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.stats = DobotStats()
        self._io = threading.RLock()            # one exchange (request and reply) at a time
        self._tx = threading.RLock()            # one write at a time: frames never interleave
        self._stops = 0                         # stop() calls so far: a request's generation
        self._long_reply_at = -LONG_REPLY_GAP_S  # monotonic time of the last long reply

    def _request(self, command: DobotCommand, payload: bytes, text: str, *,
                 repeatable: bool, generation: int | None = None,
                 deadline: float | None = None) -> bytes:
        """Send one frame, return the reply's payload; resend on silence.

        ``repeatable`` commands (queries, switches, stops) are also sent again after
        a garbled reply; for the others a garbled reply is a fault. With
        ``generation``, a :meth:`stop` since then raises before anything is sent, and
        cuts the wait for a reply short. With ``deadline`` (monotonic s), no try
        goes on past it.
        """
        with self._io:
            if generation is not None:
                self._check_stop(generation)
            return self._exchange(command, payload, text, repeatable, generation, deadline)

    def _exchange(self, command: DobotCommand, payload: bytes, text: str, repeatable: bool,
                  generation: int | None = None, deadline: float | None = None) -> bytes:
        frame, crc = encode_frame(command, payload)
        size = REPLY_SIZE[command]
        stopped = None if generation is None else (lambda: self._stops != generation)
        tries = 0
        for attempt in range(self.retries + 1):
            if attempt:
                if generation is not None:
                    self._check_stop(generation)
                if deadline is not None and time.monotonic() >= deadline:
                    break
                self.stats.resends += 1
                if command == DobotCommand.STEPS:
                    self.stats.ambiguous += 1      # no reply: taken, or not, or twice?
                self._resync(deadline)
            long_reply = command in _LONG_REPLIES
            if long_reply:
                self._space_long_reply(deadline)
            self._drain(0.0)
            self._write(frame, text)
            tries += 1
            read_deadline = time.monotonic() + self.timeout_s
            if deadline is not None:
                read_deadline = min(read_deadline, deadline)
            raw = self._read_exact(size + 2, read_deadline, stopped)
            if long_reply:
                self._long_reply_at = time.monotonic()
            if generation is not None and len(raw) < size + 2:
                self._check_stop(generation)       # the wait was cut short by stop()
            try:
                return check_reply(crc, raw, size)
            except DobotReplyError as error:
                if raw and not repeatable:
                    raise self._fail(self._error(
                        RobotProtocolError, f"garbled reply {raw.hex()} ({error}): whether "
                        "the board took the command is unknown")) from None
                _log.debug("%s: %s: %s (try %d)", self.port, text, error, attempt + 1)
        raise self._fail(self._error(RobotTimeoutError, f"no valid reply in {tries} tries "
                                     f"of {self.timeout_s:g} s"))

    def _space_long_reply(self, deadline: float | None) -> None:
        """Wait until :data:`LONG_REPLY_GAP_S` after the last long reply (not past ``deadline``)."""
        wait = self._long_reply_at + LONG_REPLY_GAP_S - time.monotonic()
        if deadline is not None:
            wait = min(wait, deadline - time.monotonic())
        if wait > 0:
            time.sleep(wait)

    def _check_stop(self, generation: int) -> None:
        if self._stops != generation:
            raise self._error(RobotStoppedError, "the move was cut short by stop(); the "
                              "position is where the board's counters got to")

    # --- bytes ----------------------------------------------------------------------------
    def _write(self, data: bytes, text: str | None = None) -> None:
        """Write ``data`` whole (never interleaved with another thread's frame)."""
        if text is not None:
            self.last_command = text
        self.stats.requests += 1
        with self._tx:
            try:
                send_whole(self._serial, self._write_fd, data,
                           time.monotonic() + WRITE_TIMEOUT_S)
            except _link_errors() as error:
                raise self._fail(self._error(RobotLinkError, f"the serial link failed: "
                                             f"{error}")) from None

    def _read_exact(self, size: int, deadline: float,
                    abort: Callable[[], bool] | None = None) -> bytes:
        """Up to ``size`` bytes, whatever came by ``deadline`` (or until ``abort()``)."""
        try:
            return read_exactly(self._serial.read, size, deadline, abort=abort)
        except _link_errors() as error:
            raise self._fail(self._error(RobotLinkError, f"the serial link failed: "
                                         f"{error}")) from None

    def _drain(self, quiet_s: float, deadline: float | None = None) -> None:
        """Drop what the board sent unasked, reading until ``quiet_s`` of silence.

        A board still sending after :data:`DRAIN_LIMIT_S` (or ``deadline``) babbles,
        which is a fault: bytes in two reads begun after the limit. One such read is
        not enough: a host that was not scheduled for a while reads everything that
        came meanwhile (a late reply, say) at once, past the limit, and a healthy
        board then falls silent. So the drain ends at most ``quiet_s`` and two reads
        after the limit, whatever comes.
        """
        try:
            self._serial.reset_input_buffer()
            if quiet_s <= 0:
                return
            began = now = time.monotonic()
            limit = now + DRAIN_LIMIT_S if deadline is None else min(now + DRAIN_LIMIT_S,
                                                                     deadline)
            quiet_until, dropped, late_reads = now + quiet_s, 0, 0
            while now < quiet_until:
                late = now >= limit
                chunk = self._serial.read(_DRAIN_CHUNK)
                now = time.monotonic()
                if not chunk:
                    continue
                dropped += len(chunk)
                quiet_until = now + quiet_s        # silence starts again after each byte
                late_reads += late
                if late_reads >= 2:
                    raise self._fail(self._error(
                        RobotProtocolError, f"the board keeps sending unasked ({dropped} "
                        f"bytes in {now - began:.2f} s): the line babbles"))
        except _link_errors() as error:
            raise self._fail(self._error(RobotLinkError, f"the serial link failed: {error}")
                             ) from None

    def _resync(self, deadline: float | None = None) -> None:
        """20 x 0xFF: finish whatever partial frame the board holds; drop the rest."""
        self._write(RESYNC)
        self._drain(RESYNC_QUIET_S, deadline)

    def _emergency_stop_on_fault(self) -> None:
        if self._closed:
            return
        frame, _ = encode_frame(DobotCommand.EMERGENCY_STOP)
        with self._tx:                          # the stop first: 0xFF before it may drop it
            send_whole(self._serial, self._write_fd, frame + RESYNC,
                       time.monotonic() + WRITE_TIMEOUT_S)
            time.sleep(BURST_GAP_S)
            send_whole(self._serial, self._write_fd, frame, time.monotonic() + WRITE_TIMEOUT_S)


def _link_errors() -> tuple[type[BaseException], ...]:
    """What pyserial and the tty layer raise when the port fails or vanishes."""
    import serial

    errors: tuple[type[BaseException], ...] = (serial.SerialException, OSError)
    try:
        import termios
    except ImportError:                          # not POSIX
        return errors
    return (*errors, termios.error)
