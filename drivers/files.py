"""Files a command writes: atomically, and in folders that know which files are theirs.

Two promises every command keeps:

- A file is written through a temporary file in the same folder, flushed to disk
  and renamed (:func:`write_atomically`), so a reader, a ``kill -9`` or a power cut
  sees the old file or the new one, never half of one.
- A folder a command writes into keeps a manifest of the files it wrote there
  (:class:`OwnedFolder`), each name added *before* its file is written. Replacing a
  folder (``run --overwrite``) removes exactly those files and refuses, naming it,
  when the folder holds anything else; writing into a folder (``record
  --overwrite``) never replaces a file that is not in the manifest.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path

from drivers.errors import DriverError

TEMPORARY_PREFIX = "."           # temporary files of write_atomically start with it
MANIFEST_NAME = ".pointgrasp-files"


class ForeignFileError(DriverError):
    """A folder holds a file that the command did not write, so it will not touch it."""


def write_atomically(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder, flushed to
    disk, and a rename, so that readers (and a run killed midway, or a power cut) see
    the whole file or none of it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f"{TEMPORARY_PREFIX}{path.name}.",
                               suffix=path.suffix)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)       # mkstemp's 0600 would hide results from others
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: str | os.PathLike, document, indent: int | None = 1) -> None:
    """Write ``document`` as JSON (strict: no NaN) to ``path`` atomically."""
    text = json.dumps(document, indent=indent, allow_nan=False)
    write_atomically(path, (text + "\n").encode())


# mkstemp's names: the prefix, 8 characters of its alphabet, the suffix.
_TEMPORARY_NAME = re.compile(r"\.(?P<name>.+)\.[a-z0-9_]{8}(?P<suffix>\.[^.]*)?")


def temporary_target(name: str) -> str | None:
    """The file name whose :func:`write_atomically` (or ``calibration.store``'s write,
    which names its temporary files the same way) left the temporary file ``name``
    behind, or None when ``name`` is not shaped exactly like one."""
    match = _TEMPORARY_NAME.fullmatch(name)
    if match is None or Path(match["name"]).suffix != (match["suffix"] or ""):
        return None
    return match["name"]


class OwnedFolder:
    """A folder with a manifest of the files (and sub-folders) a command wrote in it.

    The manifest, ``root/.pointgrasp-files``, holds one JSON string per line: a path
    relative to ``root`` (a sub-folder ends in ``/``). A name is appended and flushed
    to disk before its file is written, so after any interruption every file of ours
    is listed (a line torn by the interruption named a file not yet begun).

    Parameters
    ----------
    root : path
        The folder (created on the first :meth:`claim`).
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self.manifest = self.root / MANIFEST_NAME
        self._owned: set[str] | None = None

    # --- what is ours --------------------------------------------------------------------
    def owned(self) -> set[str]:
        """Relative paths listed in the manifest (sub-folders end in ``/``)."""
        if self._owned is None:
            self._owned = set()
            try:
                lines = self.manifest.read_bytes().splitlines()
            except FileNotFoundError:
                lines = []
            for line in lines:
                try:
                    name = json.loads(line)
                except (ValueError, RecursionError):   # RecursionError: a hostile line
                    continue                    # a line torn by an interruption
                if isinstance(name, str):
                    self._owned.add(name)
        return self._owned

    def _relative(self, path: str | os.PathLike) -> str:
        relative = Path(os.path.relpath(path, self.root))
        if ".." in relative.parts or relative == Path("."):
            raise ForeignFileError(f"{path} is not inside {self.root}")
        return relative.as_posix()

    def claim(self, path: str | os.PathLike) -> Path:
        """List ``path`` (inside the folder) as ours before it is written; returns it.

        Raises
        ------
        ForeignFileError
            When a file that is not ours already lies at ``path`` (it is never replaced).
        """
        relative = self._relative(path)
        owned = self.owned()
        if relative in owned:
            return self.root / relative
        target = self.root / relative
        if os.path.lexists(target):
            raise ForeignFileError(f"{target} exists and was not written by pointgrasp: "
                                   f"it is not replaced (move it away, or choose another "
                                   f"folder)")
        new = []
        parts = relative.split("/")
        for depth in range(1, len(parts)):
            folder = "/".join(parts[:depth]) + "/"
            if folder not in owned and not (self.root / folder).exists():
                new.append(folder)
        new.append(relative)
        self.root.mkdir(parents=True, exist_ok=True)
        with open(self.manifest, "ab") as handle:
            handle.write(b"".join(json.dumps(name).encode() + b"\n" for name in new))
            handle.flush()
            os.fsync(handle.fileno())
        owned.update(new)
        target.parent.mkdir(parents=True, exist_ok=True)
        return target

    def write(self, path: str | os.PathLike, data: bytes) -> Path:
        """:meth:`claim` ``path``, then :func:`write_atomically` ``data`` to it."""
        target = self.claim(path)
        write_atomically(target, data)
        return target

    def write_json(self, path: str | os.PathLike, document, indent: int | None = 1) -> Path:
        """:meth:`claim` ``path``, then :func:`write_json` ``document`` to it."""
        target = self.claim(path)
        write_json(target, document, indent)
        return target

    # --- replacing the folder ------------------------------------------------------------
    def foreign(self) -> list[Path]:
        """Everything under the folder that is not ours (symbolic links are not followed)."""
        if not self.root.exists():
            return []
        owned = self.owned()
        found = []
        for folder, dirs, files in os.walk(self.root):
            relative_folder = Path(folder).relative_to(self.root).as_posix()
            prefix = "" if relative_folder == "." else relative_folder + "/"
            names_here = {name.removeprefix(prefix) for name in owned if name.startswith(prefix)}
            for name in sorted(files):
                relative = prefix + name
                if relative == MANIFEST_NAME or relative in owned or \
                        temporary_target(name) in names_here:
                    continue
                found.append(Path(folder) / name)
            for name in sorted(dirs):
                if prefix + name + "/" not in owned:
                    found.append(Path(folder) / name)
            dirs[:] = [d for d in dirs if prefix + d + "/" in owned]
        return found

    def check_replaceable(self) -> None:
        """Raise :class:`ForeignFileError` naming the first file that is not ours."""
        foreign = self.foreign()
        if foreign:
            more = f" (and {len(foreign) - 1} more)" if len(foreign) > 1 else ""
            raise ForeignFileError(
                f"{foreign[0]} was not written by pointgrasp{more}: --overwrite removes only "
                f"the files of an earlier run from {self.root}; move it away first")

    def clear(self) -> None:
        """Remove every file and sub-folder of ours, then the manifest; the folder stays.

        Raises
        ------
        ForeignFileError
            When the folder holds anything else; then nothing is removed.
        """
        self.check_replaceable()
        for folder, _dirs, files in os.walk(self.root, topdown=False):
            for name in files:
                if Path(folder, name) != self.manifest:
                    os.unlink(Path(folder, name))
            if Path(folder) != self.root:
                os.rmdir(folder)
        self.manifest.unlink(missing_ok=True)
        self._owned = set()
