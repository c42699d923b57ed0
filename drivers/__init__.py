"""The hardware boundary: frame types, cameras (recorded, synthetic) and registration.

Imports nothing of ``pointgrasp`` or ``calibration``.
"""

from drivers.dataset import CameraInfo, DatasetCamera, DatasetWriter, read_camera_json
from drivers.errors import DatasetError, DriverError, FrameError
from drivers.frames import Camera, Intrinsics, RGBDFrame
from drivers.registration import register_depth_to_color
from drivers.rigs import JointSpec, RigError, RigSpec, load_rig
from drivers.robots.base import JointLimitError, Robot

__all__ = [
    "Camera", "CameraInfo", "DatasetCamera", "DatasetError", "DatasetWriter", "DriverError",
    "FrameError", "Intrinsics", "JointLimitError", "JointSpec", "RGBDFrame", "RigError",
    "RigSpec", "Robot", "load_rig", "read_camera_json", "register_depth_to_color",
]
