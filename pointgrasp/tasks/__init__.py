"""Tasks: what a user runs on a rig: the calibration procedure, jogging, the grasp run.

Opens rigs (:mod:`pointgrasp.tasks.rigs`) and composes control, markers and perception.
"""
