"""The shipped fusion detector runs end to end on the real nuScenes keyframe: real 1600x900 JPEGs and the real
LiDAR through the real calibration into the model's input layout, out come ego-frame boxes. Shapes and the
calibration path are checked here, not accuracy (a sim-trained model; see model/weights/README.md)."""
from pathlib import Path

import numpy as np
import pytest
import torch

DATA = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "nuscenes-mini-1"

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def real_sample():
    if not DATA.is_dir():
        pytest.skip(f"real nuScenes keyframe not found at {DATA}")
    from mmbev.training.realdata import sample_from_nuscenes
    from mmbev.model.weights import load_weights
    from mmbev.nuscenes_io.reader import NuScenesReader

    reader = NuScenesReader(DATA)
    model, cfg = load_weights("fusion")
    token = reader.sample_tokens()[0]
    sample, pose = sample_from_nuscenes(reader, token, cfg)
    return reader, model, cfg, sample, pose


def test_real_keyframe_becomes_a_model_sample(real_sample):
    reader, model, cfg, sample, pose = real_sample
    assert sample["images"].shape == (6, cfg.image_height, cfg.image_width, 3) and sample["images"].dtype == np.uint8
    assert tuple(sample["source_image_wh"]) == (1600, 900)
    pts = sample["points"]
    # 34688 returns, 8029 of them within 1 m of the sensor (the ego's roof): dropped as the sync stage drops them
    assert pts.shape == (34688 - 8029, 5) and pts.dtype == np.float32
    assert np.all(pts[:, 4] == 0)  # one sweep: dt = 0, the ring column is gone
    assert 0 <= pts[:, 3].min() and pts[:, 3].max() <= 255  # real intensity, 0..255 like the sim's
    # ego frame: the ground lies near z = 0 (the LiDAR sits ~1.8 m up, so it would be near -1.8 in its own frame)
    assert abs(np.percentile(pts[:, 2], 10)) < 0.6
    rig = reader.rig
    for i, ch in enumerate(rig.cameras):
        # the camera's extrinsic moved to the LiDAR stamp: close to the static calibration (ego ~9 m/s, <= 50 ms)
        delta = sample["cam_to_ego"][i][:3, 3] - rig[ch].sensor_to_ego[:3, 3]
        assert np.linalg.norm(delta) < 0.6, (ch, delta)
        assert np.allclose(sample["intrinsic"][i], rig[ch].intrinsic)
    # The image transform maps the real image's centre pixel to the network image's centre pixel.
    centre = sample["image_transform"][0] @ np.array([799.5, 449.5, 1.0])
    assert np.allclose(centre[:2], [(cfg.image_width - 1) / 2, (cfg.image_height - 1) / 2])
    assert len(sample["labels"]) > 0 and sample["boxes"].shape == (len(sample["labels"]), 9)


def test_fusion_model_runs_end_to_end_on_the_real_frame(real_sample):
    from mmbev.training.evaluate import detect
    from mmbev.training.realdata import recall_report

    _, model, cfg, sample, _ = real_sample
    torch.set_num_threads(2)
    boxes, scores, labels = detect(model, sample, score_threshold=0.1)
    assert boxes.shape == (len(scores), 9) and labels.shape == scores.shape
    assert np.isfinite(boxes[:, :7]).all() and np.all((scores >= 0.1) & (scores <= 1))
    assert np.all(np.abs(boxes[:, :2]) <= cfg.grid.range_m + 1)
    rep = recall_report(sample, (boxes, scores, labels))
    assert rep["gt_objects"] > 0 and 0 <= rep["matched"] <= rep["gt_objects"]
