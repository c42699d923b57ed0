"""Robots behind the :class:`~drivers.robots.base.Robot` protocol: VICRA on Marlin, Dobot on
open-dobot, both over a serial link. The simulated robot lives in :mod:`drivers.sim`."""
