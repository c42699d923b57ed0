"""Marlin's host protocol on a serial port: numbered lines, their ``ok``, and the stop.

:class:`MarlinLink` is the part of :class:`~drivers.robots.marlin.MarlinRobot` that
talks lines: it sends one numbered line at a time, ties every reply to it, resends
on request, and stops the board with ``M410`` / ``M112``. The words it reads and
writes are those of :mod:`drivers.robots.marlin_protocol`.
The host protocol it speaks
---------------------------
- Lines: every command goes out as ``N<n> <command>*<xor>``, once the line before
  it was answered, so one line is outstanding at a time (``stop()``'s ``M410`` and
  ``M112`` excepted: unnumbered, for the emergency parser).
- Replies are tied to lines: each ``ok`` answers the oldest outstanding line. The
  first ``ok`` (``M110``'s) tells whether the board has ADVANCED_OK: if it reads
  ``ok N<n> P<planner> B<buffer>``, every ``ok`` must have that shape and its ``N``
  must be the outstanding line's; a board that changes shape, an ``N`` of another
  line, or an ``ok`` with no line outstanding is an
  :class:`~drivers.robots.serial_link.UnexplainedReplyError` (without ADVANCED_OK a stray
  ``ok`` shows as replies out of step: an ``M114`` answered without its report).
- Before a line goes out, whatever came unasked must be ``echo:`` or busy. Lines
  before an ``ok`` are output only for ``M114`` and ``M115``, and M114's position
  report for ``G92`` (Marlin 2.1 prints one after every ``G92``); for any other
  command they, and bytes no Marlin prints (control or non-ASCII: line noise), are
  unexplained.
- ``Resend: <n>`` (or ``rs <n>``) after a line error (``Error:checksum mismatch``,
  ...): the bare ``ok`` that follows is not an acknowledgement, and the line is sent
  again, at most ``max_resends`` times
  (:class:`~drivers.robots.serial_link.RobotProtocolError` beyond). A request for a line
  other than the outstanding one means the board reset: a RobotProtocolError.
- ``echo:busy: processing``: counted and ignored; it does not extend the wait. Every
  line must be answered within ``timeout_s`` plus twice the time its work should take
  (the move's duration for the ``M400`` after a move), else
  :class:`~drivers.robots.serial_link.RobotTimeoutError`. ``busy: paused for user`` /
  ``input`` (the board waits for a person): a
  :class:`~drivers.robots.serial_link.FirmwareError`.
- ``Error:Printer halted. kill() called!`` (``!!``, ``Printer stopped due to
  errors``): :class:`~drivers.robots.serial_link.FirmwareHaltedError`. ``start``
  mid-session (the board rebooted, its position is lost):
  :class:`~drivers.robots.serial_link.FirmwareRestartError`. Any other ``Error:`` or
  ``echo:Unknown command``: a FirmwareError. A failed read or write:
  :class:`~drivers.robots.serial_link.RobotLinkError`.
- Every error above is a fault (Marlin 2.1 refuses no move at its soft endstops: it
  clamps, or on an arm that never homed ignores them, so the driver's own limit check
  before sending is the guard): the driver sends ``M112`` (read at once by Marlin's
  emergency parser; its ``kill()`` lets the steppers run on for 0.6 s so that its
  message gets out, then stops every interrupt, and answers nothing more until
  reset), raises the typed
  :class:`~drivers.robots.serial_link.RobotError` naming the port and the last command,
  and then refuses every call (``RobotFaultedError``) until a new one connects.
- ``stop()`` (any thread) sends ``M410`` (quick stop: planned moves dropped) and waits
  for its ``ok`` until :data:`STOP_ANSWER_S` after the call; without one (a silent,
  halted or rebooted board, a port that takes no bytes) it sends ``M112`` within
  :data:`STOP_WRITE_S` more. Both go out on a line of their own (``\\nM410\\n``), so
  Marlin's emergency parser, which reads byte by byte and starts again at each
  newline, sees them even after a line cut off mid-write. ``stop()`` returns within
  :data:`STOP_BOUND_S` whatever the port does: no write waits for the port to drain
  (``tcdrain`` has no timeout), each waits only until its deadline. No numbered line
  goes out once a stop was asked for; an ``ok`` while ``M410`` is the oldest line
  unanswered is ``M410``'s. A move under way raises
  :class:`~drivers.robots.serial_link.RobotStoppedError`; the driver is then stopped like
  after a fault. ``stop()`` itself never raises.
- Writes: every line must be taken by the port within :data:`WRITE_TIMEOUT_S`
  (else a :class:`~drivers.robots.serial_link.RobotLinkError`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from drivers.robots.marlin_protocol import (
    COMMANDS_WITH_OUTPUT,
    POSITION_REPORTERS,
    MarlinReply,
    MarlinReplyParser,
    ReplyKind,
    numbered_line,
)
from drivers.robots.serial_link import (
    FirmwareError,
    FirmwareHaltedError,
    FirmwareRestartError,
    RobotError,
    RobotLinkError,
    RobotProtocolError,
    RobotStoppedError,
    RobotTimeoutError,
    SerialArm,
    UnexplainedReplyError,
    send_whole,
)

if TYPE_CHECKING:
    from drivers.rigs import RigSpec

__all__ = ["MarlinLink", "MarlinStats"]

_log = logging.getLogger(__name__)

READ_POLL_S = 0.05             # pyserial read timeout: how often deadlines are checked
STOP_ANSWER_S = 0.5             # how long stop() waits for M410's ok before M112
STOP_WRITE_S = 0.1              # how long M112 may take to go out after that
STOP_BOUND_S = STOP_ANSWER_S + READ_POLL_S + STOP_WRITE_S   # stop() returns by then
WRITE_TIMEOUT_S = 1.0           # a line the port does not take by then: the link failed


@dataclass
class MarlinStats:
    """Counters of the link since connection."""

    lines_sent: int = 0           # numbered lines written, resends included
    resends: int = 0              # lines sent again after a Resend request
    busy: int = 0                 # keepalive lines received
    replies: int = 0              # lines received


@dataclass
class _Line:
    """One numbered line on its way: what came back for it so far."""

    number: int
    text: str
    wire: bytes                   # what goes out, resends included
    allowance: float              # s its ok may take after each write
    deadline: float               # monotonic s: the ok is due by then
    wants_output: bool            # lines before its ok are its output (M114, M115)
    reports_position: bool        # M114's report before its ok is its output (G92)
    info: list[str] = field(default_factory=list)
    problem: MarlinReply | None = None    # the first Error: / Unknown command for it
    resend_from: int | None = None        # the board asked for this line again
    resends: int = 0


class MarlinLink(SerialArm):
    """A :class:`~drivers.robots.serial_link.SerialArm` that speaks Marlin's host protocol.

    The driver (:class:`~drivers.robots.marlin.MarlinRobot`) opens the port with
    ``_open`` and sends its commands with ``_command``.

    Parameters
    ----------
    rig, port, position
        As for :class:`~drivers.robots.serial_link.SerialArm`.
    timeout_s : float
        How long any reply may take beyond the work its command waits for (s).
    boot_timeout_s : float
        How long to wait for the ``start`` banner after opening the port (s).
    banner_quiet_s : float
        Silence that ends the banner (s).
    max_resends : int
        How often one line may be sent again before it is a fault.
    """

    def __init__(self, rig: RigSpec, port: str, position: Mapping[str, float] | None, *,
                 timeout_s: float, boot_timeout_s: float, banner_quiet_s: float,
                 max_resends: int):
        super().__init__(rig, port, position)
        self.timeout_s = float(timeout_s)
        self.boot_timeout_s = float(boot_timeout_s)
        self.banner_quiet_s = float(banner_quiet_s)
        self.max_resends = int(max_resends)
        self.stats = MarlinStats()
        self.banner: list[str] = []
        self._parser = MarlinReplyParser()
        self._pending: deque[MarlinReply] = deque()
        self._write_lock = threading.Lock()
        self._next_line = 0
        self._halted = False
        self._stop_requested = False
        self._outstanding: deque[int | None] = deque()   # lines sent, not yet answered
        self._advanced_ok: bool | None = None   # learnt from the first ok's shape
        self._io = threading.Lock()             # held by whoever reads the port
        self._stop_lock = threading.Lock()
        self._quick_stop_answered = threading.Event()   # M410's ok came (any reader)

    # --- stop -----------------------------------------------------------------------------
    def stop(self) -> None:
        """Stop the arm: ``M410`` (quick stop: the planner's moves are dropped) at once,
        and ``M112`` if the board does not answer it within :data:`STOP_ANSWER_S`.

        Safe from another thread during a move (that move raises
        :class:`~drivers.robots.serial_link.RobotStoppedError`), and from a second caller
        while a stop is under way (it waits for that one). Returns within
        :data:`STOP_BOUND_S` whatever the port does (each write waits for room only
        until its deadline, never for the port to drain); a port that is already gone
        or takes no bytes is logged, not raised, so that the error that made the caller
        stop is the one it sees. The driver then refuses every call until a new one
        connects (after ``M112`` the board is halted until it is reset).
        """
        if self._closed:
            return
        if not self._stop_lock.acquire(blocking=False):
            if self._stop_lock.acquire(timeout=STOP_BOUND_S):   # let that stop finish
                self._stop_lock.release()
            return
        try:
            self._stop_requested = True        # before M410: no numbered line after it
            answered = False
            if not self._halted:
                try:
                    answered = self._quick_stop(time.monotonic() + STOP_ANSWER_S)
                except Exception:
                    _log.warning("%s: M410 failed", self.port, exc_info=True)
            if not answered:
                self._halted = True
                try:
                    self._write_raw(b"\nM112\n", deadline=time.monotonic() + STOP_WRITE_S)
                except Exception:
                    _log.warning("%s: M112 could not be sent", self.port, exc_info=True)
            if self._fault is None:
                self._fault = (
                    self._error(RobotStoppedError, "stopped by stop() (M410): the planned moves "
                                "were dropped, the arm stands where it was", command="M410")
                    if answered else
                    self._error(FirmwareHaltedError, "stopped by stop() (M112): the board is "
                                "halted until it is reset", command="M112"))
        finally:
            self._stop_lock.release()

    def _quick_stop(self, deadline: float) -> bool:
        """Send ``M410`` and wait until its ``ok`` (after those of the lines before it).

        The leading newline ends a line that a failed write cut off, so that the
        emergency parser reads ``M410`` on a line of its own. Whoever reads the port
        takes M410's ``ok`` (:meth:`_take_quick_stop_ok`).
        """
        self._quick_stop_answered.clear()
        self._write_raw(b"\nM410\n", answer=None, deadline=deadline)
        if not self._io.acquire(timeout=max(deadline - time.monotonic(), 0.0)):
            return False                       # a reader that does not let go: no answer
        try:
            while not self._quick_stop_answered.is_set() and time.monotonic() < deadline:
                if not self._pending:
                    self._pending.extend(self._read_some())
                while self._pending:
                    reply = self._pending.popleft()
                    if reply.kind in (ReplyKind.HALTED, ReplyKind.START):
                        return False
                    if (reply.kind is ReplyKind.OK and not self._take_quick_stop_ok(reply)
                            and self._outstanding):
                        self._outstanding.popleft()    # the ok of a line sent before M410
                    if self._quick_stop_answered.is_set():
                        break
            return self._quick_stop_answered.is_set()
        finally:
            self._io.release()

    def _take_quick_stop_ok(self, reply: MarlinReply) -> bool:
        """Whether ``reply`` is M410's ``ok``: an ok while M410 is the oldest line
        unanswered (Marlin answers lines in order). It is taken if so."""
        if not (reply.kind is ReplyKind.OK and self._outstanding
                and self._outstanding[0] is None):
            return False
        self._outstanding.popleft()
        self._quick_stop_answered.set()
        return True

    # --- connection -----------------------------------------------------------------------
    def _wait_for_boot(self) -> None:
        """Wait for ``start`` and the banner after it; give up on it after boot_timeout_s.

        The banner ends with ``banner_quiet_s`` of silence, judged only after a read
        that found nothing: a host that was itself held up (a loaded machine) finds the
        rest of the banner waiting, not a silence.
        """
        opened = time.monotonic()
        last_line: float | None = None
        while True:
            replies = self._read_some()
            for reply in replies:
                if reply.kind is ReplyKind.START:
                    self.banner = [reply.text]
                    last_line = time.monotonic()
                elif last_line is not None:
                    self.banner.append(reply.text)
                    last_line = time.monotonic()
            now = time.monotonic()
            if replies and now - opened < 2 * self.boot_timeout_s:
                continue
            if last_line is None and now - opened >= self.boot_timeout_s:
                _log.info("%s: no 'start' banner: a board without auto-reset?", self.port)
                return
            if last_line is not None and (now - last_line >= self.banner_quiet_s
                                          or now - opened >= 2 * self.boot_timeout_s):
                return

    # --- lines ----------------------------------------------------------------------------
    def _command(self, text: str, work_s: float = 0.0) -> list[str]:
        """Send one numbered line and wait for its ``ok``; returns the lines before it."""
        self._check_usable()
        if self._stop_requested:
            raise self._error(RobotStoppedError, "cut short by stop(): not sent", command=text)
        number = self._next_line
        self._next_line += 1
        return self._exchange(number, text, work_s)

    def _exchange(self, number: int, text: str, work_s: float = 0.0) -> list[str]:
        with self._io:
            return self._exchange_locked(number, text, work_s)

    def _unexplained(self, message: str) -> RobotError:
        return self._fail(self._error(UnexplainedReplyError, message))

    def _check_ok(self, reply: MarlinReply, number: int) -> None:
        """An ``ok`` must answer the outstanding line: ADVANCED_OK's N says which."""
        if self._advanced_ok is None:          # the first ok: M110's, on a fresh board
            self._advanced_ok = reply.advanced
        if reply.advanced != self._advanced_ok:
            raise self._unexplained(f"unexplained reply {reply.text!r}: this board's ok has "
                                    f"{'the' if self._advanced_ok else 'not the'} "
                                    "ADVANCED_OK shape 'ok N<line> P<planner> B<buffer>'")
        if reply.advanced and reply.line != number:
            raise self._unexplained(f"unexplained reply {reply.text!r}: it answers line "
                                    f"{reply.line}, while line {number} is outstanding")

    def _drain(self) -> None:
        """Before a line goes out: whatever came unasked must be harmless (echo, busy)."""
        try:
            waiting = self._serial.in_waiting
        except (OSError, ValueError):
            waiting = 0
        if waiting:
            self._pending.extend(self._read_some())
        while self._pending:
            reply = self._pending.popleft()
            if reply.kind in (ReplyKind.ECHO, ReplyKind.BUSY):
                continue
            if self._take_quick_stop_ok(reply):    # stop() came before this line went
                raise self._error(RobotStoppedError, "cut short by stop() (M410): not sent")
            if reply.kind is ReplyKind.START:
                raise self._restart_fault()
            if reply.kind is ReplyKind.HALTED:
                raise self._halted_fault(reply)
            raise self._unexplained(f"unexplained reply {reply.text!r} with no line "
                                    "outstanding (a stray 'ok', or noise)")

    def _exchange_locked(self, number: int, text: str, work_s: float) -> list[str]:
        """Send line ``number`` and read until its ``ok``; returns the lines before it."""
        self.last_command = text
        self._drain()
        wire = numbered_line(number, text)
        allowance = self.timeout_s + 2.0 * work_s
        self._write_line(wire, number)
        code = text.split()[0]
        line = _Line(number, text, wire, allowance, time.monotonic() + allowance,
                     wants_output=code in COMMANDS_WITH_OUTPUT,
                     reports_position=code in POSITION_REPORTERS)
        while True:
            reply = self._next_reply(line.deadline, line.allowance)
            if reply.kind is not ReplyKind.OK:
                self._take_reply(reply, line)
            elif self._take_ok(reply, line):
                return self._outcome(line)

    def _take_ok(self, reply: MarlinReply, line: _Line) -> bool:
        """An ``ok`` while ``line`` is outstanding; True when it answers the line."""
        if self._take_quick_stop_ok(reply):
            raise self._error(RobotStoppedError, "cut short by stop() (M410)")
        if line.resend_from is None:
            self._check_ok(reply, line.number)
            if self._outstanding:
                self._outstanding.popleft()
            return True
        self._resend(reply, line)
        return False

    def _resend(self, reply: MarlinReply, line: _Line) -> None:
        """The ``ok`` after a ``Resend:``: send the line again, unless that makes no sense."""
        if reply.advanced:                     # Marlin's ok after Resend is always bare
            raise self._unexplained(f"unexplained reply {reply.text!r} where the "
                                    f"bare ok after 'Resend: {line.resend_from}' belongs")
        if line.resend_from != line.number:
            raise self._fail(self._error(
                RobotProtocolError, f"the board asked for line {line.resend_from} while "
                f"only line {line.number} was outstanding: it may have reset"))
        line.resends += 1
        if line.resends > self.max_resends:
            raise self._fail(self._error(
                RobotProtocolError, f"line {line.number} was refused {line.resends} times"))
        line.resend_from = None
        self.stats.resends += 1
        self._write_line(line.wire, False)     # the same line again: still one outstanding
        line.deadline = time.monotonic() + line.allowance

    def _take_reply(self, reply: MarlinReply, line: _Line) -> None:
        """Any reply but ``ok`` while ``line`` is outstanding: note it, or raise."""
        kind = reply.kind
        if kind is ReplyKind.RESEND:
            if reply.line is None:
                raise self._fail(self._error(RobotProtocolError,
                                             f"unreadable resend request {reply.text!r}"))
            line.resend_from = reply.line
        elif kind is ReplyKind.BUSY:
            self.stats.busy += 1
        elif kind in (ReplyKind.LINE_ERROR, ReplyKind.ECHO):
            _log.debug("%s: %s", self.port, reply.text)
        elif kind in (ReplyKind.ERROR, ReplyKind.UNKNOWN_COMMAND):
            line.problem = line.problem or reply
        elif (kind in (ReplyKind.INFO, ReplyKind.POSITION) and line.wants_output
              or kind is ReplyKind.POSITION and line.reports_position):
            line.info.append(reply.text)
        else:
            raise self._reply_fault(reply, line.text)

    def _reply_fault(self, reply: MarlinReply, text: str) -> RobotError:
        """The fault that ``reply`` means while line ``text`` is outstanding."""
        kind = reply.kind
        if kind is ReplyKind.PAUSED:
            return self._fail(self._error(FirmwareError, f"the board waits for a person "
                                          f"({reply.text!r}); this driver never asks that"))
        if kind is ReplyKind.HALTED:
            if self._stop_requested:
                self._halted = True
                return self._fail(self._error(RobotStoppedError, "cut short by stop() "
                                              "(M112): the board is halted until reset"))
            return self._halted_fault(reply)
        if kind is ReplyKind.START:
            return self._restart_fault()
        if kind is ReplyKind.GARBAGE:
            return self._unexplained(f"unexplained reply {reply.text!r}: line noise")
        return self._unexplained(f"unexplained reply {reply.text!r}: {text} prints nothing")

    def _halted_fault(self, reply: MarlinReply) -> RobotError:
        self._halted = True
        return self._fail(self._error(FirmwareHaltedError, f"the board halted: {reply.text}"))

    def _restart_fault(self) -> RobotError:
        return self._fail(self._error(FirmwareRestartError, "the board restarted (it printed "
                                      "'start'): its position is lost"))

    def _outcome(self, line: _Line) -> list[str]:
        """The answered line's output, or the error the firmware reported for it."""
        if line.problem is None:
            return line.info
        raise self._fail(self._error(FirmwareError,
                                     f"the firmware answered {line.problem.text!r}"))

    def _next_reply(self, deadline: float, allowance: float) -> MarlinReply:
        while not self._pending:
            if self._stop_requested:           # stop() takes over the port and the arm
                raise self._error(RobotStoppedError, "cut short by stop() (M410)")
            if time.monotonic() >= deadline:
                raise self._fail(self._error(RobotTimeoutError,
                                             f"no answer within {allowance:.1f} s"))
            self._pending.extend(self._read_some())
        return self._pending.popleft()

    def _read_some(self) -> list[MarlinReply]:
        """One read of what the port has (waits at most READ_POLL_S); classified lines."""
        import serial

        try:
            waiting = self._serial.in_waiting
            data = self._serial.read(min(max(waiting, 1), 4096))
        except (serial.SerialException, OSError) as error:
            raise self._fail(self._error(RobotLinkError, f"the serial link failed: {error}")
                             ) from None
        replies = self._parser.feed(data) if data else []
        self.stats.replies += len(replies)
        return replies

    def _write_line(self, wire: bytes, answer: int | bool) -> None:
        """Write a numbered line (``answer``: its number, False for a resend), unless a
        stop was asked for."""
        self.stats.lines_sent += 1
        try:
            self._write_raw(wire, answer=answer, unless_stopped=True)
        except RobotStoppedError:
            raise
        except RobotError as error:
            raise self._fail(error) from None

    def _write_raw(self, data: bytes, answer: int | None | bool = False, *,
                   deadline: float | None = None, unless_stopped: bool = False) -> None:
        """Write ``data`` whole by ``deadline`` (default :data:`WRITE_TIMEOUT_S` from now).

        ``answer`` (a line number, None for an unnumbered line) is counted as
        outstanding in the same breath, False for nothing to count. With
        ``unless_stopped`` nothing goes out once stop() was asked for: stop() sets
        that before it writes M410 under the same lock, so no line follows M410.
        """
        import serial

        if deadline is None:
            deadline = time.monotonic() + WRITE_TIMEOUT_S
        if not self._write_lock.acquire(timeout=max(deadline - time.monotonic(), 0.0)):
            raise self._error(RobotLinkError, "the port is still busy with another write")
        try:
            if unless_stopped and self._stop_requested:
                raise self._error(RobotStoppedError, "cut short by stop(): not sent")
            if answer is not False:
                self._outstanding.append(answer)
            send_whole(self._serial, self._write_fd, data, deadline)
        except (serial.SerialException, OSError) as error:
            raise self._error(RobotLinkError, f"the serial link failed: {error}") from None
        finally:
            self._write_lock.release()

    def _emergency_stop_on_fault(self) -> None:
        if not self._closed:                   # on a line of its own, as in stop()
            self._write_raw(b"\nM112\n", deadline=time.monotonic() + STOP_WRITE_S)

