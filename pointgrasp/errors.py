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
