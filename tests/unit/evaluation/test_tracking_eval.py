"""Tracks out (issue 17, part 3) and meta.use_camera (part 4): the tracking-results JSON the mesh writes loads in the
devkit's TrackingBox loader; the devkit's tracking eval (TrackingEval, motmetrics) scores perfect tracks from ground
truth with AMOTA 1 and no ID switch, the fusion head's tracker on noisy detections with a number, and swapped ids
with ID switches; `mmbev eval --tracking` refuses detection results with exit 2 and one line; a LiDAR-only run's
results say use_camera false. One small export of the held-out crossing scene (3 s, 6 keyframes, no cameras)."""
import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from mmbev.commands import eval as evaluation_cli
from mmbev.core.geometry import quat_to_yaw
from mmbev.core.sensors import Box3D
from mmbev.evaluation.dataset import EvaluationError, load_nuscenes, split_sample_tokens
from mmbev.evaluation.tracking import (evaluate_tracking, ground_truth_tracking_results, track_boxes,
                                       tracking_document, validate_tracking_results)
from mmbev.mesh.results import box_to_result, RunCollector, results_documents


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    from mmbev.training.evaluate import export_for_eval
    return export_for_eval("crossing", 2, 3.0, tmp_path_factory.mktemp("exports"))


@pytest.fixture(scope="module")
def nusc(export):
    return load_nuscenes(export)


def _split(nusc):
    return split_sample_tokens(nusc, "mmbev")


def _score(tmp_path, export, doc, name):
    path = tmp_path / name
    path.write_text(json.dumps(doc))
    return evaluate_tracking(export, path)["tracking"]


def _car(x, y, track_id=-1, instance_id="", cls="car"):
    return Box3D(cls, np.array([x, y, 0.8]), np.array([1.9, 4.6, 1.7]), 0.1, np.array([1.0, 0.0]),
                 instance_id=instance_id, score=0.7, track_id=track_id)


def test_tracking_results_of_tracked_boxes_load_in_the_devkit_loader(tmp_path):
    """What `mmbev up --tracking-results` writes: tracking_id is the fusion head's track, a mandatory-lane box the
    full frame does not hold is "lane-<its lane track>", an untracked class (barrier) and a second box of one
    track in a sample (the live merge) are left out, an untracked box (-1, no instance) too; the devkit's own
    loader (load_prediction with TrackingBox) reads the file back box for box."""
    from nuscenes.eval.common.loaders import load_prediction
    from nuscenes.eval.tracking.data_classes import TrackingBox
    from mmbev.evaluation.tracking import tracking_config

    boxes = {"s0": [_car(1, 2, 4), _car(9, 9, -1, "track-2"), _car(30, 1, 4), _car(5, 5, 6, cls="barrier"),
                    _car(7, 7)],
             "s1": [_car(2, 2, 4), _car(10, 9, -1, "track-2")]}
    det, trk = results_documents(boxes, use_camera=False)
    assert det["meta"]["use_camera"] is False and trk["meta"] == det["meta"]
    assert [len(det["results"][t]) for t in ("s0", "s1")] == [5, 2]  # the detection results keep every box
    assert [b["tracking_id"] for b in trk["results"]["s0"]] == ["4", "lane-track-2"]
    assert [b["tracking_id"] for b in trk["results"]["s1"]] == ["4", "lane-track-2"]
    assert trk["results"]["s0"][0]["translation"] == det["results"]["s0"][0]["translation"]
    validate_tracking_results(trk, {"s0", "s1"})
    path = tmp_path / "tracks.json"
    path.write_text(json.dumps(trk))
    tracking_config()  # the devkit's TrackingBox checks names against the config's classes
    loaded, meta = load_prediction(str(path), 500, TrackingBox, verbose=False)
    assert meta["use_camera"] is False
    got = {t: [(b.tracking_id, b.tracking_name, b.tracking_score) for b in loaded[t]] for t in ("s0", "s1")}
    assert got["s0"] == [("4", "car", pytest.approx(0.7)), ("lane-track-2", "car", pytest.approx(0.7))]
    # a detection-results file is refused with what is wrong, as is a repeated id
    with pytest.raises(EvaluationError, match="no tracking_id"):
        validate_tracking_results(det, {"s0", "s1"})
    twice = json.loads(json.dumps(trk))
    twice["results"]["s0"][1]["tracking_id"] = "4"
    with pytest.raises(EvaluationError, match="appears twice"):
        validate_tracking_results(twice, {"s0", "s1"})


