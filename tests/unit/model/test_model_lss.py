"""The LSS view transform: fast scatter pooling against its plain reference, and frustum geometry with the real
nuScenes rig calibration."""

import numpy as np
import pytest
import torch

from mmbev.core.geometry import BevGrid
from mmbev.core.geometry import project_to_image, transform_points
from mmbev.model.bevfusion import BEVFusion, LiftSplat, NetworkConfig, bev_pool, bev_pool_reference
from mmbev.core.sensors import load_rig

RIG = load_rig()
SCALE = 0.16  # 1600x900 -> 256x144
TO_INPUT = np.array([[SCALE, 0, 0.5 * SCALE - 0.5], [0, SCALE, 0.5 * SCALE - 0.5], [0, 0, 1]])


def _camera_tensors(channels):
    c2e = torch.tensor(np.stack([RIG[c].sensor_to_ego for c in channels]))[None].float()
    k = torch.tensor(np.stack([RIG[c].intrinsic for c in channels]))[None].float()
    t = torch.tensor(np.stack([TO_INPUT] * len(channels)))[None].float()
    return c2e, k, t


def test_fast_pooling_matches_reference_in_values_and_gradients():
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(500, 7, generator=g, dtype=torch.float64)
    cells = torch.randint(0, 40, (500,), generator=g)
    a = feats.clone().requires_grad_(True)
    b = feats.clone().requires_grad_(True)
    fast, ref = bev_pool(a, cells, 64), bev_pool_reference(b, cells, 64)
    assert torch.allclose(fast, ref)
    assert fast[40:].abs().sum() == 0  # cells nobody scattered into stay empty
    upstream = torch.randn(64, 7, generator=g, dtype=torch.float64)
    (fast * upstream).sum().backward()
    (ref * upstream).sum().backward()
    assert torch.allclose(a.grad, b.grad)
    assert torch.allclose(a.grad, upstream[cells])  # d(sum)/d(feature) is the upstream gradient of its cell


def test_view_transform_with_reference_pool_matches_fast_pool():
    cfg = NetworkConfig(grid=BevGrid(cell_m=2.0, range_m=40.0), image_height=32, image_width=64, depth_bins=6,
                      depth_step_m=5.0)
    vt = LiftSplat(cfg)
    c2e, k, _ = _camera_tensors(["CAM_FRONT", "CAM_BACK"])
    s = 64 / 1600
    t = torch.tensor([[s, 0, 0.5 * s - 0.5], [0, 32 / 900, 0.5 * 32 / 900 - 0.5], [0, 0, 1]]).float().expand(1, 2, 3, 3)
    x = torch.randn(1, 2, 6 + 4, 4, 8, dtype=torch.float32, requires_grad=True)
    fast, _ = vt(x, c2e, k, t)
    grad_fast, = torch.autograd.grad(fast.square().sum(), x)
    ref, _ = vt(x, c2e, k, t, pool=bev_pool_reference)
    grad_ref, = torch.autograd.grad(ref.square().sum(), x)
    assert fast.abs().sum() > 0
    assert torch.allclose(fast, ref, atol=1e-5) and torch.allclose(grad_fast, grad_ref, atol=1e-5)


def _lift_one_cell(channel, row, col, depth_bin, cfg=NetworkConfig()):
    """Camera BEV of a canvas where only feature cell (row, col) holds a feature, certain of depth_bin."""
    vt = LiftSplat(cfg)
    h, w = cfg.feature_hw
    x = torch.zeros(1, 1, cfg.depth_bins + cfg.camera_bev_channels, h, w)
    x[0, 0, depth_bin, row, col] = 50.0  # softmax ~ one-hot at this bin
    x[0, 0, cfg.depth_bins, row, col] = 1.0
    bev, _ = vt(x, *_camera_tensors([channel]))
    return bev[0, 0]


def _expected_cell(channel, row, col, depth_bin, cfg=NetworkConfig()):
    """The same pixel lifted by hand: feature cell centre -> input pixel -> original pixel -> ray -> ego."""
    s = cfg.feature_stride
    u_in, v_in = col * s + (s - 1) / 2, row * s + (s - 1) / 2
    u, v = (u_in + 0.5) / SCALE - 0.5, (v_in + 0.5) / SCALE - 0.5
    depth = cfg.depth_bin_centers()[depth_bin]
    cam = RIG[channel]
    ray = np.linalg.inv(cam.intrinsic) @ np.array([u, v, 1.0])
    ego = transform_points(cam.sensor_to_ego, (ray * depth)[None])[0]
    return tuple(cfg.grid.to_cell(ego[:2])), ego, (u, v)


