"""Fake firmware on a pseudo-terminal: Marlin 2.x in joint space and open-dobot.

Each fake serves one pseudo-terminal from background threads and drives a
:class:`~drivers.sim.arm.SimArm`. A serial driver opens :attr:`port` exactly as it
would open a board, ``serial.Serial(fw.port, 115200, timeout=...)``; the baud rate
is accepted and ignored.

Like an Arduino with auto-reset, the fake *boots* each time a host opens the
port, as a real board does on its DTR pulse. inotify on the pty sees every
open; without it, the fake watches for the end of the master's hang-up, which a
very quick reopen can slip past. A boot waits ``boot_delay_s``, forgets the
queues, line numbers and position belief, and starts again from the joints'
``start`` positions. Bytes the host sends during the boot wait are kept and
read after it. ``reset_on_connect=False`` gives a board without auto-reset,
which boots once, at the first connection. An arm that was halted stays halted
across boots: :meth:`SimArm.halt` latches in the simulation.

``time_scale`` is the wall-clock time the board takes per simulated second:
1.0 paces motion like a real board, 0 runs it as fast as the physics allows.
Either way, each planner block or open-dobot slice is given to the arm as one
:meth:`~drivers.sim.arm.SimArm.move_steps` call, once its wall-clock time has
passed. The physics therefore runs a move at the end of its wall-clock window,
and a move that is cancelled (M112, CMD_EMERGENCY_STOP, a reboot) before then
does not happen at all.

Modules: :mod:`.pty_server` (the pseudo-terminal, boots, pacing, faults both
fakes share); :mod:`.marlin` (:class:`FakeMarlin`) with :mod:`.gcode` (its line
format) and :mod:`.marlin_axes` (its axes); :mod:`.dobot` (:class:`FakeOpenDobot`)
with :mod:`.dobot_frames` (its frames and CRC). The fakes share no code with the
real drivers in :mod:`drivers.robots`, so they cannot agree with a driver's bugs.
"""

from drivers.sim.firmware.dobot import DOBOT_QUEUE_SIZE, FakeOpenDobot
from drivers.sim.firmware.dobot_frames import OpenDobotCommand, crc16_ccitt
from drivers.sim.firmware.marlin import BLOCK_BUFFER_SIZE, FakeMarlin

__all__ = [
    "BLOCK_BUFFER_SIZE", "DOBOT_QUEUE_SIZE", "FakeMarlin", "FakeOpenDobot",
    "OpenDobotCommand", "crc16_ccitt",
]
