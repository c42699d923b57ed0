"""The real firmware on simulated boards: Marlin for a RAMPS 1.4, open-dobot for the Dobot.

The firmware bundle (``$POINTGRASP_FIRMWARE``, else ``../shared/firmware``
beside the repository; its README tells the rest) builds Marlin 2.1.2.1 and
open-dobot 1.2.2 from their own sources and runs them on a simulated
ATmega2560 (libsimavr) with the serial port on a pseudo-terminal. This module
builds them on demand into a cache folder keyed by the bundle's files and the
settings (``$XDG_CACHE_HOME/pointgrasp/firmware/<key>``, rebuilt only when
either changes; a lock file makes two processes building at once safe) and runs
a board as a :class:`Board`::

    with marlin_board(settings) as board:      # settings: the bundle's settings format
        link = open_serial(board.port)          # any driver, as on a USB port
        board.status()["X"]["pulses"]           # STEP pulses counted at the pins

A board that is not there (no bundle, a Debian package missing) raises
:class:`BoardUnavailable` with a one-line reason, so tests can skip on it.
"""

from __future__ import annotations

import ctypes
import fcntl
import hashlib
import os
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import drivers
from drivers.errors import DriverError

__all__ = [
    "Board", "BoardUnavailable", "DOBOT_PACKAGES", "FirmwareBuildError", "MARLIN_PACKAGES",
    "build_dobot", "build_marlin", "cache_dir", "cache_root", "dobot_board", "firmware_bundle",
    "marlin_board", "missing_packages", "parse_status",
]

# The Debian packages the bundle's README names, and how to tell each is installed.
_PACKAGE_PROBES: dict[str, Callable[[], bool]] = {
    "gcc-avr": lambda: shutil.which("avr-g++") is not None,
    "binutils-avr": lambda: shutil.which("avr-objcopy") is not None,
    "avr-libc": lambda: Path("/usr/lib/avr/include/avr/io.h").is_file(),
    "arduino-core-avr": lambda: Path("/usr/share/arduino/hardware/arduino/avr/cores").is_dir(),
    "libsimavr-dev": lambda: Path("/usr/include/simavr/sim_avr.h").is_file(),
    "libsimavrparts1": lambda: any(Path("/usr/lib").glob("*/libsimavrparts.so.1"))
    or Path("/usr/lib/libsimavrparts.so.1").is_file(),
    "gcc": lambda: shutil.which("gcc") is not None,
    "make": lambda: shutil.which("make") is not None,
    "python3": lambda: shutil.which("python3") is not None,
}
MARLIN_PACKAGES = ("gcc-avr", "avr-libc", "binutils-avr", "arduino-core-avr", "libsimavr-dev",
                   "libsimavrparts1", "gcc", "make", "python3")
DOBOT_PACKAGES = ("gcc-avr", "avr-libc", "binutils-avr", "libsimavr-dev", "libsimavrparts1",
                  "gcc")
_BOOT_TIMEOUT_S = 20.0       # until the harness prints its PTY line (a loaded machine)
_STOP_TIMEOUT_S = 5.0        # SIGTERM to exit; it writes its status first


class BoardUnavailable(DriverError):
    """The simulated board cannot be had here: no firmware bundle, or a Debian package missing."""


class FirmwareBuildError(DriverError):
    """The bundle's build script failed (for Marlin: its sanity checks refused the settings)."""


# ----------------------------------------------------------------------------- the bundle

def firmware_bundle() -> Path:
    """The firmware bundle's folder: ``$POINTGRASP_FIRMWARE``, else ``../shared/firmware``.

    Raises
    ------
    BoardUnavailable
        When the folder, or its build scripts, are absent.
    """
    env = os.environ.get("POINTGRASP_FIRMWARE")
    beside = Path(drivers.__file__).resolve().parents[2] / "shared" / "firmware"
    where = Path(env) if env else beside
    if not where.is_dir():
        how = "from $POINTGRASP_FIRMWARE" if env else "set $POINTGRASP_FIRMWARE"
        raise BoardUnavailable(f"no firmware bundle at {where} ({how})")
    for name in ("build.sh", "build-dobot.sh"):
        if not (where / name).is_file():
            raise BoardUnavailable(f"the firmware bundle at {where} has no {name}")
    return where


def missing_packages(packages: Sequence[str] = MARLIN_PACKAGES) -> list[str]:
    """The Debian packages of ``packages`` that do not look installed here."""
    return [name for name in packages if not _PACKAGE_PROBES[name]()]


