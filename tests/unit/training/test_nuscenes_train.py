"""Training on a real nuScenes-format dataset (`mmbev train --dataset nuscenes:DIR`): multi-sweep samples through
the project's reader agree with the sim path's ego-motion compensation, bad datasets and empty splits are refused
in one line, the crowd peak rule lets adjacent same-class objects both decode, and the real keyframe is
overfitted to >= 95% recall of its scored objects through the CLI (skipped when ../shared/data/nuscenes-mini-1 is
absent)."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mmbev.core.classes import CLASS_INDEX
from mmbev.model.bevfusion import NetworkConfig
from mmbev.core.geometry import BevGrid

DATA = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "nuscenes-mini-1"
LIDAR_CFG = NetworkConfig(use_camera=False)


def _train(argv) -> int:
    import argparse

    from mmbev.training.train import add_arguments, run

    p = argparse.ArgumentParser()
    add_arguments(p)
    return run(p.parse_args(argv))


def test_peak_gap_lets_adjacent_same_class_objects_both_decode():
    from mmbev.model.targets import decode, encode_targets

    grid = BevGrid(cell_m=0.8, range_m=51.2)
    ped = CLASS_INDEX["pedestrian"]
    # two pedestrians 0.75 m apart (adjacent 0.8 m cells) and a car far away
    boxes = np.array([[10.1, 5.1, 0.9, 0.6, 0.7, 1.7, 0.0, 0.0, 0.0],
                      [10.85, 5.1, 0.9, 0.6, 0.7, 1.7, 0.0, 0.0, 0.0],
                      [-20.0, 3.0, 0.8, 1.9, 4.5, 1.6, 0.3, 1.0, 0.0]])
    labels = np.array([ped, ped, CLASS_INDEX["car"]])

    def decoded(gap):
        t = encode_targets(boxes, labels, grid, peak_gap=gap)
        n = grid.size
        reg = np.zeros((10, n, n), np.float32)
        for cell, r in zip(t["index"][t["mask"]], t["regression"][t["mask"]]):
            reg[:, cell // n, cell % n] = r
        # a model's output never ties two cells exactly: jitter the target peaks a little
        heat = t["heatmap"] * (1 - 1e-3 * np.random.default_rng(0).random(t["heatmap"].shape, dtype=np.float32))
        out = {"heatmap": torch.from_numpy(np.log(heat + 1e-6) - np.log1p(-heat + 1e-6))[None]}
        for key, (a, b) in {"offset": (0, 2), "z": (2, 3), "size": (3, 6), "rot": (6, 8), "vel": (8, 10)}.items():
            out[key] = torch.from_numpy(reg[a:b])[None]
        return t, decode(out, grid, score_threshold=0.5)[0]

    t0, (b0, _, l0) = decoded(0)
    assert (l0 == ped).sum() == 1  # the centre-cell rule: one peak for the pair, whatever a model learns
    t2, (b2, _, l2) = decoded(2)
    assert t2["mask"].sum() == 3 and (l2 == ped).sum() == 2
    got = np.sort(b2[l2 == ped][:, 0])
    np.testing.assert_allclose(got, [10.1, 10.85], atol=1e-4)  # the moved peak's offset reaches its true centre
    car = b2[l2 == CLASS_INDEX["car"]][0]
    np.testing.assert_allclose(car[:2], [-20.0, 3.0], atol=1e-4)
    with pytest.raises(ValueError, match="peak_gap"):
        from mmbev.training.train import Trainer
        Trainer(LIDAR_CFG, lambda i: {}, 1, peak_gap=7)


@pytest.mark.slow
def test_multi_sweep_sample_through_the_reader_matches_the_sim_compensation(tmp_path):
    """A sim world's nuScenes export (sweeps/ between keyframes) read back with n_sweeps = 4 gives the points the
    sim path computes from the same world's sweeps (compensate_sweeps into the keyframe, then ego frame)."""
    from mmbev.core.geometry import transform_points
    from mmbev.core.sensors import LIDAR
    from mmbev.training.data import lidar_stamps
    from mmbev.training.evaluate import export_for_eval
    from mmbev.training.realdata import sample_from_nuscenes
    from mmbev.nuscenes_io.reader import NuScenesReader
    from mmbev.sim import World
    from mmbev.stages.sync.bundle import compensate_sweeps

    root = export_for_eval("urban", 0, 0.6, tmp_path)
    reader = NuScenesReader(root)
    token = reader.sample_tokens()[1]  # the second keyframe: 10 sweeps after the first
    sample, pose = sample_from_nuscenes(reader, token, LIDAR_CFG, n_sweeps=4)
    assert "images" not in sample  # a LiDAR-only cfg reads no camera
    dts = np.unique(sample["points"][:, 4])
    assert len(dts) == 4 and dts.max() == 0 and np.allclose(np.diff(dts), 0.05, atol=1e-3)  # 20 Hz sweeps (jittered)

    world = World("urban", 0)
    stamps = lidar_stamps(world)
    i = int(np.argmin(np.abs(np.asarray(stamps) - int(sample["stamp_ns"]))))
    assert abs(stamps[i] - int(sample["stamp_ns"])) < 1000  # the export keeps microseconds
    sweeps = [world.lidar_sweep(t)[0] for t in stamps[i - 3:i + 1]]
    want = compensate_sweeps(sweeps, world.rig[LIDAR])
    want[:, :3] = transform_points(world.rig[LIDAR].sensor_to_ego, want[:, :3])
    assert sample["points"].shape == want.shape
    np.testing.assert_allclose(sample["points"], want, atol=2e-3)
    # The keyframe alone (n_sweeps = 1) is the dt = 0 subset; a dataset without sweeps/ gives that too.
    one, _ = sample_from_nuscenes(reader, token, LIDAR_CFG, n_sweeps=1)
    np.testing.assert_array_equal(one["points"], sample["points"][sample["points"][:, 4] == 0])
    assert len(sample["boxes"]) > 0 and sample["boxes"].shape[1] == 9


