"""SIGTERM and SIGINT while a robot moves: stop it first, keep the record, then exit.

Python's default SIGTERM kills the process with the arm still running its queued
moves. :func:`stop_on_signals` turns the first SIGTERM or SIGINT into
:class:`~pointgrasp.errors.Interrupted`, which the clean-up that stops the robot
catches like any exception; :func:`signals_deferred` keeps a signal from cutting
short a block that must finish (stopping the arm, writing ``run.json``).
Both act only in the main thread, where Python runs signal handlers.
"""

from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager

from pointgrasp.errors import Interrupted

WATCHED = (signal.SIGTERM, signal.SIGINT)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextmanager
def stop_on_signals():
    """SIGTERM and SIGINT raise :class:`Interrupted` in the main thread, once.

    The clean-up then runs with both signals only noted, so a second signal cannot
    cut the stop short. The previous handlers come back afterwards.
    """
    if not _in_main_thread():
        yield
        return
    previous = {number: signal.getsignal(number) for number in WATCHED}

    def while_stopping(number, _frame) -> None:
        print(f"pointgrasp: {signal.Signals(number).name}: still stopping the robot",
              file=sys.stderr)

    def first(number, _frame) -> None:
        for watched in WATCHED:
            signal.signal(watched, while_stopping)
        raise Interrupted(signal.Signals(number).name)

    for number in WATCHED:
        signal.signal(number, first)
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


@contextmanager
def signals_deferred():
    """Run a block that must not be cut short; a SIGTERM or SIGINT that arrives meanwhile
    is delivered again once it has finished (so it still stops the command)."""
    if not _in_main_thread():
        yield
        return
    previous = {number: signal.getsignal(number) for number in WATCHED}
    arrived: list[int] = []
    for number in WATCHED:
        signal.signal(number, lambda number, _frame: arrived.append(number))
    try:
        yield
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)
        if arrived:
            signal.raise_signal(arrived[0])