def test_use_camera_is_false_for_a_lidar_only_run():
    """meta.use_camera follows the frames: a run whose full frames were all LiDAR-only (the lidar profiles, or a
    camera encoder that never answered) writes False; one fused frame makes it True."""
    lidar_only = SimpleNamespace(frames=[{"lidar_only": True}, {"lidar_only": True}])
    assert RunCollector.used_camera(lidar_only) is False
    assert RunCollector.used_camera(SimpleNamespace(frames=[])) is False
    assert RunCollector.used_camera(SimpleNamespace(frames=[{"lidar_only": True}, {"lidar_only": False}])) is True
    det, trk = results_documents({"s": [_car(1, 1, 0)]}, RunCollector.used_camera(lidar_only))
    assert det["meta"]["use_camera"] is False and trk["meta"]["use_camera"] is False


def test_devkit_amota_perfect_tracks_tracker_tracks_and_swapped_ids(export, nusc, tmp_path):
    tokens = _split(nusc)
    assert len(tokens) >= 5  # a scene of several keyframes: what tracks are made of
    perfect = ground_truth_tracking_results(nusc, tokens)
    m = _score(tmp_path, export, perfect, "perfect.json")
    assert m["overall"]["amota"] == pytest.approx(1.0) and m["overall"]["ids"] == 0
    assert m["overall"]["mota"] == pytest.approx(1.0) and m["overall"]["amotp"] == pytest.approx(0.0, abs=1e-3)

    # The fusion head's tracker on detections = ground truth moved by 0.3 m of noise, ids discarded: its own ids.
    rng = np.random.default_rng(0)
    frames = []
    for tok in tokens:
        boxes = []
        for b in perfect["results"][tok]:
            c = np.array(b["translation"], float)
            c[:2] += rng.normal(0, 0.3, 2)
            boxes.append(Box3D(b["tracking_name"], c, np.array(b["size"]), quat_to_yaw(np.array(b["rotation"])),
                               np.full(2, np.nan), score=0.8))
        frames.append((nusc.get("sample", tok)["timestamp"] * 1000, boxes))
    tracked = track_boxes(frames)
    entries = {tok: [(box_to_result(tok, b), str(b.track_id)) for b in bs] for tok, bs in zip(tokens, tracked)}
    run = _score(tmp_path, export, tracking_document(entries, perfect["meta"]), "tracker.json")
    # (2 Hz keyframes with 0.3 m noise, objects entering and leaving view: the odd switch in the queue)
    assert 0.5 < run["overall"]["amota"] <= 1.0 and run["overall"]["ids"] <= 4
    assert run["overall"]["amotp"] > 0.05  # the noise shows as position error

    # The same tracks, the ids of two cars tracked throughout swapped from the middle on: two more switches.
    cars = sorted(set.intersection(*[{b.track_id for b in bs if b.class_name == "car"} for bs in tracked]))[:2]
    assert len(cars) == 2
    swap = {str(cars[0]): str(cars[1]), str(cars[1]): str(cars[0])}
    half = len(tokens) // 2
    swapped = {tok: [(e, swap.get(tid, tid) if i >= half else tid) for e, tid in entries[tok]]
               for i, tok in enumerate(tokens)}
    bad = _score(tmp_path, export, tracking_document(swapped, perfect["meta"]), "swapped.json")
    assert bad["overall"]["ids"] >= run["overall"]["ids"] + 2
    assert bad["per_class"]["car"]["ids"] >= run["per_class"]["car"]["ids"] + 2
    assert bad["per_class"]["car"]["mota"] < run["per_class"]["car"]["mota"]