def test_a_pixel_at_known_depth_lifts_to_its_bev_cell_with_the_real_rig():
    cfg = NetworkConfig()
    for channel, row, col, depth_bin in [("CAM_FRONT", 10, 20, 10), ("CAM_BACK", 9, 5, 6),
                                         ("CAM_FRONT_LEFT", 11, 16, 3)]:
        cell, ego, (u, v) = _expected_cell(channel, row, col, depth_bin)
        bev = _lift_one_cell(channel, row, col, depth_bin)
        hot = torch.nonzero(bev > 0.5).tolist()
        assert hot == [list(cell)], (channel, hot, cell)
        # The hand-lifted point really is at that depth and pixel (guards the hand computation itself).
        uv, d = project_to_image(transform_points(RIG[channel].ego_to_sensor, ego[None]), RIG[channel].intrinsic)
        assert np.allclose(uv[0], (u, v), atol=1e-6) and np.isclose(d[0], cfg.depth_bin_centers()[depth_bin])
    # Physical sense: CAM_FRONT looks forward, CAM_BACK backward, CAM_FRONT_LEFT forward-left.
    assert _expected_cell("CAM_FRONT", 10, 16, 10)[1][0] > 15
    assert _expected_cell("CAM_BACK", 10, 16, 10)[1][0] < -15
    ego = _expected_cell("CAM_FRONT_LEFT", 10, 16, 10)[1]
    assert ego[0] > 5 and ego[1] > 5


def test_an_ego_point_lifts_back_near_itself():
    """Forward check with independent inputs: a point in front of the car, projected into CAM_FRONT; the feature
    cell that holds its pixel, lifted at its depth bin, lands within a cell of it."""
    cfg = NetworkConfig()
    point = np.array([[22.0, -3.0, 0.8]])
    cam = RIG["CAM_FRONT"]
    uv, depth = project_to_image(transform_points(cam.ego_to_sensor, point), cam.intrinsic)
    u_in, v_in = uv[0] * SCALE + 0.5 * SCALE - 0.5
    col, row = int(u_in // cfg.feature_stride), int(v_in // cfg.feature_stride)
    depth_bin = int((depth[0] - cfg.depth_min_m) // cfg.depth_step_m)
    bev = _lift_one_cell("CAM_FRONT", row, col, depth_bin)
    hot = torch.nonzero(bev > 0.5)[0].numpy()
    assert np.abs(hot - cfg.grid.to_cell(point[0, :2])).max() <= 1


def test_fusion_and_lidar_only_models_run_end_to_end():
    cfg = NetworkConfig(grid=BevGrid(cell_m=1.0, range_m=16.0), image_height=32, image_width=64, depth_bins=8,
                      depth_step_m=2.0)
    c2e, k, _ = _camera_tensors(list(RIG.cameras))
    s = torch.tensor([[64 / 1600, 0, 0], [0, 32 / 900, 0], [0, 0, 1]]).float().expand(1, 6, 3, 3)
    pts = torch.cat([torch.rand(800, 3) * 30 - 15, torch.rand(800, 1) * 255, -torch.rand(800, 1) * 0.2], 1)
    batch = {"points": [pts], "images": torch.randint(0, 255, (1, 6, 3, 32, 64), dtype=torch.uint8),
             "cam_to_ego": c2e, "intrinsic": k, "image_transform": s}
    for use_camera in (True, False):
        m = BEVFusion(cfg.replace(use_camera=use_camera)).eval()
        with torch.no_grad():
            out = m(batch)
        assert out["heatmap"].shape == (1, 10, 32, 32) and out["vel"].shape == (1, 2, 32, 32)
        assert (out["depth_logits"] is not None) == use_camera
    with pytest.raises(ValueError, match=r"\(P, 5\)"):
        m(dict(batch, points=[torch.zeros(5, 4)]))