def cache_root() -> Path:
    """Where builds are cached: ``$XDG_CACHE_HOME/pointgrasp/firmware`` (``~/.cache`` default)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "pointgrasp" / "firmware"


# The bundle's files each build reads: a change to any of them rebuilds.
_SOURCES = {
    "marlin": ("build.sh", "configure.py", "marlin-2.1.2.1.tar.gz", "harness/marlin_sim.c"),
    "dobot": ("build-dobot.sh", "open-dobot-1.2.2.tar.gz", "harness/dobot_sim.c"),
}


def cache_dir(kind: str, settings: str | None = None) -> Path:
    """The cache folder of a ``kind`` (marlin, dobot) build with ``settings``.

    Keyed by the bundle's files and the settings' meaning: comments and blank
    lines do not change the firmware, so they do not change the key.
    """
    bundle = firmware_bundle()
    digest = hashlib.sha256()
    for name in _SOURCES[kind]:
        digest.update(name.encode() + b"\0" + (bundle / name).read_bytes() + b"\0")
    lines = (line.split("#", 1)[0].strip() for line in (settings or "").splitlines())
    digest.update("\n".join(line for line in lines if line).encode())
    return cache_root() / f"{kind}-{digest.hexdigest()[:20]}"


def _build(script: str, kind: str, settings: str | None, products: Sequence[str],
           packages: Sequence[str]) -> Path:
    """Run the bundle's ``script`` into the cache folder for this bundle and settings."""
    bundle = firmware_bundle()
    missing = missing_packages(packages)
    if missing:
        raise BoardUnavailable(f"the simulated {kind} board needs the Debian package(s) "
                               f"{' '.join(missing)} (apt-get install {' '.join(missing)})")
    out = cache_dir(kind, settings)
    done = out / ".complete"
    if done.is_file() and all((out / p).is_file() for p in products):
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out.parent / f"{out.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)       # a second builder waits, then finds it done
        if done.is_file() and all((out / p).is_file() for p in products):
            return out
        out.mkdir(exist_ok=True)
        args = [str(bundle / script), str(out)]
        if settings is not None:
            (out / "settings.txt").write_text(settings, encoding="utf-8")
            args.append(str(out / "settings.txt"))
        proc = subprocess.run(args, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            lines = (proc.stderr.strip() or proc.stdout.strip() or "no output").splitlines()
            error = BoardUnavailable if proc.returncode == 2 else FirmwareBuildError
            raise error(f"{script} failed: {' | '.join(lines[-4:])}")
        done.write_text(proc.stdout, encoding="utf-8")
    return out


def build_marlin(settings: str) -> Path:
    """Build Marlin with ``settings`` (the bundle's settings format), cached; its folder.

    The folder holds ``Marlin.elf``, ``marlin_sim``, ``configure.log`` and
    ``make.log``. About 80 s on 2 cores the first time, then instant.

    Raises
    ------
    BoardUnavailable
        No bundle, or a Debian package missing (named).
    FirmwareBuildError
        The settings name an unknown option or Marlin's sanity checks refuse them.
    """
    return _build("build.sh", "marlin", settings, ("Marlin.elf", "marlin_sim"), MARLIN_PACKAGES)


def build_dobot() -> Path:
    """Build open-dobot 1.2.2 (both variants) and its harness, cached; its folder."""
    return _build("build-dobot.sh", "dobot", None,
                  ("dobot-fpga.elf", "dobot-ramps.elf", "dobot_sim"), DOBOT_PACKAGES)


# ----------------------------------------------------------------------------- the status

def _number(text: str) -> int | float | str:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_status(line: str) -> dict[str, object]:
    """The harness's status line as a dict.

    ``X:steps=N,pulses=N,dir=D,en=E`` becomes ``{"X": {"steps": N, ...}}``
    (likewise ``Y``, ``Z``, ``E0``, and the Dobot's ``base``, ``rear``,
    ``fore``); ``S0:us=W`` becomes ``{"S0": W}``, the last servo pulse's width
    in microseconds (0 before the first); ``name=value`` fields stay flat
    (numbers as int or float, the rest as text).
    """
    status: dict[str, object] = {}
    for token in line.split():
        name, colon, fields = token.partition(":")
        if colon and "=" in fields and "=" not in name:
            values = {k: _number(v) for k, _, v in (f.partition("=") for f in fields.split(","))}
            status[name] = values["us"] if list(values) == ["us"] else values
        elif "=" in token:
            key, _, value = token.partition("=")
            status[key] = _number(value)
    return status


# ----------------------------------------------------------------------------- a board

_PR_SET_PDEATHSIG = 1


try:                          # loaded here: the child of a threaded parent must not load it
    _LIBC = ctypes.CDLL(None, use_errno=True)
except OSError:
    _LIBC = None


def _die_with_parent() -> None:
    """In the harness's process before exec: SIGTERM when the thread that started it
    ends (Linux's ``PR_SET_PDEATHSIG`` is per thread; its owner's threads live as long
    as the board does).

    A board whose owner is killed (a test runner's worker, ``kill -9``) would go on
    running, a whole core each, for ever.
    """
    if _LIBC is not None:
        _LIBC.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)