def test_bad_dataset_and_empty_split_are_refused_in_one_line(tmp_path, capsys):
    assert _train(["--dataset", f"nuscenes:{tmp_path}", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mmbev train:") and "no nuScenes version folder" in err and "\n" not in err
    assert _train(["--dataset", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "nuscenes:DIR" in capsys.readouterr().err
    if not DATA.is_dir():
        pytest.skip(f"real nuScenes keyframe not found at {DATA}")
    assert _train(["--dataset", f"nuscenes:{DATA}", "--split", "mini_val", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "holds none of the scenes" in err and "scene-0061" in err and "\n" not in err
    assert _train(["--dataset", f"nuscenes:{DATA}", "--split", "scene-0061,scene-9", "--out",
                   str(tmp_path / "o")]) == 2
    assert "scene-9" in capsys.readouterr().err


@pytest.mark.realdata
@pytest.mark.slow
def test_overfitting_the_real_keyframe_finds_95_percent_of_its_scored_objects(tmp_path):
    """`mmbev train --dataset nuscenes:DATA --split all` from the shipped LiDAR-only weights, no augmentation, a
    few dozen steps: the trained checkpoint then finds >= 95% of the keyframe's scored objects (realdata's
    recall: same class, BEV centre within 2 m, GT within 50 m with >= 1 LiDAR point), where the shipped weights
    find about a third. It proves the real-data path (sample, targets, checkpoint), not generalisation."""
    if not DATA.is_dir():
        pytest.skip(f"real nuScenes keyframe not found at {DATA}")
    from mmbev.training.evaluate import detect
    from mmbev.training.realdata import open_dataset, recall_report, sample_from_nuscenes
    from mmbev.training.train import load_model
    from mmbev.model.weights import default_weights_path, load_weights

    torch.set_num_threads(1)
    reader = open_dataset(f"nuscenes:{DATA}")
    shipped, cfg = load_weights("lidar")
    sample, _ = sample_from_nuscenes(reader, reader.sample_tokens()[0], cfg)
    before = recall_report(sample, detect(shipped, sample, 0.1))
    assert before["gt_objects"] == 50 and before["recall"] < 0.5
    out = tmp_path / "run"
    rc = _train(["--model", "lidar", "--dataset", f"nuscenes:{DATA}", "--split", "all", "--steps", "40",
                 "--batch-size", "1", "--lr", "1e-3", "--no-augment", "--min-sweeps", "0", "--peak-gap", "2",
                 "--init-from", str(default_weights_path("lidar")), "--out", str(out), "--cache", str(tmp_path),
                 "--threads", "1", "--save-every", "20"])
    assert rc == 0
    rows = [json.loads(line) for line in (out / "losses.jsonl").read_text().splitlines()]
    assert len(rows) == 40 and np.mean([r["total"] for r in rows[-5:]]) < 0.2 * rows[0]["total"]
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["data"]["samples"] == 1 and prov["data"]["split"] == "all" and prov["steps"] == 40
    assert list((tmp_path / next(p.name for p in tmp_path.iterdir() if p.name.startswith("nuscenes-"))).glob("*.npz"))
    # --resume at the last step continues from the checkpoint: no step, a second run in the provenance
    argv = ["--model", "lidar", "--dataset", f"nuscenes:{DATA}", "--split", "all", "--steps", "40", "--batch-size",
            "1", "--no-augment", "--min-sweeps", "0", "--peak-gap", "2", "--out", str(out), "--cache", str(tmp_path),
            "--threads", "1", "--resume"]
    assert _train(argv) == 0
    prov = json.loads((out / "provenance.json").read_text())
    assert [r["steps"] for r in prov["runs"]] == [40, 0] and prov["steps"] == 40
    assert len((out / "losses.jsonl").read_text().splitlines()) == 40
    model = load_model(out / "checkpoint.pt")
    after = recall_report(sample, detect(model, sample, 0.1))
    print(f"real keyframe recall: shipped {before['matched']}/50, after 40 steps {after['matched']}/50 "
          f"({after['detections']} detections) {after['per_class']}")
    assert after["gt_objects"] == 50
    assert after["recall"] >= 0.95, after


@pytest.mark.realdata
def test_evaluate_scores_a_real_split(tmp_path):
    """python -m mmbev.training.evaluate --dataset nuscenes:DATA --split mini_train: the real keyframe scored with the
    held-out worlds' tables and the devkit, agreeing with realdata's recall; a split with no scene: exit 2."""
    if not DATA.is_dir():
        pytest.skip(f"real nuScenes keyframe not found at {DATA}")
    from mmbev.training.evaluate import detect, main
    from mmbev.training.realdata import open_dataset, recall_report, sample_from_nuscenes
    from mmbev.model.weights import load_weights

    out = tmp_path / "eval"
    assert main(["--dataset", f"nuscenes:{DATA}", "--split", "mini_train", "--models", "lidar", "--threads", "1",
                 "--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["frames"] == 1 and report["split"] == "mini_train" and report["scenes"] == ["scene-0061"]
    rec = report["models"]["lidar"]["recall"]["buckets"]["all"]
    model, cfg = load_weights("lidar")
    reader = open_dataset(f"nuscenes:{DATA}")
    sample, _ = sample_from_nuscenes(reader, reader.sample_tokens()[0], cfg)
    want = recall_report(sample, detect(model, sample, 0.1))
    assert (rec["matched"], rec["objects"]) == (want["matched"], want["gt_objects"]) == (want["matched"], 50)
    devkit = report["models"]["lidar"]["devkit"]
    assert devkit["samples"] == 1 and 0 <= devkit["nuscenes"]["mAP"] < 0.5
    assert json.loads((out / "results-lidar.json").read_text())["results"]
    assert main(["--dataset", f"nuscenes:{DATA}", "--split", "val", "--out", str(out)]) == 2


def test_a_missing_sensor_file_is_one_line(tmp_path, capsys):
    """A dataset whose keyframe LiDAR file is gone: mmbev train says which file, exit 2."""
    if not DATA.is_dir():
        pytest.skip(f"real nuScenes keyframe not found at {DATA}")
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(DATA / "v1.0-mini", copy / "v1.0-mini")
    assert _train(["--model", "lidar", "--dataset", f"nuscenes:{copy}", "--split", "all", "--steps", "1",
                   "--out", str(tmp_path / "o"), "--cache", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip()
    assert "LIDAR_TOP" in err and "is missing" in err and "\n" not in err
