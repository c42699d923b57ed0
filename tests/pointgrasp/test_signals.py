"""SIGTERM and SIGINT: the first stops the command once, nothing cuts the stop short."""

from __future__ import annotations

import json
import signal
import threading
import time

import pytest

from drivers.rigs import load_rig
from drivers.sim import SimRig
from pointgrasp.errors import Interrupted
from pointgrasp.tasks.rigs import OpenRig
from pointgrasp.tasks.run import GraspRun
from pointgrasp.tasks.signals import signals_deferred, stop_on_signals


def _signal_self(number: int) -> None:
    """Deliver ``number`` to this (the main) thread; the sleep lets its handler run."""
    signal.pthread_kill(threading.get_ident(), number)
    time.sleep(0.05)


def test_a_second_signal_does_not_cut_the_stop_short():
    """The first SIGTERM raises once; during the clean-up further signals are only noted."""
    before = signal.getsignal(signal.SIGTERM)
    stopped = []
    with pytest.raises(Interrupted) as caught, stop_on_signals():
        try:
            signal.pthread_kill(threading.get_ident(), signal.SIGTERM)
            time.sleep(10)                   # the handler interrupts the wait at once
        finally:
            # The clean-up: a second SIGTERM and a Ctrl-C arrive while it runs.
            _signal_self(signal.SIGTERM)
            _signal_self(signal.SIGINT)
            stopped.append(True)
    assert stopped == [True]
    assert caught.value.signal_name == "SIGTERM" and caught.value.exit_code == 1
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_signal_during_a_deferred_block_comes_after_it():
    finished = []
    with pytest.raises(Interrupted) as caught, stop_on_signals():
        with signals_deferred():
            _signal_self(signal.SIGINT)
            finished.append(True)            # not cut short
        time.sleep(10)                       # delivered again here, at once
    assert finished == [True] and caught.value.exit_code == 130


def test_a_signal_inside_a_grasp_run_stops_the_arm_and_keeps_the_record(tmp_path):
    """What `experiment grasp` and the API get: leaving the run on a signal stops the arm
    and run.json says why."""
    rig = load_rig("vicra")
    sim = SimRig(rig, seed=0, objects=0, targets=0)
    with pytest.raises(Interrupted), stop_on_signals(), \
            GraspRun(OpenRig(rig, sim.robot, sim.camera, sim), tmp_path / "run") as run:
        _signal_self(signal.SIGTERM)
    assert sim.arm.halted
    assert json.loads((tmp_path / "run" / "run.json").read_text())["stopped"] == {
        "reason": "SIGTERM"}
    assert run.stopped == "SIGTERM"
    sim.close()
