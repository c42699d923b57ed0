"""Grasp runs on a SCARA rig: calibrate, perceive, servo, grasp, lift, check, carry, place.

A :class:`GraspRun` drives any open rig (the simulated one or hardware through the
drivers) with the camera as its only sensor. For each object on the table it parks
the arm out of the camera's view, perceives the scene, plans a top grasp (paper 002,
section 4), servoes the marker above the grasp point (eqs 3-8, with the backlash the
camera measured compensated on each reversal), turns the tool by q4 (eq 14), opens to
the planned width plus a margin, descends, closes and lifts. Vision then checks that
the object left its place on the table (one retry when it did not), and the object is
carried to a free target marker and released; the next perception checks that it
arrived.

The stages, each a module: :mod:`.plan` (what to pick and how), :mod:`.checks` (what
is not attempted and why), :mod:`.pick` (the arm's side of each pick), :mod:`.report`
(the run folder: log, frames, overlays, calibration, ``run.json``), and :mod:`.runner`
(:class:`GraspRun`, which composes them).
"""

from pointgrasp.tasks.run.pick import fold_away
from pointgrasp.tasks.run.plan import RUN_PERCEPTION, RunParams
from pointgrasp.tasks.run.report import Pick, json_ready
from pointgrasp.tasks.run.runner import GraspRun, RunError

__all__ = ["RUN_PERCEPTION", "GraspRun", "Pick", "RunError", "RunParams", "fold_away",
           "json_ready"]
