"""CenterPoint targets: encode -> decode round trip, circle NMS, losses and depth-bin targets."""
import numpy as np
import pytest
import torch

from mmbev.core.geometry import BevGrid
from mmbev.core.classes import CLASS_INDEX
from mmbev.model.targets import (REGRESSION_KEYS, boxes_to_array, circle_nms, decode, depth_bin_targets,
                                 detection_loss, encode_targets, gaussian_focal_loss, to_box3d)

GRID = BevGrid(cell_m=0.8, range_m=51.2)
BOXES = np.array([  # x, y, z, w, l, h, yaw, vx, vy (ego frame)
    [12.3, -4.1, 0.85, 1.9, 4.6, 1.7, 0.3, 5.0, 1.0],
    [-20.7, 8.2, 1.4, 2.5, 7.0, 2.8, -2.9, -3.0, 0.5],
    [5.05, 6.6, 0.9, 0.6, 0.7, 1.8, 1.2, 0.4, -0.2],
    [30.0, 30.0, 0.5, 0.4, 0.4, 1.0, 0.0, 0.0, 0.0],
])
LABELS = np.array([CLASS_INDEX[c] for c in ("car", "truck", "pedestrian", "traffic_cone")])


def _perfect_head(t):
    """Head outputs that reproduce the targets: heatmap logits from the Gaussian heatmap, regression at peaks."""
    n = GRID.size
    p = torch.from_numpy(t["heatmap"]).clamp(1e-6, 1 - 1e-6)[None]
    out = {"heatmap": torch.log(p / (1 - p))}
    widths = {"offset": 2, "z": 1, "size": 3, "rot": 2, "vel": 2}
    col = 0
    for key in REGRESSION_KEYS:
        m = torch.zeros(1, widths[key], n * n)
        for k in np.flatnonzero(t["mask"]):
            m[0, :, t["index"][k]] = torch.from_numpy(t["regression"][k, col:col + widths[key]])
        out[key] = m.view(1, widths[key], n, n)
        col += widths[key]
    return out


def test_encode_then_decode_gives_back_the_boxes():
    t = encode_targets(BOXES, LABELS, GRID)
    assert t["mask"].sum() == 4 and np.isclose(t["heatmap"].max(), 1.0)
    assert (t["heatmap"] == 1.0).sum() == 4  # one peak per box, in its class channel
    boxes, scores, labels = decode(_perfect_head(t), GRID, top_k=50, score_threshold=0.5)[0]
    assert len(boxes) == 4
    order = np.argsort(labels)
    assert np.array_equal(labels[order], np.sort(LABELS))
    expected = BOXES[np.argsort(LABELS)]
    assert np.allclose(boxes[order][:, :6], expected[:, :6], atol=1e-4)
    assert np.allclose(np.cos(boxes[order][:, 6] - expected[:, 6]), 1.0, atol=1e-6)
    assert np.allclose(boxes[order][:, 7:], expected[:, 7:], atol=1e-5)
    out = to_box3d(boxes, scores, labels)
    assert {b.class_name for b in out} == {"car", "truck", "pedestrian", "traffic_cone"}
    rows, labs = boxes_to_array(out)
    assert np.allclose(rows, boxes) and np.array_equal(labs, labels)


def test_encode_skips_boxes_outside_the_grid_and_masks_unknown_velocity():
    boxes = BOXES.copy()
    boxes[0, :2] = (60.0, 0.0)
    boxes[1, 7:] = np.nan
    t = encode_targets(boxes, LABELS, GRID)
    assert t["mask"].sum() == 3 and t["vel_mask"].sum() == 2
    with pytest.raises(ValueError, match="labels"):
        encode_targets(BOXES, LABELS[:2], GRID)
    with pytest.raises(ValueError, match="classes"):
        encode_targets(BOXES[:1], [10], GRID)


def test_circle_nms_drops_neighbours_within_the_radius_only():
    centers = np.array([[0.0, 0.0], [0.5, 0.0], [3.0, 0.0], [0.0, 1.1]])
    scores = np.array([0.9, 0.95, 0.8, 0.7])
    assert circle_nms(centers, scores, 1.0).tolist() == [1, 2, 3]
    assert circle_nms(centers, scores, 0.1).tolist() == [1, 0, 2, 3]
    assert circle_nms(np.zeros((0, 2)), np.zeros(0), 1.0).tolist() == []


def test_decode_suppresses_a_duplicate_peak_of_the_same_class_but_not_other_classes():
    t = encode_targets(BOXES[:1], LABELS[:1], GRID)
    out = _perfect_head(t)
    ix, iy = divmod(int(t["index"][0]), GRID.size)
    # a second, weaker car peak two cells away (1.6 m < the car's 2 m NMS radius) and a truck peak on top
    out["heatmap"][0, LABELS[0], ix + 2, iy] = 2.0
    out["heatmap"][0, CLASS_INDEX["truck"], ix, iy] = 1.0
    _, scores, labels = decode(out, GRID, score_threshold=0.5)[0]
    assert sorted(labels.tolist()) == sorted([LABELS[0], CLASS_INDEX["truck"]])
    _, _, labels_no_nms = decode(out, GRID, score_threshold=0.5, nms=False)[0]
    assert len(labels_no_nms) == 3


