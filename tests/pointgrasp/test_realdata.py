"""The real RGB-D frames in ../shared/realdata (skipped when absent)."""

import numpy as np
import pytest

from drivers.dataset import DatasetCamera
from pointgrasp.perception.scene import perceive
from tests.conftest import realdata


@pytest.mark.parametrize("name", ["realsense-tabletop", "osd-tabletop"])
def test_table_and_objects_in_every_real_frame(name):
    camera = DatasetCamera(realdata(name))
    for frame_id in camera.ids:
        scene = perceive(camera.load(frame_id))
        plane = scene.plane
        # README of the real data: the table is 0.38-0.69 m from the camera (in one frame
        # the carpet around it holds more points than the table itself).
        assert 0.3 < plane.inlier_ratio < 0.95, frame_id
        assert 0.36 < plane.offset < 0.71, frame_id
        # The table is below the camera (image y points down): the normal points up at it.
        assert plane.normal[1] < -0.3, frame_id
        assert len(scene.objects) >= 1, frame_id
        for obj in scene.objects:
            heights = obj.points @ plane.normal + plane.offset
            assert heights.min() > 0.0, frame_id                  # nothing below the table
            assert obj.box.center @ plane.normal + plane.offset > 0, frame_id
            assert np.all(obj.box.size > 0)