def test_eval_tracking_cli_reports_and_refuses_detection_results(export, nusc, tmp_path, capsys):
    def cli(*argv):
        parser = __import__("argparse").ArgumentParser()
        evaluation_cli.add_arguments(parser)
        return evaluation_cli.run(parser.parse_args(list(argv)))
    gt = tmp_path / "gt-tracks.json"
    assert cli("--dataset", str(export), "--tracking", "--write-gt-results", str(gt), "--out",
               str(tmp_path / "m.json")) == 0
    out = capsys.readouterr().out
    assert "AMOTA: 1.0000" in out and "ID switches: 0" in out and "car" in out
    assert json.loads((tmp_path / "m.json").read_text())["tracking"]["overall"]["amota"] == pytest.approx(1.0)
    # a detection-results file (no tracking ids): exit 2, one line saying so
    from mmbev.evaluation.nuscenes import ground_truth_results
    det = tmp_path / "det.json"
    det.write_text(json.dumps(ground_truth_results(nusc, _split(nusc))))
    proc = subprocess.run([sys.executable, "-m", "mmbev.cli", "eval", "--tracking", "--dataset", str(export),
                           "--results", str(det)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mmbev eval: ") and "no tracking_id" in lines[0], proc.stderr


def test_the_tracking_metrics_import_no_transport():
    code = ("import sys, mmbev.evaluation.tracking, mmbev.stages.fusion.tracking; "
            "sys.exit(any(m == 'zenoh' or m.startswith('zenoh.') for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0


@pytest.mark.realdata
def test_real_keyframe_perfect_tracks_in_the_devkit(tmp_path):
    """The real nuScenes keyframe (../shared/data/nuscenes-mini-1, one sample of scene-0061, split mini_train): the
    devkit's tracking eval runs on it and perfect tracks score AMOTA 1 (one keyframe: no track continuity)."""
    from pathlib import Path
    root = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "nuscenes-mini-1"
    if not (root / "v1.0-mini" / "sample.json").is_file():
        pytest.skip(f"no real nuScenes keyframe at {root}")
    nusc = load_nuscenes(root)
    path = tmp_path / "gt.json"
    path.write_text(json.dumps(ground_truth_tracking_results(nusc, split_sample_tokens(nusc, "mini_train"))))
    report = evaluate_tracking(root, path, eval_set="mini_train")
    assert report["samples"] == 1 and report["tracking"]["overall"]["amota"] == pytest.approx(1.0)
    assert report["tracking"]["per_class"]["car"]["gt"] > 0


def test_offline_tracks_follow_each_world_in_time_order_at_the_threshold():
    """training.evaluate --tracking: each world's keyframe detections through the tracker in time order (frames given
    out of order), one tracker per world, boxes under the score threshold left out, the velocity the track's."""
    from mmbev.training.evaluate import offline_tracks

    def entry(tok, x, score):
        return {"sample_token": tok, "translation": [x, 3.0, 0.8], "size": [1.9, 4.6, 1.7],
                "rotation": [1.0, 0.0, 0.0, 0.0], "velocity": [0.0, 0.0], "detection_name": "car",
                "detection_score": score, "attribute_name": "vehicle.moving"}
    frames, results = [], {}
    for world in ("a", "b"):
        for k in (3, 0, 2, 1):  # out of order
            tok = f"{world}{k}"
            frames.append({"scenario": world, "seed": 0, "token": tok, "stamp_ns": int(k * 0.5e9)})
            results[tok] = [entry(tok, 5.0 * k, 0.9), entry(tok, 40.0, 0.05)]  # a car at 10 m/s, a weak box
    tracks = offline_tracks(frames, results, 0.2)
    for world in ("a", "b"):
        ids = {tracks[f"{world}{k}"][0][1] for k in range(4)}
        assert len(ids) == 1 and all(len(tracks[f"{world}{k}"]) == 1 for k in range(4))
        assert tracks[f"{world}3"][0][0]["velocity"][0] == pytest.approx(10.0, abs=0.5)
    assert tracks["a0"][0][1] == tracks["b0"][0][1] == "0"  # a tracker of its own per world