def test_losses_are_lower_for_the_perfect_head():
    t = encode_targets(BOXES, LABELS, GRID)
    targets = {k: torch.from_numpy(v)[None] for k, v in t.items()}
    perfect = detection_loss(_perfect_head(t), targets)
    noisy_head = {k: v + torch.randn_like(v) for k, v in _perfect_head(t).items()}
    noisy = detection_loss(noisy_head, targets)
    assert perfect["regression"] < 1e-5 < noisy["regression"]
    assert perfect["heatmap"] < noisy["heatmap"]
    flat = gaussian_focal_loss(torch.full((1, 10, 4, 4), -2.19), torch.zeros(1, 10, 4, 4))
    assert torch.isfinite(flat) and flat > 0


def test_depth_bin_targets_take_the_nearest_valid_depth_per_cell():
    depth = torch.zeros(1, 1, 4, 8)
    depth[0, 0, 0, 0], depth[0, 0, 1, 1] = 10.0, 4.0  # cell (0, 0): nearest is 4 m
    depth[0, 0, 2, 5] = 500.0  # cell (1, 2): beyond the last bin
    bins = depth_bin_targets(depth, 2, depth_min_m=1.0, depth_step_m=1.5, depth_bins=20)
    assert bins.shape == (1, 1, 2, 4)
    assert bins[0, 0, 0, 0] == 2  # floor((4 - 1) / 1.5)
    assert bins[0, 0, 1, 2] == -1 and bins[0, 0, 0, 1] == -1


def test_centre_offsets_around_a_long_box_point_back_to_its_centre():
    trailer = np.array([[20.3, -3.7, 1.9, 2.9, 12.5, 3.8, 0.0, 20.0, 0.0]])
    lab = np.array([CLASS_INDEX["trailer"]])
    plain = encode_targets(trailer, lab, GRID)
    assert "aux_index" not in plain  # CenterPoint's targets by default
    t = encode_targets(trailer, lab, GRID, offset_radius=3)
    used = t["aux_weight"] > 0
    n = GRID.size
    fx, fy = (trailer[0, :2] + GRID.range_m) / GRID.cell_m
    cells = t["aux_index"][used]
    jx, jy = cells // n, cells % n
    # the disc of radius 3 (half the length reaches past it) within the footprint grown by a cell, +-2.8 cells
    # across: 29 cells minus the centre and the two lateral tips
    assert used.sum() == 26
    assert t["index"][0] not in set(cells.tolist())
    np.testing.assert_allclose(jx + t["aux_offset"][used, 0], fx, atol=1e-5)
    np.testing.assert_allclose(jy + t["aux_offset"][used, 1], fy, atol=1e-5)
    assert (t["aux_weight"][used] < 1).all()
    # a small box keeps its Gaussian radius: a pedestrian (radius 1) gets at most its 4 neighbours
    ped = encode_targets(BOXES[2:3], LABELS[2:3], GRID, offset_radius=3)
    assert 1 <= (ped["aux_weight"] > 0).sum() <= 4

    # a heatmap peak two cells behind the centre, with the offset trained there, decodes onto the centre
    out = _perfect_head(t)
    ix, iy = int(fx), int(fy)
    peak = (ix - 2) * n + iy
    k = int(np.flatnonzero(t["aux_index"] == peak)[0])
    out["heatmap"][:] = -10.0
    out["heatmap"][0, lab[0], ix - 2, iy] = 5.0
    for key in REGRESSION_KEYS[1:]:  # z, size, rot, vel as at the centre
        out[key][0, :, ix - 2, iy] = out[key][0, :, ix, iy]
    out["offset"][0, :, ix - 2, iy] = torch.from_numpy(t["aux_offset"][k])
    (boxes, _, _), = decode(out, GRID)
    assert np.hypot(*(boxes[0, :2] - trailer[0, :2])) < 1e-4

    # the loss: zero for offsets equal to the targets, positive otherwise
    stacked = {key: torch.from_numpy(v[None]) for key, v in t.items()}
    perfect = _perfect_head(t)
    off = perfect["offset"].view(1, 2, -1)
    off[0, :, torch.from_numpy(cells)] = torch.from_numpy(t["aux_offset"][used].T.copy())
    assert float(detection_loss(perfect, stacked)["offset_aux"]) < 1e-6
    perfect["offset"].view(1, 2, -1)[0, :, torch.from_numpy(cells)] += 1.0
    assert float(detection_loss(perfect, stacked)["offset_aux"]) > 0.5
