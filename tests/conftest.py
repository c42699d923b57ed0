"""Shared fixtures: the real data folder (tests skip without it) and synthetic datasets."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from drivers.dataset import DatasetWriter
from drivers.frames import Intrinsics
from drivers.synthetic import ASTRA_INTRINSICS, random_tabletop, render

# Property tests draw the same examples on every run (no example database, a derandomised
# search) and never fail on the machine's speed (no deadline, no too-slow health check): a
# test that can fail by chance is a defect. HYPOTHESIS_PROFILE=explore searches afresh.
settings.register_profile("repeatable", derandomize=True, database=None, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "repeatable"))

# Any JSON document, NaN and infinities included: what a hostile file can hold.
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=6),
    lambda children: st.lists(children, max_size=4)
    | st.dictionaries(st.text(max_size=4), children, max_size=4),
    max_leaves=30)

REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


def realdata(name: str) -> Path:
    """Path of a real-data folder; skips the test when it is absent."""
    path = REALDATA / name
    if not path.is_dir():
        pytest.skip(f"{path} is absent")
    return path


def write_synthetic_dataset(root: Path, frames: int, seed: int = 0, objects: int = 4,
                            intrinsics: Intrinsics = ASTRA_INTRINSICS) -> dict:
    """A synthetic dataset in the project layout; returns its truth per frame id."""
    writer = DatasetWriter(root, intrinsics)
    truth = {}
    for index in range(frames):
        rng = np.random.default_rng([seed, index])
        scene = random_tabletop(rng, objects)
        frame_id = f"{index:06d}"
        writer.write(render(scene, intrinsics, rng=rng, frame_id=frame_id))
        truth[frame_id] = scene.truth()
    (root / "truth.json").write_text(json.dumps({"frames": truth}))
    return truth


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synthetic")
    write_synthetic_dataset(root, frames=3, seed=7)
    return root


# Test files that run simulated boards of the real firmware (each needs a whole core):
# one xdist worker runs them all, one after the other, so that at most one board runs
# while the other worker's timing-bound driver tests run beside it. Every other file
# is a group of its own, as ``--dist loadfile`` would make it.
BOARD_FILES = frozenset({
    "test_boards.py", "test_marlin_real.py", "test_marlin_parity.py", "test_dobot_real.py",
    "test_fault_proxy_marlin.py", "test_arduino_port.py", "test_pin_follower.py"})


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group("boards" if name in BOARD_FILES
                                                else str(item.path)))

