"""Typed errors of the hardware boundary.

Every error a user can cause by handing the drivers bad input derives from
:class:`DriverError`, so a command can turn it into a one-line message.
"""


class DriverError(Exception):
    """Base class of every error raised by :mod:`drivers`."""


class DatasetError(DriverError):
    """A dataset folder is missing, malformed or unreadable as a whole."""


class FrameError(DriverError, ValueError):
    """One frame is unusable: unreadable image, wrong size or type, bad values."""


class OutOfReachError(DriverError, ValueError):
    """A point the arm cannot reach, or a tool angle beyond its limits (inverse kinematics)."""
