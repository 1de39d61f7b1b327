"""Training augmentation (y-mirror + global rotation) keeps LiDAR, boxes and camera geometry consistent; the
learning-rate schedule; resume reproduces an augmented, scheduled run."""

import numpy as np
import pytest
import torch

from mmbev.core.geometry import BevGrid
from mmbev.core.geometry import invert_transform, points_in_box, transform_points
from mmbev.model.bevfusion import NetworkConfig
from mmbev.training.data import augment_sample
from mmbev.training.train import FINAL_LR_FRACTION, Trainer
from mmbev.core.sensors import load_rig

TINY = NetworkConfig(grid=BevGrid(cell_m=1.0, range_m=24.0), image_height=32, image_width=64, depth_bins=8,
                   depth_step_m=3.0, camera_channels=16, camera_bev_channels=8, lidar_channels=16, bev_channels=16)


def synthetic_sample(seed=0, h=32, w=64):
    rng = np.random.default_rng(seed)
    rig = load_rig()
    cams = rig.cameras
    box = np.array([8.0, 3.0, 0.8, 1.8, 4.5, 1.6, 0.4, 2.0, -1.0])
    # points on the box and scattered around
    local = rng.uniform(-0.5, 0.5, (200, 3)) * box[[4, 3, 5]]
    c, s = np.cos(box[6]), np.sin(box[6])
    inside = np.c_[box[0] + c * local[:, 0] - s * local[:, 1], box[1] + s * local[:, 0] + c * local[:, 1],
                   box[2] + local[:, 2]]
    outside = np.c_[rng.uniform(-20, 20, (300, 2)), rng.uniform(0, 2, 300)]
    xyz = np.r_[inside, outside]
    pts = np.c_[xyz, rng.uniform(0, 255, len(xyz)), np.zeros(len(xyz))].astype(np.float32)
    s_ = w / 1600
    resize = np.array([[s_, 0, 0.5 * s_ - 0.5], [0, h / 900, 0.5 * h / 900 - 0.5], [0, 0, 1]])
    return {"images": rng.integers(0, 255, (len(cams), h, w, 3), dtype=np.uint8),
            "depth": rng.uniform(1, 30, (len(cams), h, w)).astype(np.float16), "points": pts,
            "boxes": box[None], "labels": np.array([0]),
            "cam_to_ego": np.stack([rig[ch].sensor_to_ego for ch in cams]),
            "intrinsic": np.stack([rig[ch].intrinsic for ch in cams]),
            "image_transform": np.repeat(resize[None], len(cams), axis=0)}


@pytest.mark.parametrize("flip,angle", [(False, 0.3), (True, 0.0), (True, -0.35)])
def test_augmentation_moves_everything_together(flip, angle):
    s = synthetic_sample()
    a = augment_sample(s, flip, angle)
    box = a["boxes"][0]
    n_inside = points_in_box(s["points"][:, :3], s["boxes"][0, :3], s["boxes"][0, 3:6], s["boxes"][0, 6]).sum()
    assert n_inside >= 200
    assert points_in_box(a["points"][:, :3], box[:3], box[3:6], box[6]).sum() == n_inside
    assert np.isclose(np.hypot(*box[:2]), np.hypot(*s["boxes"][0, :2]))  # a rigid motion about the ego origin
    assert np.isclose(np.hypot(*box[7:9]), np.hypot(*s["boxes"][0, 7:9]))
    # every point seen from every camera lands at the same camera-frame position: images stay valid
    for i in range(len(s["cam_to_ego"])):
        before = transform_points(invert_transform(s["cam_to_ego"][i]), s["points"][:, :3].astype(float))
        after = transform_points(np.linalg.inv(a["cam_to_ego"][i]), a["points"][:, :3].astype(float))
        assert np.allclose(before, after, atol=1e-3)
    assert s["points"] is not a["points"] and np.array_equal(s["boxes"][0], synthetic_sample()["boxes"][0])


