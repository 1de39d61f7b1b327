"""Training on world samples: the seed split, the sample cache, loss going down on a tiny set, and checkpoint
resume reproducing an uninterrupted run."""

import numpy as np
import pytest
import torch

from mmbev.core.geometry import BevGrid
from mmbev.model.bevfusion import NetworkConfig
from mmbev.training.data import SampleCache, SampleSpec, check_training_seed, collate, training_specs
from mmbev.training.train import Trainer, load_model

TINY = NetworkConfig(grid=BevGrid(cell_m=1.0, range_m=24.0), image_height=32, image_width=64, depth_bins=8,
                   depth_step_m=3.0, camera_channels=16, camera_bev_channels=8, lidar_channels=16, bev_channels=16)


@pytest.fixture(scope="module")
def samples(tmp_path_factory):
    cache = SampleCache(TINY, tmp_path_factory.mktemp("samples"))
    specs = training_specs(["urban"], [1000], frames_per_scene=2, n_sweeps=2)
    return [cache.get(s) for s in specs], cache, specs


def test_evaluation_seeds_are_refused_for_training():
    for seed in (0, 99, 500):
        with pytest.raises(ValueError, match="reserved for evaluation"):
            check_training_seed(seed)
    assert check_training_seed(1000) == 1000
    with pytest.raises(ValueError):
        training_specs(["urban"], [7], 1)
    with pytest.raises(ValueError, match="sweeps before"):
        SampleSpec("urban", 1000, sweep_index=2, n_sweeps=5)


def test_samples_are_ego_frame_and_cached(samples):
    data, cache, specs = samples
    s = data[0]
    assert s["images"].shape == (6, 32, 64, 3) and s["images"].dtype == np.uint8
    assert s["depth"].shape == (6, 32, 64) and (s["depth"] > 0).any()
    assert s["points"].shape[1] == 5 and len(np.unique(s["points"][:, 4])) == 2  # dt of the two sweeps
    # ego frame: the ground is near z = 0 (the LiDAR sits ~1.8 m up, so sensor-frame ground is near -1.8)
    assert abs(np.median(s["points"][:, 2])) < 0.6
    assert len(s["boxes"]) > 0 and np.all(s["boxes"][:, 3:6] > 0)
    assert cache.path(specs[0]).exists()
    again = cache.get(specs[0])
    assert all(np.array_equal(again[k], s[k]) for k in s)
    batch, targets = collate(data, TINY)
    assert batch["images"].shape == (2, 6, 3, 32, 64) and targets["heatmap"].shape == (2, 10, 48, 48)
    assert (targets["depth_bins"] >= 0).any()


@pytest.mark.parametrize("use_camera", [True, False])
def test_loss_goes_down_on_a_tiny_set(samples, use_camera):
    cfg = TINY.replace(use_camera=use_camera)
    data = samples[0]
    torch.set_num_threads(2)
    trainer = Trainer(cfg, lambda i: data[i], len(data), seed=0, batch_size=2, lr=3e-3)
    losses = [trainer.step()["total"] for _ in range(10)]
    assert np.mean(losses[-3:]) < 0.7 * np.mean(losses[:2]), losses


def test_resume_gives_the_same_next_loss_as_an_uninterrupted_run(samples, tmp_path):
    data = samples[0]
    straight = Trainer(TINY, lambda i: data[i], len(data), seed=3, batch_size=1)
    expected = [straight.step()["total"] for _ in range(4)]
    first = Trainer(TINY, lambda i: data[i], len(data), seed=3, batch_size=1)
    got = [first.step()["total"] for _ in range(2)]
    first.save(tmp_path / "ckpt.pt")
    torch.manual_seed(123)  # disturb the global RNG: the checkpoint must restore it
    resumed = Trainer(TINY, lambda i: data[i], len(data), seed=99, batch_size=1)  # wrong seed on purpose
    resumed.load(tmp_path / "ckpt.pt")
    got += [resumed.step()["total"] for _ in range(2)]
    assert resumed.step_count == 4
    assert np.allclose(got, expected, rtol=1e-5, atol=1e-6), (got, expected)
    model = load_model(tmp_path / "ckpt.pt")
    assert not model.training and model.cfg == TINY
    other = TINY.replace(bev_channels=8)
    with pytest.raises(ValueError, match="another model config"):
        Trainer(other, lambda i: data[i], len(data)).load(tmp_path / "ckpt.pt")


def test_class_balanced_weights_give_every_class_about_the_same_share():
    from mmbev.training.train import class_balanced_weights
    # 8 samples of cars only, 2 with a car and a trailer (class 4), 1 empty
    labels = [[0, 0]] * 8 + [[0, 4]] * 2 + [[]]
    w = class_balanced_weights(labels, 10)
    assert w.shape == (11,)
    p = w / w.sum()
    share = {c: sum(p[i] for i, lab in enumerate(labels) if c in lab) for c in (0, 4)}
    assert share[4] > 0.4, "the rare class should draw about as many batches as the common one"
    assert w[8] > w[0] and w[10] == pytest.approx(w[0])  # a trailer sample outweighs a car-only one
    with pytest.raises(ValueError):
        class_balanced_weights([[12]], 10)


def test_weighted_sample_order_follows_the_weights(samples):
    data, cache, specs = samples
    # the weights' labels are read from the cache alone, and are the samples' own
    for sample, spec in zip(data, specs):
        np.testing.assert_array_equal(cache.labels(spec), sample["labels"])
    weights = np.zeros(len(data))
    weights[1] = 1.0  # all mass on one sample
    t = Trainer(TINY, lambda i: data[i], len(data), seed=0, batch_size=1, sample_weights=weights)
    assert set(t.order.tolist()) == {1}
    with pytest.raises(ValueError):
        Trainer(TINY, lambda i: data[i], len(data), sample_weights=[1.0])
    with pytest.raises(ValueError):
        Trainer(TINY, lambda i: data[i], len(data), sample_weights=np.zeros(len(data)))


def test_offset_radius_adds_the_centre_offset_loss_around_each_centre(samples):
    data, _, _ = samples
    plain = Trainer(TINY, lambda i: data[i], len(data), seed=0, batch_size=1)
    assert "offset_aux" not in plain.step()
    t = Trainer(TINY, lambda i: data[i], len(data), seed=0, batch_size=1, offset_radius=2)
    parts = t.step()
    assert parts["offset_aux"] > 0 and np.isfinite(parts["total"])
    with pytest.raises(ValueError):
        Trainer(TINY, lambda i: data[i], len(data), offset_radius=9)
