"""The sparse ROI path: shared-shape crop plans, feature pasting, the ROI mask, exact crop geometry, and ROI-aware
point sampling."""
import numpy as np
import pytest
import torch

from mmbev.core.geometry import BevGrid
from mmbev.core.geometry import project_to_image, transform_points
from mmbev.model.bevfusion import BEVFusion, LiftSplat, NetworkConfig
from mmbev.coordinator.crops import CropPlan, plan_camera_crops
from mmbev.model.sparse import crop_image_transforms, paste_features, roi_point_mask, rois_from_boxes, sample_points_roi
from mmbev.core.sensors import load_rig

RIG = load_rig()
CHANNELS = list(RIG.cameras)
SCALE = 0.16
TO_INPUT = np.array([[SCALE, 0, 0.5 * SCALE - 0.5], [0, SCALE, 0.5 * SCALE - 0.5], [0, 0, 1]])
C2E = np.stack([RIG[c].sensor_to_ego for c in CHANNELS])
K = np.stack([RIG[c].intrinsic for c in CHANNELS])
T = np.stack([TO_INPUT] * 6)


def _t(a):
    return torch.tensor(a)[None].float()


def test_plan_shares_one_snapped_shape_that_covers_every_roi():
    rois = [(13.0, 30.5, 70.0, 61.0), None, (200.0, 100.0, 256.0, 140.0), None, (0.0, 0.0, 20.0, 90.0), None]
    plan = plan_camera_crops(rois, (144, 256), stride=8, downsample=2)
    h, w = plan.shape_hw
    assert h % 16 == 0 and w % 16 == 0 and h <= 144 and w <= 256
    assert (plan.offsets_xy % 8 == 0).all()
    assert list(plan.has_roi) == [True, False, True, False, True, False]
    for (x0, y0), roi in zip(plan.offsets_xy, rois):
        assert 0 <= x0 and x0 + w <= 256 and 0 <= y0 and y0 + h <= 144
        if roi is not None:  # the window covers its ROI
            assert x0 <= roi[0] and y0 <= roi[1] and x0 + w >= roi[2] and y0 + h >= roi[3]
    empty = plan_camera_crops([None] * 6, (144, 256), 8, 1, fallback_hw=(48, 96))
    assert empty.shape_hw == (48, 96) and not empty.has_roi.any()
    with pytest.raises(ValueError, match="empty"):
        plan_camera_crops([(10, 10, 5, 20)], (144, 256), 8)
    with pytest.raises(ValueError, match="downsample"):
        CropPlan((16, 16), np.zeros((1, 2), int), np.ones(1, bool), downsample=3)


def test_features_are_pasted_at_offset_over_stride_and_the_mask_marks_them():
    plan = CropPlan(shape_hw=(32, 48), offsets_xy=np.array([[16, 24], [0, 0], [208, 112]]),
                    has_roi=np.array([True, False, True]))
    feats = torch.arange(3 * 2 * 4 * 6, dtype=torch.float32).view(1, 3, 2, 4, 6) + 1
    canvas, mask = paste_features(feats, plan, (18, 32), stride=8)
    for k, (x0, y0) in enumerate(plan.offsets_xy):
        fx, fy = x0 // 8, y0 // 8
        assert torch.equal(canvas[0, k, :, fy:fy + 4, fx:fx + 6], feats[0, k])
        assert mask[0, k, fy:fy + 4, fx:fx + 6].all()
    assert mask.sum() == 3 * 4 * 6
    assert canvas[0][~mask[0].unsqueeze(1).expand(3, 2, 18, 32)].abs().sum() == 0
    with pytest.raises(ValueError, match="stride"):
        paste_features(feats, CropPlan((32, 48), np.array([[4, 0], [0, 0], [0, 0]]), np.ones(3, bool)), (18, 32), 8)


def test_crop_transform_keeps_the_geometry_exact():
    cfg = NetworkConfig()
    vt = LiftSplat(cfg)
    plan = CropPlan(shape_hw=(48, 96), offsets_xy=np.array([[32, 48]] * 6), has_roi=np.ones(6, bool))
    crop_t = crop_image_transforms(T, plan)
    # Full resolution: the crop's frustum, lifted through the crop transform, is the canvas frustum at offset/stride.
    full = vt.geometry(vt.frustum(18, 32, 8), _t(C2E), _t(K), _t(T))
    crop = vt.geometry(vt.frustum(6, 12, 8), _t(C2E), _t(K), _t(crop_t))
    assert torch.allclose(crop, full[:, :, :, 6:12, 4:16], atol=1e-3)
    # Half resolution: a 3D point projects into the halved crop where the area downsample of the canvas puts it,
    # and lifting that crop pixel at its depth returns the point (so the same BEV cell).
    half = CropPlan(shape_hw=(48, 96), offsets_xy=np.array([[32, 48]] * 6), has_roi=np.ones(6, bool), downsample=2)
    half_t = crop_image_transforms(T, half)
    point = np.array([[18.0, 1.5, 0.7]])
    cam = RIG["CAM_FRONT"]
    uv, depth = project_to_image(transform_points(cam.ego_to_sensor, point), cam.intrinsic)
    u_full = TO_INPUT[:2, :2] @ uv[0] + TO_INPUT[:2, 2]
    u_half = half_t[0][:2, :2] @ uv[0] + half_t[0][:2, 2]
    assert np.allclose(u_half, (u_full - [32, 48] + 0.5) / 2 - 0.5)
    frustum = torch.tensor([[[[u_half[0], u_half[1], depth[0]]]]]).float()  # (1, 1, 1, 3)
    lifted = LiftSplat.geometry(frustum, _t(C2E[:1]), _t(K[:1]), _t(half_t[:1]))[0, 0, 0, 0, 0].double().numpy()
    assert np.allclose(lifted, point[0], atol=1e-3)
    assert tuple(cfg.grid.to_cell(lifted[:2])) == tuple(cfg.grid.to_cell(point[0, :2]))


