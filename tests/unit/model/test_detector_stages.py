"""The learned detector as the mesh runs it: three stages (LiDAR encoder, camera encoder, fusion head) that move
only numpy arrays, must decode exactly what the one-piece model decodes; the fusion head's glue around it."""
import numpy as np
import pytest
import torch

from mmbev.core.classes import CLASSES
from mmbev.config.schema import DetectorConfig
from mmbev.model.detector import Detector
from mmbev.core.geometry import yaw_to_quat
from mmbev.model.targets import decode
from mmbev.core.sensors import Box3D, load_rig
from mmbev.mesh.counters import FrameCounter
from mmbev.stages.fusion.tracking import Tracker
from mmbev.transport.messages import Message
from mmbev.core.geometry import boxes_to_global as to_global
from mmbev.stages.fusion.step import learned_decoder


@pytest.fixture(scope="module")
def fusion():
    torch.set_num_threads(2)
    return Detector("fusion")


def _points(n=6000, seed=0):
    rng = np.random.default_rng(seed)
    return np.hstack([rng.uniform(-45, 45, (n, 2)), rng.uniform(-1.5, 2.5, (n, 1)), rng.uniform(0, 255, (n, 1)),
                      -0.05 * rng.integers(0, 5, (n, 1))]).astype(np.float32)


def _clustered(fusion, seed: int, half_range: float, n: int = 25):
    """LiDAR features of points clustered like objects (150 points, 0.8 m spread each), so the heads produce
    peaks; returns the cluster centres and the features."""
    rng = np.random.default_rng(seed)
    centers = rng.uniform(-half_range, half_range, (n, 2))
    pts = np.vstack([np.hstack([c + rng.normal(0, 0.8, (150, 2)), rng.uniform(0, 1.8, (150, 1)),
                                rng.uniform(0, 255, (150, 1)), np.zeros((150, 1))]) for c in centers])
    return centers, fusion.lidar_features(pts.astype(np.float32))


def _images(det, rig, seed=0):
    rng = np.random.default_rng(seed)
    h, w = det.cfg.image_height, det.cfg.image_width
    return {ch: rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for ch in rig.cameras}


def test_stages_decode_what_the_whole_model_decodes(fusion):
    rig = load_rig()
    pts, images = _points(), _images(fusion, rig)
    lidar = fusion.lidar_features(pts)
    camera = fusion.camera_features(images, rig)
    assert lidar.dtype == np.float16 and camera.dtype == np.float16
    assert lidar.shape[1:] == camera.shape[1:] == (fusion.cfg.grid.size, fusion.cfg.grid.size)
    staged = fusion.decode(lidar, camera, score_threshold=0.0, top_k=50)
    # the one-piece forward on the same input (images converted the way the camera stage does)
    cams = rig.cameras
    imgs = torch.from_numpy(np.stack([images[c][..., ::-1].transpose(2, 0, 1) for c in cams])[None].copy())
    s = fusion.cfg.image_width / 1600.0
    tf = torch.tensor([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]]).float().expand(1, len(cams), 3, 3)
    batch = {"points": [torch.from_numpy(pts)], "images": imgs, "image_transform": tf,
             "cam_to_ego": torch.tensor(np.stack([rig[c].sensor_to_ego for c in cams])[None]).float(),
             "intrinsic": torch.tensor(np.stack([rig[c].intrinsic for c in cams])[None]).float()}
    with torch.no_grad():
        boxes, scores, labels = decode(fusion.model(batch), fusion.cfg.grid, top_k=50, score_threshold=0.0)[0]
    assert len(staged) == len(boxes) > 0
    # float16 features on the wire: the same boxes, scores within the rounding of the features
    assert np.allclose([b.score for b in staged], scores, atol=2e-2)
    # and each staged box is one the whole model found (ties in score may swap places under fp16)
    whole = [(CLASSES[int(k)], b[:2]) for b, k in zip(boxes, labels)]
    for box in staged[:20]:
        assert any(c == box.class_name and np.linalg.norm(xy - box.center[:2]) < 0.2 for c, xy in whole)


