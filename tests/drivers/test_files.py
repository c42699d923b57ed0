"""Files a command writes: atomic writes, and folders that remove only their own files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.files import MANIFEST_NAME, ForeignFileError, OwnedFolder, write_json


def test_a_folder_removes_exactly_its_own_files(tmp_path):
    folder = OwnedFolder(tmp_path / "run")
    folder.write(tmp_path / "run" / "log.txt", b"log\n")
    folder.write_json(tmp_path / "run" / "frames" / "depth" / "0001.png", {"not": "png"})
    folder.write_json(tmp_path / "run" / "run.json", {"picks": []})
    assert folder.foreign() == []
    folder.clear()
    assert sorted(os.listdir(tmp_path / "run")) == []


def test_a_foreign_file_anywhere_refuses_the_whole_clear(tmp_path):
    root = tmp_path / "run"
    folder = OwnedFolder(root)
    folder.write(root / "frames" / "color" / "a.png", b"ours")
    (root / "frames" / "notes.txt").write_text("the user's")
    (root / "empty").mkdir()
    with pytest.raises(ForeignFileError, match=r"empty was not written .*and 1 more"):
        OwnedFolder(root).clear()
    # Nothing was removed, ours included: the refusal comes before any deletion.
    assert (root / "frames" / "notes.txt").read_text() == "the user's"
    assert (root / "frames" / "color" / "a.png").read_bytes() == b"ours"
    assert {p.name for p in OwnedFolder(root).foreign()} == {"notes.txt", "empty"}


def test_a_foreign_file_is_never_replaced(tmp_path):
    (tmp_path / "camera.json").write_text("{}")
    with pytest.raises(ForeignFileError, match="camera.json"):
        OwnedFolder(tmp_path).write_json(tmp_path / "camera.json", {"fx": 1})
    assert (tmp_path / "camera.json").read_text() == "{}"
    assert not (tmp_path / MANIFEST_NAME).exists()
    with pytest.raises(ForeignFileError, match="not inside"):
        OwnedFolder(tmp_path / "a").claim(tmp_path / "b.txt")


def test_leftovers_of_an_interrupted_write_and_a_torn_manifest_are_ours(tmp_path):
    folder = OwnedFolder(tmp_path)
    folder.write(tmp_path / "frames" / "run.json", b"{}")
    # A write killed before its rename leaves its temporary file; a kill while the
    # manifest grew leaves half a line (naming a file not yet begun).
    (tmp_path / "frames" / ".run.json.k2j3h4_x.json").write_bytes(b"{")
    with open(tmp_path / MANIFEST_NAME, "ab") as handle:
        handle.write(b'"frames/late')
    assert OwnedFolder(tmp_path).foreign() == []
    # A hidden file of the user's that merely starts like one is not ours.
    (tmp_path / "frames" / ".run.json.bak").write_text("mine")
    assert [p.name for p in OwnedFolder(tmp_path).foreign()] == [".run.json.bak"]
    (tmp_path / "frames" / ".run.json.bak").unlink()
    OwnedFolder(tmp_path).clear()
    assert os.listdir(tmp_path) == []


@settings(max_examples=40, deadline=None)
@given(st.lists(st.lists(st.sampled_from(["a", "b", "c.png", "ü d", ".x"]), min_size=1,
                         max_size=3), min_size=1, max_size=6),
       st.integers(min_value=-1, max_value=5))
def test_clear_is_exact_for_any_tree(tmp_path_factory, paths, foreign_index):
    """Whatever files a command wrote, clear removes them all; one foreign file, wherever
    it lies, stops it."""
    root = tmp_path_factory.mktemp("tree")
    folder = OwnedFolder(root)
    written = []
    for parts in paths:
        target = root.joinpath(*parts)
        try:
            folder.write(target, b"x")
            written.append(target)
        except (ForeignFileError, IsADirectoryError, NotADirectoryError, FileExistsError):
            pass                        # a name already used as a folder, or the reverse
    if 0 <= foreign_index < len(written):
        stranger = written[foreign_index].parent / "stranger"
        if not stranger.exists():
            stranger.write_bytes(b"keep me")
            with pytest.raises(ForeignFileError):
                OwnedFolder(root).clear()
            assert stranger.read_bytes() == b"keep me"
            return
    OwnedFolder(root).clear()
    assert os.listdir(root) == []


_WRITER = """
import sys
from drivers.files import write_json
path = sys.argv[1]
print("ready", flush=True)
n = 0
while True:
    n += 1
    write_json(path, {"n": n, "payload": "x" * 200_000})
"""


def test_kill_9_at_any_moment_leaves_the_old_file_or_the_new_one(tmp_path):
    path = tmp_path / "doc.json"
    write_json(path, {"n": 0, "payload": ""})
    for delay in (0.0, 0.01, 0.03, 0.05, 0.11, 0.2):
        writer = subprocess.Popen([sys.executable, "-c", _WRITER, str(path)],
                                  stdout=subprocess.PIPE, text=True)
        assert writer.stdout.readline() == "ready\n"
        time.sleep(delay)
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        document = json.loads(path.read_text())          # whole, never torn
        assert set(document) == {"n", "payload"}
