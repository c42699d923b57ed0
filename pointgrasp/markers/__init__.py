"""Markers: ArUco detection and pose, fusion with depth, the Kalman tracker, noise calibration.

Imports :mod:`pointgrasp.perception` (the table plane) and nothing above it.
"""
