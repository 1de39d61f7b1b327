"""The shipped detector weights: they load, run on a small input with finite outputs, stay small; export from a
checkpoint round-trips; a missing or wrong file is refused with a clear error."""

import numpy as np
import pytest
import torch

from mmbev.core.geometry import BevGrid
from mmbev.model.bevfusion import BEVFusion, NetworkConfig
from mmbev.model.targets import decode
from mmbev.training.train import Trainer
from mmbev.model.weights import (MAX_WEIGHTS_BYTES, WeightsError, default_weights_path, export_weights,
                                 load_weights)
from mmbev.core.sensors import load_rig

TINY = NetworkConfig(grid=BevGrid(cell_m=1.0, range_m=24.0), image_height=32, image_width=64, depth_bins=8,
                   depth_step_m=3.0, camera_channels=16, camera_bev_channels=8, lidar_channels=16, bev_channels=16)


def small_batch(cfg: NetworkConfig, n_points: int = 3000, seed: int = 0) -> dict:
    """A frame shaped like a real one: ego-frame points around the car, the real rig's cameras at the network
    size (image transform = the 1600x900 -> network resize)."""
    rng = np.random.default_rng(seed)
    pts = np.zeros((n_points, 5), np.float32)
    pts[:, 0] = rng.uniform(-40, 40, n_points)
    pts[:, 1] = rng.uniform(-40, 40, n_points)
    pts[:, 2] = rng.uniform(0, 2, n_points)
    pts[:, 3] = rng.uniform(0, 255, n_points)
    batch = {"points": [torch.from_numpy(pts)]}
    if cfg.use_camera:
        rig = load_rig()
        cams = rig.cameras
        s = cfg.image_width / 1600
        resize = np.array([[s, 0, 0.5 * s - 0.5], [0, cfg.image_height / 900, 0.5 * cfg.image_height / 900 - 0.5],
                           [0, 0, 1]])
        batch["images"] = torch.from_numpy(rng.integers(0, 255, (1, len(cams), 3, cfg.image_height,
                                                                  cfg.image_width), dtype=np.uint8))
        batch["cam_to_ego"] = torch.tensor(np.stack([rig[c].sensor_to_ego for c in cams])[None]).float()
        batch["intrinsic"] = torch.tensor(np.stack([rig[c].intrinsic for c in cams])[None]).float()
        batch["image_transform"] = torch.tensor(np.repeat(resize[None, None], len(cams), axis=1)).float()
    return batch


@pytest.mark.parametrize("kind", ["fusion", "lidar"])
def test_shipped_weights_load_and_give_finite_outputs(kind):
    path = default_weights_path(kind)
    assert path.is_file(), f"shipped weights missing: {path}"
    assert path.stat().st_size < MAX_WEIGHTS_BYTES
    assert path.with_suffix(".json").is_file(), "provenance JSON beside the weights"
    torch.set_num_threads(2)
    model, cfg = load_weights(kind)
    assert not model.training and cfg.use_camera == (kind == "fusion")
    assert all(p.dtype == torch.float32 for p in model.parameters())
    with torch.no_grad():
        out = model(small_batch(cfg))
    n = cfg.grid.size
    assert out["heatmap"].shape == (1, 10, n, n)
    for k in ("heatmap", "offset", "z", "size", "rot", "vel"):
        assert torch.isfinite(out[k]).all(), k
    boxes, scores, labels = decode(out, cfg.grid)[0]
    assert boxes.shape[1] == 9 and np.isfinite(boxes[:, :7]).all() and len(scores) == len(labels)


def test_missing_or_wrong_weights_are_refused(tmp_path):
    with pytest.raises(WeightsError, match="no fusion weights at"):
        load_weights("fusion", tmp_path / "nothing.pt")
    with pytest.raises(ValueError, match="kind must be one of"):
        load_weights("camera")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    with pytest.raises(WeightsError, match="cannot read weights file"):
        load_weights("lidar", junk)
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(WeightsError, match="not an mmbev weights file"):
        load_weights("lidar", tmp_path / "foreign.pt")


