"""Experiments on the simulated rig that reproduce and extend the papers' measurements.

``calibration_experiment`` (:mod:`.calibration`): hand-eye calibration methods side by
side. ``servo_experiment`` (:mod:`.servo`) and ``grasp_experiment`` (:mod:`.grasp`):
paper 002's servoing and grasping on the VICRA. ``dobot_experiment`` (:mod:`.dobot`):
paper 001's Tables I-III on the Dobot. What they share, the plots included, is in
:mod:`.common`.
"""

from pointgrasp.apps.experiments.calibration import calibration_experiment
from pointgrasp.apps.experiments.common import plot_cumulative, plot_outcomes
from pointgrasp.apps.experiments.dobot import dobot_experiment, dobot_grid
from pointgrasp.apps.experiments.grasp import grasp_experiment
from pointgrasp.apps.experiments.servo import servo_experiment

__all__ = ["calibration_experiment", "dobot_experiment", "dobot_grid", "grasp_experiment",
           "plot_cumulative", "plot_outcomes", "servo_experiment"]
