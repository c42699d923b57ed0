"""Batch processing: outputs, failures, resuming after kill -9, the Ray executor."""

import csv
import json
import os
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from drivers.frames import Intrinsics
from pointgrasp.apps.batch import run_batch
from tests.conftest import write_synthetic_dataset

SMALL = Intrinsics.from_fov(320, 240, 60.0)


def batch(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "pointgrasp.cli", "batch", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def frame_files(out):
    """Finished frame files; hidden ones are temporary files of an interrupted write."""
    return [p for p in (out / "frames").glob("[!.]*.json")]


def frame_docs(out):
    return {p.stem: json.loads(p.read_text()) for p in frame_files(out)}


@pytest.fixture(scope="module")
def damaged(tmp_path_factory):
    """Six frames, three of them broken in different ways."""
    root = tmp_path_factory.mktemp("damaged")
    write_synthetic_dataset(root, frames=6, seed=11, objects=3, intrinsics=SMALL)
    color = root / "color" / "000001.png"
    color.write_bytes(color.read_bytes()[:500])                       # truncated PNG
    cv2.imwrite(str(root / "depth" / "000003.png"), np.ones((100, 100), np.uint16))
    (root / "color" / "000004.png").unlink()                          # no colour file
    return root


def test_bad_frames_are_reported_and_the_others_processed(damaged, tmp_path):
    out = tmp_path / "out"
    result = batch(damaged, "--out", out, "--workers", "2", "--json")
    assert result.returncode == 1, result.stderr
    assert "Traceback" not in result.stderr
    report = json.loads(result.stdout)
    assert report == {**report, "frames": 6, "processed": 3, "failed": 3, "skipped": 0}
    docs = frame_docs(out)
    assert sorted(docs) == ["000000", "000002", "000005"]
    for key, doc in docs.items():
        assert doc["id"] == key and set(doc) == {"id", "plane", "objects", "timing_ms"}
    failures = [json.loads(line) for line in (out / "failures.jsonl").read_text().splitlines()]
    reasons = {f["id"]: f["reason"] for f in failures}
    assert set(reasons) == {"000001", "000003", "000004"}
    assert "truncated" in reasons["000001"] and "differ in size" in reasons["000003"]
    assert "no colour" in reasons["000004"]
    with open(out / "summary.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [r["id"] for r in rows] == ["000000", "000002", "000005"]
    table = pq.read_table(out / "summary.parquet")
    assert table.column("id").to_pylist() == ["000000", "000002", "000005"]
    assert table.column("objects").to_pylist() == [int(r["objects"]) for r in rows]


def test_second_run_skips_what_is_done(damaged, tmp_path):
    out = tmp_path / "out"
    first = run_batch([damaged], out, workers=1, progress=False)
    stamps = {p.name: p.stat().st_mtime_ns for p in frame_files(out)}
    (out / "frames" / ".gitkeep").write_text("")            # hidden, and not the batch's
    (out / "frames" / ".000000.json.k2j3h4_x.json").write_text("{")   # a killed write's
    second = run_batch([damaged], out, workers=1, progress=False)
    assert (out / "frames" / ".gitkeep").exists()
    assert not (out / "frames" / ".000000.json.k2j3h4_x.json").exists()
    assert (first.processed, second.processed, second.skipped) == (3, 0, 3)
    assert len(second.failures) == 3                        # failures are retried
    assert {p.name: p.stat().st_mtime_ns for p in frame_files(out)} == stamps


def test_bad_arguments_exit_2(tmp_path):
    for args in ([tmp_path / "missing", "--out", tmp_path / "o"],
                 [tmp_path, "--out", tmp_path / "o"],                # no camera.json
                 [tmp_path, "--out", tmp_path / "o", "--workers", "0"],
                 [tmp_path, "--out", tmp_path / "o", "--executor", "spark"]):
        result = batch(*args)
        assert result.returncode == 2, (args, result.stderr)
        assert "Traceback" not in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def many(tmp_path_factory):
    """Enough frames for a run to be caught midway."""
    root = tmp_path_factory.mktemp("many")
    write_synthetic_dataset(root, frames=120, seed=5, objects=3, intrinsics=SMALL)
    return root


def test_a_dead_worker_stops_the_run_cleanly(many, tmp_path):
    out = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-m", "pointgrasp.cli", "batch", str(many),
                                "--out", str(out), "--workers", "2"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(frame_files(out)) < 4:
        time.sleep(0.02)
    workers = subprocess.run(["pgrep", "-P", str(process.pid), "-f", "spawn_main"],
                             capture_output=True, text=True).stdout.split()
    assert workers, "no worker process found"
    os.kill(int(workers[0]), signal.SIGKILL)           # as the OOM killer would
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 1, stderr
    assert "Traceback" not in stderr and "worker process died" in stderr
    with open(out / "summary.csv") as handle:
        assert len(list(csv.DictReader(handle))) == len(frame_files(out)) < 120
    rerun = batch(many, "--out", out, "--workers", "2", "--json")
    assert rerun.returncode == 0 and json.loads(rerun.stdout)["processed"] > 0
    assert len(frame_files(out)) == 120


def test_kill_9_midway_then_resume_gives_every_frame_once(many, tmp_path):
    data = many
    out = tmp_path / "out"
    process = subprocess.Popen([sys.executable, "-m", "pointgrasp.cli", "batch", str(data),
                                "--out", str(out), "--workers", "2"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len(frame_files(out)) < 4:
        time.sleep(0.05)
    os.killpg(process.pid, signal.SIGKILL)                 # the run and its workers
    process.wait()
    done_before = {p.stem for p in frame_files(out)}
    assert 4 <= len(done_before) < 120
    for doc in frame_docs(out).values():                   # nothing half-written
        assert set(doc) == {"id", "plane", "objects", "timing_ms"}
    result = batch(data, "--out", out, "--workers", "2", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["skipped"] >= len(done_before)
    assert report["skipped"] + report["processed"] == 120
    docs = frame_docs(out)
    assert sorted(docs) == [f"{i:06d}" for i in range(120)]
    assert not [p for p in (out / "frames").iterdir() if p.name.startswith(".")]
    with open(out / "summary.csv") as handle:
        assert sorted(r["id"] for r in csv.DictReader(handle)) == sorted(docs)


def test_ray_executor_matches_the_local_one(tmp_path):
    pytest.importorskip("ray")
    data = tmp_path / "data"
    write_synthetic_dataset(data, frames=3, seed=2, objects=3, intrinsics=SMALL)
    local = run_batch([data], tmp_path / "local", workers=2, progress=False)
    remote = run_batch([data], tmp_path / "ray", workers=2, executor="ray", progress=False)
    assert local.processed == remote.processed == 3
    a, b = frame_docs(tmp_path / "local"), frame_docs(tmp_path / "ray")
    for key in a:
        a[key].pop("timing_ms")
        b[key].pop("timing_ms")
    assert a == b


def test_damaged_frame_files_are_redone_and_other_settings_refused(damaged, tmp_path):
    out = tmp_path / "out"
    run_batch([damaged], out, workers=1, progress=False)
    (out / "frames" / "000002.json").write_text('{"id": "000002", "pla')   # cut short
    again = run_batch([damaged], out, workers=1, progress=False)
    assert (again.processed, again.skipped) == (1, 2)
    assert json.loads((out / "frames" / "000002.json").read_text())["id"] == "000002"
    result = batch(damaged, "--out", out, "--stride", "3")
    assert result.returncode == 2 and "other params" in result.stderr
    failures = (out / "failures.jsonl").read_text().splitlines()
    assert len(failures) == 3                  # the refused run forgot nothing


def test_unreachable_ray_cluster_fails_fast(damaged, tmp_path):
    pytest.importorskip("ray")
    start = time.time()
    result = batch(damaged, "--out", tmp_path / "o", "--executor", "ray",
                   "--address", "127.0.0.1:1")
    assert result.returncode == 2 and "no Ray cluster answers" in result.stderr
    assert time.time() - start < 60
    assert not (tmp_path / "o").exists()


def test_several_datasets_are_kept_apart(tmp_path):
    for name in ("left", "right"):
        write_synthetic_dataset(tmp_path / name, frames=1, seed=3, objects=2, intrinsics=SMALL)
    report = run_batch([tmp_path / "left", tmp_path / "right"], tmp_path / "out", workers=1,
                       progress=False)
    assert report.processed == 2
    assert (tmp_path / "out" / "frames" / "left" / "000000.json").is_file()
    assert json.loads((tmp_path / "out" / "frames" / "right" / "000000.json").read_text())[
        "id"] == "right/000000"


_HOLDER = """
import sys, time
from pathlib import Path
from pointgrasp.apps.batch import _exclusive
with _exclusive(Path(sys.argv[1])):
    print("holding", flush=True)
    time.sleep(600)
"""


def test_a_second_batch_on_one_out_is_refused_until_the_first_dies(damaged, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "holding\n"
        second = batch(damaged, "--out", out)
        assert second.returncode == 2
        assert f"pid {holder.pid}" in second.stderr and "in use" in second.stderr
        assert len(second.stderr.strip().splitlines()) == 1
        assert not frame_files(out)                    # it wrote nothing
    finally:
        holder.kill()                                  # kill -9: the kernel drops the lock
        holder.wait()
    after = batch(damaged, "--out", out)
    assert after.returncode == 1 and len(frame_files(out)) == 3
