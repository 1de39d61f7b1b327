import cv2
import numpy as np
import pytest

from mmbev.core.geometry import BevGrid
from mmbev.stages.camera.ipm import IpmEncoder
from mmbev.core.geometry import project_to_image, transform_points
from mmbev.core.sensors import load_rig

RIG = load_rig()


def test_ground_patch_lands_in_its_bev_cells():
    enc = IpmEncoder(RIG, BevGrid(cell_m=0.5, range_m=30.0), scale=0.25)
    cam = RIG["CAM_FRONT"]
    img = np.zeros((225, 400, 3), np.uint8)
    square = np.array([[12, -2, 0], [12, 2, 0], [16, 2, 0], [16, -2, 0]], float)  # ego frame, on the ground
    uv, _ = project_to_image(transform_points(cam.ego_to_sensor, square), cam.intrinsic)
    cv2.fillConvexPoly(img, np.round(uv * 0.25).astype(np.int32), (255, 255, 255))
    feat = enc.encode({"CAM_FRONT": img})
    x, y = enc.grid.cell_centers()
    inside = (x > 12.5) & (x < 15.5) & (y > -1.5) & (y < 1.5)
    outside = (feat[2] > 0) & ((x < 10) | (x > 18) | (np.abs(y) > 4))
    assert feat[0][inside].mean() > 0.9
    assert feat[0][outside].max() < 0.05
    assert feat[2][x < -5].sum() == 0  # CAM_FRONT sees nothing behind the ego
    support = enc.footprint_support(feat, np.array([[12.0, 0.0], [-20.0, 0.0]]), radius_m=1.0)
    assert support[0] > 0 and np.isnan(support[1])


def test_unknown_camera_is_an_error():
    enc = IpmEncoder(RIG, BevGrid(cell_m=1.0, range_m=10.0))
    with pytest.raises(ValueError, match="unknown camera"):
        enc.encode({"CAM_UP": np.zeros((10, 10, 3), np.uint8)})