def _tiny_model():
    torch.manual_seed(0)
    cfg = NetworkConfig(grid=BevGrid(cell_m=2.0, range_m=32.0), image_height=48, image_width=96, depth_bins=8,
                      depth_step_m=4.0)
    s = np.array([[96 / 1600, 0, 0], [0, 48 / 900, 0], [0, 0, 1]])
    batch = {"points": [torch.zeros(0, 5)], "images": torch.randint(0, 255, (1, 6, 3, 48, 96), dtype=torch.uint8),
             "cam_to_ego": _t(C2E), "intrinsic": _t(K), "image_transform": _t(np.stack([s] * 6))}
    return BEVFusion(cfg).eval(), batch


def test_sparse_path_with_full_image_crops_equals_the_dense_path():
    model, batch = _tiny_model()
    plan = CropPlan(shape_hw=(48, 96), offsets_xy=np.zeros((6, 2), int), has_roi=np.ones(6, bool))
    with torch.no_grad():
        dense, _ = model.camera_dense(batch["images"])
        sparse, mask = model.camera_sparse(batch["images"], plan)
    assert mask.all() and torch.allclose(dense, sparse, atol=1e-5)


def test_roi_mask_zeroes_the_bev_contribution_of_cells_without_features():
    model, batch = _tiny_model()
    plan = plan_camera_crops([(10, 8, 40, 30), None, None, (50, 16, 90, 40), None, None], (48, 96), 8, 2)
    geo = (batch["cam_to_ego"], batch["intrinsic"], batch["image_transform"])
    with torch.no_grad():
        canvas, mask = model.camera_sparse(batch["images"], plan)
        bev, _ = model.view_transform(canvas, *geo, mask)
        garbage = canvas + 100.0 * (~mask).unsqueeze(2).float()  # junk wherever no real features were pasted
        bev_junk, _ = model.view_transform(garbage, *geo, mask)
        only_cam0 = mask.clone()
        only_cam0[:, 1:] = False
        bev_cam0, _ = model.view_transform(canvas, *geo, only_cam0)
        nothing, _ = model.view_transform(canvas, *geo, torch.zeros_like(mask))
    assert torch.equal(bev, bev_junk)
    assert bev_cam0.abs().sum() > 0 and nothing.abs().sum() == 0


def test_rois_from_boxes_find_the_camera_that_sees_the_box():
    boxes = np.array([[15.0, 0.0, 0.9, 1.9, 4.5, 1.7, 0.0]])
    rois = rois_from_boxes(boxes, C2E, K, T, (144, 256), margin_px=2)
    assert rois[CHANNELS.index("CAM_FRONT")] is not None
    assert rois[CHANNELS.index("CAM_BACK")] is None
    x0, y0, x1, y1 = rois[CHANNELS.index("CAM_FRONT")]
    assert x0 < 128 < x1 and y0 < 72 < y1  # dead ahead: around the image centre


def test_roi_sampling_keeps_every_roi_point_and_about_rho_of_the_rest():
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(-40, 40, (40000, 2)), rng.uniform(0, 2, (40000, 1))], axis=1)
    boxes = np.array([[10.0, 5.0, 1.0, 2.0, 4.0, 1.6, 0.6], [-20.0, -8.0, 1.0, 3.0, 10.0, 3.0, -1.2]])
    inside = np.zeros(len(pts), bool)
    for (x, y, _, w, l, _, yaw) in boxes:
        d = pts[:, :2] - (x, y)
        along, across = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1], -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
        inside |= (np.abs(along) <= l / 2) & (np.abs(across) <= w / 2)
    assert inside.sum() > 50
    keep = roi_point_mask(pts, boxes, 0.25, np.random.default_rng(7))
    assert keep[inside].all()
    assert abs(keep[~inside].mean() - 0.25) < 0.015
    assert np.array_equal(keep, roi_point_mask(pts, boxes, 0.25, np.random.default_rng(7)))  # reproducible
    assert np.array_equal(roi_point_mask(pts, boxes, 0.0, np.random.default_rng(0)), inside)
    assert roi_point_mask(pts, boxes, 1.0, np.random.default_rng(0)).all()
    assert len(sample_points_roi(pts, np.zeros((0, 7)), 0.0, np.random.default_rng(0))) == 0
    padded = roi_point_mask(pts, boxes, 0.0, np.random.default_rng(0), margin_m=1.0)
    assert padded.sum() > inside.sum() and padded[inside].all()
    with pytest.raises(ValueError, match="rho_out"):
        roi_point_mask(pts, boxes, 1.5, np.random.default_rng(0))
    with pytest.raises(ValueError, match="Generator"):
        roi_point_mask(pts, boxes, 0.5, 42)