def test_missing_cameras_are_masked_and_no_camera_decodes_lidar_only(fusion):
    rig = load_rig()
    none = fusion.camera_features({}, rig)
    assert not none.any(), "no camera -> an empty camera map"
    part = fusion.camera_features({"CAM_FRONT": _images(fusion, rig)["CAM_FRONT"]}, rig)
    assert part.any()
    ego_front = part[:, part.shape[1] // 2:, :]  # +x half of the grid (x is the first BEV axis)
    ego_back = part[:, :part.shape[1] // 2, :]
    assert np.abs(ego_front).sum() > np.abs(ego_back).sum(), "CAM_FRONT lifts onto the front of the grid"
    # no camera at all decodes LiDAR-only: what an empty camera map gives, and a camera does change it
    _, clustered = _clustered(fusion, seed=1, half_range=30)
    alone = fusion.decode(clustered, None, score_threshold=0.05)
    assert alone, "clustered points give boxes"
    empty = fusion.decode(clustered, np.zeros_like(none), score_threshold=0.05)
    assert [(b.class_name, b.score) for b in alone] == [(b.class_name, b.score) for b in empty]
    assert [b.score for b in fusion.decode(clustered, part, score_threshold=0.05)] != [b.score for b in alone]


def test_fusion_head_refuses_foreign_camera_features_and_counts_them(fusion):
    _, lidar = _clustered(fusion, seed=2, half_range=30)
    lf = Message("lidar_features", 1, "ego", {"bev": lidar}, {"frame": 7})
    bad = Message("camera_features", 1, "ego", {"bev": np.zeros((3, 8, 8), np.float16)}, {"frame": 7})
    counter = FrameCounter("test")
    dec, fused = learned_decoder(fusion, lf, bad, counter, context_cells=8)
    dc = DetectorConfig()
    dec.add_dense()
    boxes = dec.boxes(dc.score_threshold, dc.top_k)
    assert not fused and dec.fraction == 1.0 and counter.counts["bad_camera_features"] == 1
    # the frame still decodes, LiDAR-only: the boxes the model gives without a camera
    assert boxes and [(b.class_name, b.score) for b in boxes] == \
        [(b.class_name, b.score) for b in fusion.decode(lidar, None, dc.score_threshold, dc.top_k)]


def test_to_global_rotates_velocity_and_tracker_keeps_measured_velocity():
    box = Box3D("car", np.array([10.0, 0.0, 0.8]), np.array([2, 4, 1.6]), 0.0, np.array([3.0, 0.0]))
    (g,) = to_global([box], [0.0, 0.0, 0.0], yaw_to_quat(np.pi / 2))
    assert np.allclose(g.velocity, [0.0, 3.0])
    tracker = Tracker()
    (first,) = tracker.update([g], 0)
    assert np.allclose(first.velocity, [0.0, 3.0]), "a new track starts from the measured velocity"
    nan = Box3D("car", np.array([0.0, 10.0, 0.8]), np.array([2, 4, 1.6]), 0.0, np.array([np.nan, np.nan]))
    (second,) = Tracker().update([nan], 0)
    assert np.allclose(second.velocity, 0.0), "without a measurement a new track starts at rest"


def test_windowed_decode_matches_the_dense_decode_inside_its_windows(fusion):
    from mmbev.model.detector import roi_windows
    centers, lidar = _clustered(fusion, seed=3, half_range=40)
    dense = fusion.decode(lidar, None, score_threshold=0.1, top_k=200)
    rois = np.array([[centers[0, 0], centers[0, 1], 8.0, 6.0, 0.3], [centers[1, 0], centers[1, 1], 5.0, 5.0, 0.0]])
    wins = roi_windows(rois, fusion.cfg.grid)
    assert wins
    sparse, fraction = fusion.decode_windows(lidar, None, wins, score_threshold=0.1, top_k=200)
    assert 0 < fraction < 1.0
    grid = fusion.cfg.grid

    def inside(b):
        ix, iy = grid.to_cell(np.asarray(b.center[:2]))
        return any(x0 <= ix < x1 and y0 <= iy < y1 for x0, x1, y0, y1 in wins)
    want = sorted((b.class_name, round(b.score, 3)) for b in dense if inside(b))
    got = sorted((b.class_name, round(b.score, 3)) for b in sparse)
    assert all(inside(b) for b in sparse)
    assert len(got) == len(want) and all(g[0] == w[0] and abs(g[1] - w[1]) < 2e-3 for g, w in zip(got, want))
    # nothing to decode -> nothing out; windows over most of the grid -> the dense decode
    assert fusion.decode_windows(lidar, None, [], 0.1, 200) == ([], 0.0)
    n = grid.size
    full, frac = fusion.decode_windows(lidar, None, [(0, n, 0, n)], 0.1, 200)
    assert frac == 1.0 and len(full) == len(dense)


def test_staged_decode_computes_each_window_once_and_matches_one_pass(fusion):
    """Mandatory first: the mandatory windows, then the others into the same output map, give what one pass over
    all windows gives, and the cells computed add up instead of being computed twice."""
    from mmbev.model.detector import SparseDecoder, roi_windows
    centers, lidar = _clustered(fusion, seed=5, half_range=35, n=20)
    grid = fusion.cfg.grid
    mand = roi_windows(np.array([[centers[0, 0], centers[0, 1], 6.0, 6.0, 0.0]]), grid)
    rest = roi_windows(np.array([[-centers[0, 0], -centers[0, 1], 6.0, 6.0, 0.0]]), grid)
    one, one_frac = fusion.decode_windows(lidar, None, mand + rest, 0.1, 200)
    staged = SparseDecoder(fusion, lidar, None)
    staged.add(mand)
    first = staged.boxes(0.1, 200)
    first_frac = staged.fraction
    staged.add(rest)
    both = staged.boxes(0.1, 200)
    assert 0 < first_frac < staged.fraction == pytest.approx(one_frac)
    key = sorted((b.class_name, round(float(b.center[0]), 2), round(float(b.center[1]), 2)) for b in both)
    assert key == sorted((b.class_name, round(float(b.center[0]), 2), round(float(b.center[1]), 2)) for b in one)
    assert {(b.class_name, round(b.score, 4)) for b in first} <= {(b.class_name, round(b.score, 4)) for b in both}
    short = SparseDecoder(fusion, lidar, None, context_cells=8)  # pipeline.decode_context_cells: cheaper
    short.add(mand + rest)
    assert 0 < short.fraction < one_frac
    dense = SparseDecoder(fusion, lidar, None)
    dense.add(mand)
    dense.add_dense()  # a keyframe after its mandatory stage: the whole grid, once
    assert dense.fraction == 1.0 and len(dense.boxes(0.1, 200)) == len(fusion.decode(lidar, None, 0.1, 200))


def test_decode_plan_keeps_low_scores_only_where_they_are_mandatory(fusion):
    """detector.mandatory_score_threshold: inside a mandatory ROI a box needs only the lower threshold, elsewhere
    the normal one; the mandatory set goes out first (on_mandatory) and is part of the frame's boxes."""
    from mmbev.config.schema import CriticalityConfig, DetectorConfig, PipelineConfig
    from mmbev.coordinator.coordination import mandatory_mask
    from mmbev.model.detector import SparseDecoder
    from mmbev.stages.fusion.decode import decode_plan
    centers, lidar = _clustered(fusion, seed=7, half_range=35)
    every = fusion.decode(lidar, None, score_threshold=0.0, top_k=300)
    scores = np.sort([b.score for b in every])[::-1]
    high, low = float(scores[5]), float(scores[min(60, len(scores) - 1)])  # a strict and a loose threshold
    weak = next(b for b in every if low <= b.score < high)  # a box only the loose threshold passes
    roi = [float(weak.center[0]), float(weak.center[1]), 6.0, 6.0, 0.0]
    far = [-float(weak.center[0]), -float(weak.center[1]), 6.0, 6.0, 0.0]
    plan = {"full_frame": False, "keyframe": False, "lidar_rois": [roi, far], "lidar_roi_mandatory": [True, False]}
    pipe = PipelineConfig(mode="async", roi=True, sparse_decode=True, mandatory_first=True)
    crit = CriticalityConfig()
    first = []
    boxes = decode_plan(SparseDecoder(fusion, lidar, None), plan, pipe,
                        DetectorConfig(score_threshold=high, mandatory_score_threshold=low), crit, first.append)
    assert first, "the mandatory stage ran"
    mand = mandatory_mask(boxes, plan, crit)
    assert all(b.score >= high or m for b, m in zip(boxes, mand))
    assert any(m and b.score < high for b, m in zip(boxes, mand)), "a low-score box in the mandatory ROI is kept"
    strict = decode_plan(SparseDecoder(fusion, lidar, None), plan, pipe,
                         DetectorConfig(score_threshold=high, mandatory_score_threshold=high), crit)
    assert all(b.score >= high for b in strict) and len(strict) < len(boxes)
    # a cold-start full pass (no ROIs yet): the braking cone padded by cone_margin_m makes a box mandatory, so a
    # detection placed just outside the cone's edge (a pedestrian found 1 m off, beside a car) still gets the low
    # threshold; without the plan's cone margin only criticality counts
    from mmbev.coordinator.criticality import braking_range_m, cone_half_angle_rad
    speed = 12.0
    d, theta = braking_range_m(speed, crit), cone_half_angle_rad(speed, crit)
    cold = {"full_frame": True, "keyframe": True, "lidar_rois": [], "lidar_roi_mandatory": [],
            "ego_speed_mps": speed, "ego_velocity": [speed, 0.0], "cone_margin_m": 2.0}
    x = d / 2
    edge = type(weak)("pedestrian", np.array([x, x * np.tan(theta) + 1.0, 0.9]), np.array([0.7, 0.7, 1.8]), 0.0,
                      np.array([speed, 0.0]), score=weak.score)  # moving with the ego: no closing speed
    assert not mandatory_mask([edge], {**cold, "cone_margin_m": None}, crit)[0]
    assert mandatory_mask([edge], cold, crit)[0]
    behind = type(weak)("pedestrian", np.array([-30.0, 0.0, 0.9]), np.array([0.7, 0.7, 1.8]), 0.0,
                        np.array([0.0, 0.0]), score=weak.score)
    assert not mandatory_mask([behind], cold, crit)[0]


def test_an_roi_frame_encodes_lidar_on_its_decode_spans_only_and_decodes_what_the_full_map_gives_there(fusion):
    """The LiDAR encoder on an ROI frame decoded on windows (coordination.plan_spans): the map is zero outside the
    spans the fusion head's decode reads, so the branch's cost follows the decoded area; inside the windows the
    boxes are the ones the full LiDAR map gives (up to the spans' edges)."""
    from mmbev.config.schema import load_config
    from mmbev.coordinator.coordination import plan_spans, plan_windows
    from mmbev.model.detector import SparseDecoder
    from mmbev.stages.lidar.step import LidarEncoder
    cfg = load_config(environ={})
    rig = load_rig()
    ctx = cfg.pipeline.decode_context_cells
    rng = np.random.default_rng(3)
    centers = np.array([[12.0, 4.0], [-20.0, -15.0]])
    pts = np.vstack([np.hstack([c + rng.normal(0, 0.8, (200, 2)), rng.uniform(0, 1.8, (200, 1)),
                                rng.uniform(0, 255, (200, 1)), np.zeros((200, 1))]) for c in centers]
                    + [_points(8000, seed=4)]).astype(np.float32)
    plan = {"full_frame": False, "keyframe": False, "lidar_roi_mandatory": [False, False],
            "lidar_rois": [[12.0, 4.0, 6.0, 4.0, 0.0], [-20.0, -15.0, 6.0, 4.0, 0.0]]}
    grid = fusion.cfg.grid
    spans = plan_spans(plan, grid, ctx, mandatory_first=False)
    assert spans and plan_spans(dict(plan, keyframe=True), grid, ctx, False) is None  # keyframes: dense
    assert plan_spans(dict(plan, full_frame=True), grid, ctx, False) is None
    # the encoder's message for a bundle under that plan (points in the LiDAR frame: the rig's inverse)
    to_sensor = np.linalg.inv(rig["LIDAR_TOP"].sensor_to_ego)
    sensor = np.hstack([pts[:, :3] @ to_sensor[:3, :3].T + to_sensor[:3, 3], pts[:, 3:]]).astype(np.float32)
    bundle = Message("bundle", 1, "0", {"points": sensor}, {"frame": 0, "plan": plan, "walls": {}, "stage_s": {}})
    msg = LidarEncoder(rig, fusion, FrameCounter("lidar_encoder")).encode(bundle, cfg, [0, 0, 0])
    bev = msg.arrays["bev"]
    inside = np.zeros(bev.shape[1:], bool)
    for x0, x1, y0, y1 in spans:
        inside[x0:x1, y0:y1] = True
    assert not np.any(bev[:, ~inside]) and np.any(bev[:, inside])
    assert msg.meta["lidar_cell_fraction"] == pytest.approx(inside.mean(), abs=0.05) and inside.mean() < 0.3
    assert msg.meta["lidar_points_kept"] < msg.meta["lidar_points"]
    wins = plan_windows(plan, grid, ctx, "all")
    sparse = SparseDecoder(fusion, bev, None, ctx)
    sparse.add(wins)
    full = SparseDecoder(fusion, fusion.lidar_features(pts), None, ctx)
    full.add(wins)
    near = lambda boxes: sorted((b.class_name, round(float(b.center[0])), round(float(b.center[1])))  # noqa: E731
                                for b in boxes if np.min(np.hypot(*(np.asarray(b.center[:2]) - centers).T)) < 3)
    assert near(sparse.boxes(0.2)) == near(full.boxes(0.2)) and near(full.boxes(0.2))


def test_with_the_lane_on_a_keyframe_decodes_the_grid_once(fusion):
    """The lane publishes the mandatory set, so the fusion head's keyframe does not decode its mandatory windows
    first and then the whole grid again (on_mandatory None); with the lane off it still goes mandatory first."""
    from mmbev.config.schema import CriticalityConfig, DetectorConfig, load_config
    from mmbev.coordinator.coordination import mandatory_first_decode
    from mmbev.model.detector import SparseDecoder
    from mmbev.stages.fusion.decode import decode_plan
    _, lidar = _clustered(fusion, seed=5, half_range=30)
    plan = {"full_frame": True, "keyframe": True, "lidar_rois": [[10.0, 0.0, 6.0, 4.0, 0.0]],
            "lidar_roi_mandatory": [True]}
    on = load_config(environ={})
    assert on.lane.enabled and not mandatory_first_decode(on)
    assert mandatory_first_decode(load_config(profile="dense", environ={}))
    dec = SparseDecoder(fusion, lidar, None)
    decode_plan(dec, plan, on.pipeline, DetectorConfig(), CriticalityConfig(), None)
    assert dec.dense and dec.windows == [] and dec.cells == 0
    staged, seen = SparseDecoder(fusion, lidar, None), []
    decode_plan(staged, plan, on.pipeline, DetectorConfig(), CriticalityConfig(), seen.append)
    assert seen and staged.windows and staged.dense  # lane off: mandatory windows first, then the grid


def test_the_lift_geometry_is_memoised_per_calibration_and_matches_a_fresh_one(fusion):
    rig = load_rig()
    images = _images(fusion, rig, seed=2)
    first = fusion.camera_features(images, rig)
    lift = fusion.model.view_transform
    assert len(lift.__dict__.get("_geom_cache", {})) >= 1
    lift.__dict__["_geom_cache"].clear()
    again = fusion.camera_features(images, rig)
    np.testing.assert_array_equal(first, again)
    sub = type(rig)({c: rig[c] for c in rig.cameras[:2]}, rig.vehicle)  # another calibration: its own entry
    fusion.camera_features({c: images[c] for c in sub.cameras}, sub)
    assert len(lift.__dict__["_geom_cache"]) == 2
