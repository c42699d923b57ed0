"""Estimating the rig's geometry from measurements: pure numpy/scipy math on arrays.

Imports nothing of ``pointgrasp`` or ``drivers``. The hand-eye, correction and
sensor-noise methods arrive with their issues.
"""
