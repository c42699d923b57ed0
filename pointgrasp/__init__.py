"""pointgrasp: see, reach and grasp with a low-cost arm and an RGB-D camera.

The perception API::

    import pointgrasp
    from drivers import DatasetCamera

    camera = DatasetCamera("data/sample")
    scene = pointgrasp.perceive(camera.load(camera.ids[0]))
    for obj in scene.objects:
        print(obj.box.center, obj.grasp.width)

The names below are imported on first use (PEP 562), so that importing a part of the
package (the ``pointgrasp`` command, say) does not import perception, OpenCV and
filterpy.
"""

import importlib

__version__ = "0.1.0"

# Each public name and the module that defines it.
_HOMES = {
    "pointgrasp.errors": ("NoDepthError", "NoPlaneError", "PerceptionError", "PointgraspError"),
    "pointgrasp.markers.detection": ("MarkerDetector", "MarkerFrame", "MarkerMeasurement",
                                     "MarkerNoise"),
    "pointgrasp.markers.tracker": ("MarkerTracker", "TrackUpdate"),
    "pointgrasp.perception.grasp": ("Box", "Grasp", "GraspParams"),
    "pointgrasp.perception.objects": ("ObjectParams",),
    "pointgrasp.perception.patches": ("PatchParams",),
    "pointgrasp.perception.plane": ("Plane", "segment_plane"),
    "pointgrasp.perception.scene": ("DetectedObject", "PerceptionParams", "Scene", "perceive"),
}
_HOME = {name: module for module, names in _HOMES.items() for name in names}

__all__ = [
    "Box", "DetectedObject", "Grasp", "GraspParams", "MarkerDetector", "MarkerFrame",
    "MarkerMeasurement", "MarkerNoise", "MarkerTracker", "NoDepthError", "NoPlaneError",
    "ObjectParams", "PatchParams", "PerceptionError", "PerceptionParams", "Plane",
    "PointgraspError", "Scene", "TrackUpdate", "perceive", "segment_plane",
]


def __getattr__(name: str):
    """Import the module of the public ``name`` and keep the name here (PEP 562)."""
    if name not in _HOME:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(_HOME[name]), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
