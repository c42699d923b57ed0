"""Typed errors of the perception and control layers."""


class PointgraspError(Exception):
    """Base class of every error raised by :mod:`pointgrasp`."""


class ParameterError(PointgraspError, ValueError):
    """A parameter is out of its range."""


class PerceptionError(PointgraspError):
    """A frame could not be interpreted."""


class NoDepthError(PerceptionError):
    """The frame has (almost) no valid depth inside the working range."""


class NoPlaneError(PerceptionError):
    """No supporting plane was found in the frame."""


class UsageError(PointgraspError, ValueError):
    """Bad command-line arguments (a command prints it on one line and exits 2)."""


class Interrupted(KeyboardInterrupt):
    """SIGTERM or SIGINT arrived: the command stops the robot, keeps its record and exits.

    A ``KeyboardInterrupt``, so that every ``except Exception`` lets it through to the
    clean-up that stops the robot. ``str()`` is the signal's name (``"SIGTERM"``).
    """

    def __init__(self, signal_name: str) -> None:
        super().__init__(signal_name)
        self.signal_name = signal_name

    @property
    def exit_code(self) -> int:
        """130 for Ctrl-C (the shell's 128 + SIGINT), 1 for SIGTERM (the run stopped)."""
        return 130 if self.signal_name == "SIGINT" else 1
