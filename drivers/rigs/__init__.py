"""Rig descriptions (the YAML files in this folder, package data) and each arm's kinematics.

``load_rig("vicra")`` (or a path) gives a :class:`RigSpec`; forward and inverse
kinematics are in :mod:`drivers.rigs.kinematics`.
"""

from drivers.rigs.load import RIGS_DIR, load_rig, parse_rig, rig_path
from drivers.rigs.spec import TARGET_MARKER_SIZE, TARGET_MARKERS_MAX, JointSpec, RigError, RigSpec

__all__ = [
    "RIGS_DIR", "TARGET_MARKERS_MAX", "TARGET_MARKER_SIZE", "JointSpec", "RigError", "RigSpec",
    "load_rig", "parse_rig", "rig_path",
]
