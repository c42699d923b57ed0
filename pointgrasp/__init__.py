"""pointgrasp: see, reach and grasp with a low-cost arm and an RGB-D camera.

The perception API::

    import pointgrasp
    from drivers import DatasetCamera

    camera = DatasetCamera("data/sample")
    scene = pointgrasp.perceive(camera.load(camera.ids[0]))
    for obj in scene.objects:
        print(obj.box.center, obj.grasp.width)
"""

from pointgrasp.errors import NoDepthError, NoPlaneError, PerceptionError, PointgraspError
from pointgrasp.markers.detection import MarkerDetector, MarkerFrame, MarkerMeasurement, MarkerNoise
from pointgrasp.markers.tracker import MarkerTracker, TrackUpdate
from pointgrasp.perception.grasp import Box, Grasp, GraspParams
from pointgrasp.perception.objects import ObjectParams
from pointgrasp.perception.patches import PatchParams
from pointgrasp.perception.plane import Plane, segment_plane
from pointgrasp.perception.scene import DetectedObject, PerceptionParams, Scene, perceive

__version__ = "0.1.0"

__all__ = [
    "Box", "DetectedObject", "Grasp", "GraspParams", "MarkerDetector", "MarkerFrame",
    "MarkerMeasurement", "MarkerNoise", "MarkerTracker", "NoDepthError", "NoPlaneError",
    "ObjectParams", "PatchParams", "PerceptionError", "PerceptionParams", "Plane",
    "PointgraspError", "Scene", "TrackUpdate", "perceive", "segment_plane",
]
