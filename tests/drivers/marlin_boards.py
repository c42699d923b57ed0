"""What the tests on the real Marlin 2.1.2.1 share: the rig, its units, the board, its pins.

The board is built from the firmware bundle (:mod:`drivers.sim.boards`, cached) with the
settings ``marlin-config`` derives from the VICRA rig file; a test skips with the reason
when the bundle or a Debian package is missing. Pins are read from the board's status
file once it was rewritten after the call, never after a fixed sleep.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from drivers.robots.marlin_config import marlin_settings, render_settings
from drivers.sim import load_rig
from drivers.sim.boards import Board, BoardUnavailable, build_marlin

RIG = load_rig("vicra")
AXES = {"shoulder": "X", "elbow": "Y", "z": "Z"}
SPU = {j.name: j.steps_per_unit * (math.pi / 180 if j.unit == "rad" else 1e-3)
       for j in RIG.joints}                                   # steps per deg or mm
KILLED = "Error:Printer halted. kill() called!"
# A reply's wait beyond the work it waits for: only a hang may reach it (a board on a
# loaded machine runs far slower than real time). Tests of silence pass their own.
TIMEOUT_S = 30.0


def start_board(advanced_ok: bool, uart_log: bool = False) -> Board:
    """A running real Marlin for VICRA; ``uart_log`` copies its serial output to a file
    (:func:`uart_lines`), the whole boot banner included. Skips when unavailable."""
    try:
        out = build_marlin(render_settings(marlin_settings(RIG, advanced_ok=advanced_ok)))
        env = {"MARLIN_SIM_UART_DEBUG": "1"} if uart_log else None
        return Board([str(out / "marlin_sim"), str(out / "Marlin.elf")], env=env)
    except BoardUnavailable as error:
        pytest.skip(f"real Marlin unavailable: {error}")


BOOT_SIM_S = 3.0        # simulated seconds by which Marlin has printed its whole banner (~1 s)


def booted(board: Board) -> None:
    """Wait until the board has finished booting (its banner printed), however slowly
    a loaded machine runs it: a driver connecting after this sees no banner."""
    board.wait_status(lambda status: float(status.get("sim", 0.0)) > BOOT_SIM_S, timeout=120.0)


def uart_lines(board: Board) -> list[str]:
    """What the firmware printed since its last (re)start, with the harness's own notes
    between (a board from ``start_board(..., uart_log=True)``)."""
    text = (Path(board.status_path).parent / "stderr").read_text(errors="replace")
    return [line.strip() for line in text.splitlines()]


def pins(board) -> dict:
    """The board's status once rewritten after this call (what the pins did so far)."""
    first = board.status()
    return board.wait_status(lambda s: s["real"] >= first["real"] + 0.25, timeout=20.0)


def steps(status) -> dict[str, int]:
    return {name: status[axis]["steps"] for name, axis in AXES.items()}


def settled(board) -> dict[str, int]:
    """The step counts once two status writes 0.25 s apart agree (the steppers stand)."""
    last = steps(pins(board))
    for _ in range(100):
        now = steps(pins(board))
        if now == last:
            return now
        last = now
    raise AssertionError(f"the steppers never came to rest: {last}")