class Board:
    """One simulated board's process: its serial port (a pty) and its status file.

    Parameters
    ----------
    argv
        The harness's command line before the status file (``[marlin_sim, ELF]``).
    env
        Extra environment variables for the harness.

    ``restart()`` gives a new process, a fresh board (as a reset: the pty,
    hence :attr:`port`, changes). Use as a context manager, or ``close()``.
    """

    def __init__(self, argv: Sequence[str], env: Mapping[str, str] | None = None) -> None:
        self._argv = list(argv)
        self._env = {**os.environ, **(env or {})}
        self._dir = tempfile.TemporaryDirectory(prefix="pointgrasp-board-")
        self.status_path = Path(self._dir.name) / "status"
        self._proc: subprocess.Popen[bytes] | None = None
        self.port = ""
        self._start()

    def _start(self) -> None:
        self.status_path.unlink(missing_ok=True)
        stdout = Path(self._dir.name) / "stdout"
        stderr = Path(self._dir.name) / "stderr"
        # stdout into a file, not a pipe, so nothing can block the harness later
        with open(stdout, "wb") as out, open(stderr, "wb") as err:
            self._proc = subprocess.Popen([*self._argv, str(self.status_path)], stdout=out,
                                          stderr=err, stdin=subprocess.DEVNULL, env=self._env,
                                          preexec_fn=_die_with_parent)
        deadline = time.monotonic() + _BOOT_TIMEOUT_S
        while time.monotonic() < deadline:
            for line in stdout.read_text(errors="replace").splitlines():
                if line.startswith("PTY "):
                    self.port = line[4:].strip()
                    return
            if self._proc.poll() is not None:
                break
            time.sleep(0.02)
        tail = stderr.read_text(errors="replace").strip().splitlines()[-3:]
        self.close()
        raise BoardUnavailable(f"the simulated board did not start ({self._argv[0]}): "
                               f"{' | '.join(tail) or 'no PTY line'}")

    @property
    def alive(self) -> bool:
        """Whether the harness still runs."""
        return self._proc is not None and self._proc.poll() is None

    def status(self, timeout: float = 5.0) -> dict[str, object]:
        """The status file (rewritten every 0.1 s of real time), parsed by :func:`parse_status`.

        Waits up to ``timeout`` (s) for the first write after a start.
        """
        deadline = time.monotonic() + timeout
        while True:
            try:
                text = self.status_path.read_text(errors="replace").strip()
            except FileNotFoundError:
                text = ""
            if text:
                return parse_status(text)
            if time.monotonic() > deadline:
                raise DriverError(f"the simulated board wrote no status within {timeout} s")
            time.sleep(0.02)

    def wait_status(self, predicate: Callable[[dict[str, object]], bool],
                    timeout: float) -> dict[str, object]:
        """Poll the status until ``predicate`` holds (returns it) or ``timeout`` s pass (raises)."""
        deadline = time.monotonic() + timeout
        while True:
            status = self.status()
            if predicate(status):
                return status
            if time.monotonic() > deadline:
                raise DriverError(f"the board's status did not reach the condition in {timeout} s:"
                                  f" {status}")
            time.sleep(0.05)

    def restart(self) -> None:
        """A fresh board: stop the process and start a new one (a new :attr:`port`)."""
        self._stop()
        self._start()

    def _stop(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(_STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def close(self) -> None:
        """Stop the board (SIGTERM: it writes its last status) and remove its folder."""
        self._stop()
        self._dir.cleanup()

    def __enter__(self) -> Board:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def marlin_board(settings: str) -> Board:
    """A running Marlin board built with ``settings`` (see :func:`build_marlin`)."""
    out = build_marlin(settings)
    return Board([str(out / "marlin_sim"), str(out / "Marlin.elf")])


def dobot_board(variant: str = "fpga") -> Board:
    """A running open-dobot board (``fpga``: the stock Dobot), paced to the wall clock."""
    if variant not in ("fpga", "ramps"):
        raise ValueError(f"variant is fpga or ramps, not {variant!r}")
    out = build_dobot()
    return Board([str(out / "dobot_sim"), variant, str(out / f"dobot-{variant}.elf")],
                 env={"DOBOT_SIM_REALTIME": "1"})


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m drivers.sim.boards MARLIN_SETTINGS...``: build open-dobot and each Marlin."""
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    if not args:
        print("usage: python -m drivers.sim.boards MARLIN_SETTINGS_FILE...", file=sys.stderr)
        return 2
    try:
        for path in args:
            print(f"Marlin ({path}): {build_marlin(Path(path).read_text(encoding='utf-8'))}")
        print(f"open-dobot: {build_dobot()}")
    except (OSError, DriverError) as error:
        print(f"firmware: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
