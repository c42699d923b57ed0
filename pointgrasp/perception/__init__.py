"""Perception: frame -> cloud -> plane -> planar patches -> convex objects -> boxes -> grasps.

The bottom layer of :mod:`pointgrasp`; imports only :mod:`drivers` frame types.
"""
