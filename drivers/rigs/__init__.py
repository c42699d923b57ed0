"""Rig descriptions (the YAML files in this folder, package data) and each arm's kinematics."""
