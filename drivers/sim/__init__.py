"""The simulated rig: MuJoCo physics, stepper models, an RGB-D camera model, fake firmware.

``SimRig(load_rig("vicra"), seed=0)`` builds one; ``.camera`` and ``.robot`` are
the rig behind the ``Camera`` and ``Robot`` protocols, ``.arm`` is what fake
firmware drives, and the ``truth``-style methods of :class:`SimRig` give ground
truth for experiments and tests only.
"""

import os

# Offscreen rendering without a display; MuJoCo picks its GL backend when first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

from drivers.rigs import JointSpec, RigError, RigSpec, load_rig, parse_rig  # noqa: E402
from drivers.scene import SceneObject  # noqa: E402
from drivers.sim.arm import SimArm, SimHaltedError  # noqa: E402
from drivers.sim.camera import SimCamera  # noqa: E402
from drivers.sim.profile import ErrorProfile, RigErrors  # noqa: E402
from drivers.sim.rig import SimRig  # noqa: E402
from drivers.sim.robot import SimRobot  # noqa: E402
from drivers.sim.world import SIZE_CLASSES, TargetMarker  # noqa: E402

__all__ = [
    "SIZE_CLASSES", "ErrorProfile", "JointSpec", "RigError", "RigErrors", "RigSpec",
    "SceneObject", "SimArm", "SimCamera", "SimHaltedError", "SimRig", "SimRobot",
    "TargetMarker", "load_rig", "parse_rig",
]