def test_export_round_trips_a_checkpoint_in_fp16(tmp_path):
    torch.manual_seed(0)
    cfg = TINY.replace(use_camera=False)
    batch = small_batch(cfg, 500)
    trainer = Trainer(cfg, lambda i: None, 1)
    trainer.save(tmp_path / "ckpt.pt")
    path = export_weights(tmp_path / "ckpt.pt", "lidar", tmp_path / "lidar.pt")
    with pytest.raises(WeightsError, match="holds a lidar model"):
        export_weights(tmp_path / "ckpt.pt", "fusion", tmp_path / "fusion.pt")
    with pytest.raises(WeightsError, match="holds 'lidar' weights"):
        load_weights("fusion", path)
    model, loaded_cfg = load_weights("lidar", path)
    assert loaded_cfg == cfg
    reference = trainer.model.eval()
    with torch.no_grad():
        a, b = reference(batch)["heatmap"], model(batch)["heatmap"]
    assert torch.allclose(a, b, atol=2e-2, rtol=1e-2)  # fp16 storage
    fp32 = export_weights(tmp_path / "ckpt.pt", "lidar", tmp_path / "lidar32.pt", half=False)
    with torch.no_grad():
        assert torch.allclose(a, load_weights("lidar", fp32)[0](batch)["heatmap"], atol=1e-6)
    assert isinstance(reference, BEVFusion)


def test_export_can_average_a_fine_tune_with_the_weights_it_started_from(tmp_path):
    """--average-with: the exported tensors are the mean of the checkpoint's and the given weights' (a weight-space
    ensemble); a file of another config or kind is refused with the reason."""
    cfg = TINY.replace(use_camera=False)
    Trainer(cfg, lambda i: None, 1, seed=0).save(tmp_path / "a.pt")
    Trainer(cfg, lambda i: None, 1, seed=1).save(tmp_path / "b.pt")
    wa = export_weights(tmp_path / "a.pt", "lidar", tmp_path / "wa.pt", half=False)
    mean = export_weights(tmp_path / "b.pt", "lidar", tmp_path / "mean.pt", half=False, average_with=wa)
    sa = torch.load(wa, weights_only=True)["state_dict"]
    sb = torch.load(tmp_path / "b.pt", weights_only=False)["model"]
    sm = torch.load(mean, weights_only=True)["state_dict"]
    k = next(k for k, v in sm.items() if v.is_floating_point() and v.numel() > 1 and not torch.equal(sa[k], sb[k]))
    assert torch.allclose(sm[k], (sa[k] + sb[k]) / 2)
    other = cfg.replace(lidar_channels=cfg.lidar_channels * 2)
    Trainer(other, lambda i: None, 1).save(tmp_path / "c.pt")
    with pytest.raises(WeightsError, match="another configuration"):
        export_weights(tmp_path / "c.pt", "lidar", tmp_path / "bad.pt", average_with=wa)
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(WeightsError, match="not an mmbev weights file"):
        export_weights(tmp_path / "b.pt", "lidar", tmp_path / "bad.pt", average_with=tmp_path / "foreign.pt")
    with pytest.raises(WeightsError, match="cannot read weights file"):  # a checkpoint is not a weights file
        export_weights(tmp_path / "b.pt", "lidar", tmp_path / "bad.pt", average_with=tmp_path / "a.pt")


def test_the_network_shape_is_the_schemas_and_each_weights_file_records_a_valid_one():
    """config.schema.NetworkConfig is the one definition of the network's shape: a bad value is refused with the
    field named, a weights file's recorded shape is checked against it, and it round-trips through the file."""
    import pydantic
    from mmbev.model.weights import config_from_dict, config_to_dict
    for bad, field in (({"feature_stride": 12}, "feature_stride"), ({"depth_bins": 1}, "depth_bins"),
                       ({"pillar_pool": "sum"}, "pillar_pool"), ({"image_width": 250}, "multiple of 16"),
                       ({"z_min_m": 7.0}, "z_max_m must exceed"), ({"unknown_knob": 1}, "unknown_knob")):
        with pytest.raises(pydantic.ValidationError, match=field):
            NetworkConfig(**bad)
    assert config_from_dict(config_to_dict(TINY)) == TINY
    for kind in ("fusion", "lidar"):
        recorded = torch.load(default_weights_path(kind), weights_only=True, map_location="cpu")["config"]
        cfg = config_from_dict(recorded)
        assert cfg.use_camera == (kind == "fusion") and cfg.grid.size == 128
    with pytest.raises(pydantic.ValidationError):
        config_from_dict({**config_to_dict(TINY), "depth_step_m": -1.0})