def test_learning_rate_warms_up_then_follows_a_cosine():
    t = Trainer(TINY.replace(use_camera=False), lambda i: None, 1, lr=1e-3, total_steps=200)
    f = [t._lr_factor(k) for k in range(0, 260, 10)]
    assert f[0] < 0.1 and np.isclose(t._lr_factor(19), 1.0)  # warmup = total // 10 here
    assert all(b <= a + 1e-12 for a, b in zip(f[2:], f[3:]))
    assert np.isclose(t._lr_factor(200), FINAL_LR_FRACTION) and np.isclose(t._lr_factor(250), FINAL_LR_FRACTION)
    assert Trainer(TINY, lambda i: None, 1)._lr_factor(10 ** 6) == 1.0
    with pytest.raises(ValueError, match="total_steps"):
        Trainer(TINY, lambda i: None, 1, total_steps=0)


def test_resume_reproduces_an_augmented_scheduled_run(tmp_path):
    data = [synthetic_sample(0), synthetic_sample(1)]
    torch.set_num_threads(2)
    kw = dict(seed=5, batch_size=1, augment=True, total_steps=20)
    straight = Trainer(TINY, lambda i: data[i], 2, **kw)
    expected = [straight.step() for _ in range(4)]
    first = Trainer(TINY, lambda i: data[i], 2, **kw)
    got = [first.step() for _ in range(2)]
    first.save(tmp_path / "ckpt.pt")
    torch.manual_seed(7)
    np.random.default_rng(3)
    resumed = Trainer(TINY, lambda i: data[i], 2, **dict(kw, seed=11))
    resumed.load(tmp_path / "ckpt.pt")
    got += [resumed.step() for _ in range(2)]
    assert np.allclose([g["total"] for g in got], [e["total"] for e in expected], rtol=1e-5, atol=1e-6)
    assert [g["lr"] for g in got] == pytest.approx([e["lr"] for e in expected])


def test_photometric_augment_changes_appearance_not_geometry():
    """Camera appearance randomisation: same shape and dtype, brightness and colour balance moved, each camera its
    own white balance, the same draw for the same seed, and the geometry (where an edge is) unchanged."""
    from mmbev.training.data import photometric_augment
    rng = np.random.default_rng(0)
    imgs = np.full((6, 36, 64, 3), 120, np.uint8)
    imgs[:, :, 32:] = 200  # a vertical edge at x = 32
    outs = [photometric_augment(imgs, np.random.default_rng(s)) for s in range(8)]
    for out in outs:
        assert out.shape == imgs.shape and out.dtype == np.uint8
        edge = np.abs(np.diff(out.astype(float).mean(axis=(0, 1, 3))))
        assert int(np.argmax(edge)) in (30, 31, 32)  # blur spreads it by a pixel at most
    means = [o.mean() for o in outs]
    assert max(means) - min(means) > 20  # exposure varies between samples
    per_cam = outs[0].reshape(6, -1, 3).mean(axis=1)
    assert np.ptp(per_cam[:, 0] / per_cam[:, 2]) > 0.01  # white balance differs between the cameras
    assert np.array_equal(photometric_augment(imgs, np.random.default_rng(3)), outs[3])
    assert not np.array_equal(imgs, photometric_augment(imgs, rng))


def test_newest_sweeps_stay_within_min_and_max():
    """--min-sweeps 1 --max-sweeps 2 trains the lane's regime (one sweep, sometimes two) from 10-sweep samples."""
    from mmbev.training.train import keep_newest_sweeps
    dts = -0.05 * np.arange(10)
    pts = np.zeros((1000, 5), np.float32)
    pts[:, 4] = np.repeat(dts, 100)
    rng = np.random.default_rng(0)
    kept = [len(np.unique(keep_newest_sweeps({"points": pts}, rng, 1, 2)["points"][:, 4])) for _ in range(200)]
    assert set(kept) == {1, 2}
    for k in (1, 2):  # always the newest ones
        out = keep_newest_sweeps({"points": pts}, np.random.default_rng(k), k, k)["points"]
        assert np.allclose(np.unique(out[:, 4])[::-1], dts[:k])
    everything = [len(np.unique(keep_newest_sweeps({"points": pts}, rng, 1)["points"][:, 4])) for _ in range(300)]
    assert max(everything) == 10 and min(everything) == 1
    with pytest.raises(ValueError, match="max_sweeps"):
        Trainer(TINY, lambda i: synthetic_sample(i), 1, min_sweeps=3, max_sweeps=2)
