"""`mmbev eval` and its dataset helpers on a hand-built nuScenes-format dataset and on the real shared keyframe:
ground truth fed back scores recall 1 in every bucket and AP 1; dropping the mandatory boxes zeroes the critical
buckets only; malformed results are refused with a reason; the CLI writes its JSON."""
import argparse
import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from mmbev.commands import criticality as criticality_cli
from mmbev.commands import eval as evaluation_cli
from mmbev.config.schema import load_config
from mmbev.evaluation.dataset import (EgoPoseIndex, EvaluationError, detect_version, fit_velocity, load_nuscenes,
                                      load_velocity_sidecar, sample_objects, split_sample_tokens)
from mmbev.evaluation.nuscenes import evaluate, ground_truth_results
from mmbev.evaluation.documents import load_results
from mmbev.evaluation.matching import match_greedy
from mmbev.core.geometry import points_in_box, yaw_to_quat

SHARED_SAMPLE = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "nuscenes-mini-1"
CFG = load_config(environ={})
META = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}

# ---------------------------------------------------------------------------------------------------------------
# A tiny synthetic nuScenes-format dataset: one scene, three keyframes 0.5 s apart, the ego driving at 10 m/s along
# a 30 deg heading. Each object is given by its ego-frame position at t = 0 and its velocity relative to the ego
# (ego frame), which fixes its bucket at every keyframe:
#   lead car     8 m ahead, moving with the ego        -> geometry-critical (inside the 10 m cone), TTC inf
#   chasing car  16 m behind, closing at 10 m/s        -> safety-critical (TTC 1.6 / 1.1 / 0.6 s), behind the ego
#   pedestrian   (5, 20), standing                     -> optional (miss distance 20 m)
#   barrier      (25, -5), standing                    -> optional
# ---------------------------------------------------------------------------------------------------------------
EGO_SPEED = 10.0
EGO_HEADING = math.radians(30.0)
EGO_START = np.array([100.0, 200.0, 0.0])
SAMPLE_DT = 0.5
N_SAMPLES = 3
T0_US = 1_600_000_000_000_000
LIDAR_IN_EGO = np.array([0.9, 0.0, 1.8])
SYNTH_VERSION = "v1.0-synthetic"
SYNTH_SPLIT = "synth"
OBJECTS = [  # name, category, attribute, ego-frame start xy, relative velocity (ego frame), size wlh, bucket
    ("lead_car", "vehicle.car", "vehicle.moving", (8.0, 0.0), (0.0, 0.0), (1.9, 4.5, 1.7), "geometry"),
    ("chasing_car", "vehicle.car", "vehicle.moving", (-16.0, 0.0), (10.0, 0.0), (1.9, 4.5, 1.7), "safety"),
    ("pedestrian", "human.pedestrian.adult", "pedestrian.standing", (5.0, 20.0), (-EGO_SPEED, 0.0),
     (0.7, 0.7, 1.8), "optional"),
    ("barrier", "movable_object.barrier", None, (25.0, -5.0), (-EGO_SPEED, 0.0), (2.5, 0.5, 1.0), "optional"),
]
ATTRIBUTES = ["vehicle.moving", "vehicle.parked", "pedestrian.moving", "pedestrian.standing"]


def _rot2(a):
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def _tok(*parts):
    return "_".join(str(p) for p in parts)


def build_synthetic_dataset(root: Path) -> dict:
    """Write the minimum devkit tables plus one LIDAR_TOP .pcd.bin per sample; returns handy facts."""
    r = _rot2(EGO_HEADING)
    ego_vel = np.append(r @ np.array([EGO_SPEED, 0.0]), 0.0)
    quat_ego = yaw_to_quat(EGO_HEADING).tolist()
    tables = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
                                    "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation",
                                    "map")}
    for name in sorted({o[1] for o in OBJECTS}):
        tables["category"].append({"token": _tok("cat", name), "name": name, "description": ""})
    for name in ATTRIBUTES:
        tables["attribute"].append({"token": _tok("attr", name), "name": name, "description": ""})
    tables["visibility"].append({"token": "4", "level": "v80-100", "description": ""})
    tables["sensor"].append({"token": "sensor_lidar", "channel": "LIDAR_TOP", "modality": "lidar"})
    tables["calibrated_sensor"].append({"token": "cs_lidar", "sensor_token": "sensor_lidar",
                                        "translation": LIDAR_IN_EGO.tolist(), "rotation": [1.0, 0.0, 0.0, 0.0],
                                        "camera_intrinsic": []})
    tables["log"].append({"token": "log0", "logfile": "synthetic", "vehicle": "ego", "date_captured": "2024-01-01",
                          "location": "nowhere"})
    tables["map"].append({"token": "map0", "log_tokens": ["log0"], "category": "semantic_prior", "filename": ""})
    sample_tokens = [_tok("sample", k) for k in range(N_SAMPLES)]
    tables["scene"].append({"token": "scene0", "log_token": "log0", "nbr_samples": N_SAMPLES,
                            "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1],
                            "name": "synth-scene-0", "description": "hand-built test scene"})
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True)
    ann_buckets = {}
    for name, category, *_ in OBJECTS:
        tables["instance"].append({"token": _tok("inst", name), "category_token": _tok("cat", category),
                                   "nbr_annotations": N_SAMPLES, "first_annotation_token": _tok("ann", name, 0),
                                   "last_annotation_token": _tok("ann", name, N_SAMPLES - 1)})
    for k, token in enumerate(sample_tokens):
        t = k * SAMPLE_DT
        stamp = T0_US + int(round(t * 1e6))
        ego_xyz = EGO_START + ego_vel * t
        sd_token = _tok("sd_lidar", k)
        filename = f"samples/LIDAR_TOP/synthetic__LIDAR_TOP__{stamp}.pcd.bin"
        tables["sample"].append({"token": token, "timestamp": stamp, "scene_token": "scene0",
                                 "prev": sample_tokens[k - 1] if k > 0 else "",
                                 "next": sample_tokens[k + 1] if k + 1 < N_SAMPLES else ""})
        tables["ego_pose"].append({"token": sd_token, "timestamp": stamp, "rotation": quat_ego,
                                   "translation": ego_xyz.tolist()})
        tables["sample_data"].append({"token": sd_token, "sample_token": token, "ego_pose_token": sd_token,
                                      "calibrated_sensor_token": "cs_lidar", "timestamp": stamp,
                                      "fileformat": "pcd", "is_key_frame": True, "height": 0, "width": 0,
                                      "filename": filename, "prev": _tok("sd_lidar", k - 1) if k > 0 else "",
                                      "next": _tok("sd_lidar", k + 1) if k + 1 < N_SAMPLES else ""})
        points_global = []
        for name, category, attribute, start, rel_vel, size, bucket in OBJECTS:
            p_ego = np.array(start) + np.array(rel_vel) * t
            centre = np.append(ego_xyz[:2] + r @ p_ego, size[2] / 2)
            # A few LiDAR returns inside each box so the devkit's zero-point filter keeps it.
            offsets = np.array([[0, 0, 0], [0.1, 0.1, 0.2], [-0.1, 0.05, -0.2], [0.05, -0.1, 0.3]])
            pts = centre + offsets
            assert points_in_box(pts, centre, size, EGO_HEADING).all()
            points_global.append(pts)
            ann_token = _tok("ann", name, k)
            ann_buckets[ann_token] = bucket
            tables["sample_annotation"].append({
                "token": ann_token, "sample_token": token, "instance_token": _tok("inst", name),
                "visibility_token": "4", "attribute_tokens": [_tok("attr", attribute)] if attribute else [],
                "translation": centre.tolist(), "size": list(size), "rotation": quat_ego,
                "prev": _tok("ann", name, k - 1) if k > 0 else "",
                "next": _tok("ann", name, k + 1) if k + 1 < N_SAMPLES else "",
                "num_lidar_pts": len(pts), "num_radar_pts": 0})
        # LiDAR frame = ego frame shifted by LIDAR_IN_EGO (identity rotation); five float32 columns.
        pts_global = np.concatenate(points_global)
        pts_ego = np.concatenate([(pts_global[:, :2] - ego_xyz[:2]) @ r, pts_global[:, 2:3]], axis=1)
        cloud = np.zeros((pts_ego.shape[0], 5), dtype=np.float32)
        cloud[:, :3] = pts_ego - LIDAR_IN_EGO
        cloud.tofile(root / filename)
    version_dir = root / SYNTH_VERSION
    version_dir.mkdir()
    for name, rows in tables.items():
        (version_dir / f"{name}.json").write_text(json.dumps(rows))
    (version_dir / "splits.json").write_text(json.dumps({SYNTH_SPLIT: ["synth-scene-0"], "empty": ["nope"]}))
    return {"sample_tokens": sample_tokens, "ann_buckets": ann_buckets, "ego_velocity": ego_vel}


def gt_as_results(nusc, sample_tokens, keep=None) -> dict:
    """The ground truth written as a detection-results document (boxes with points only, as the devkit scores)."""
    doc = ground_truth_results(nusc, sample_tokens, keep=keep, score=0.5)
    return {"meta": dict(META), "results": doc["results"]}


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic_nuscenes")
    facts = build_synthetic_dataset(root)
    return root, facts, load_nuscenes(root)


def _write(path: Path, doc) -> Path:
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def _run_cli(module, argv):
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    return module.run(parser.parse_args([str(a) for a in argv]))


# --- dataset helpers ----------------------------------------------------------------------------------------------

def test_version_is_detected_and_split_resolves_from_splits_json(synthetic):
    root, facts, nusc = synthetic
    assert detect_version(root) == SYNTH_VERSION
    assert split_sample_tokens(nusc, SYNTH_SPLIT) == facts["sample_tokens"]
    with pytest.raises(EvaluationError, match="none of this dataset's scenes"):
        split_sample_tokens(nusc, "empty")
    with pytest.raises(EvaluationError, match="not in"):
        split_sample_tokens(nusc, "no_such_split")
    with pytest.raises(EvaluationError, match="needs a version ending in 'mini'"):
        split_sample_tokens(nusc, "mini_val")


def test_ego_velocity_and_ego_frame_ground_truth(synthetic):
    root, facts, nusc = synthetic
    index = EgoPoseIndex(nusc)
    objs = sample_objects(nusc, facts["sample_tokens"][1], index)
    np.testing.assert_allclose(objs.ego.velocity_global, facts["ego_velocity"], atol=1e-9)
    np.testing.assert_allclose(objs.ego.velocity_ego, [EGO_SPEED, 0.0, 0.0], atol=1e-9)
    assert objs.ego.poses_used == 3
    by_name = {tok: i for i, tok in enumerate(objs.annotation_tokens)}
    lead = by_name[_tok("ann", "lead_car", 1)]
    np.testing.assert_allclose(objs.centers_ego[lead, :2], [8.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(objs.relative_velocities_ego[lead], [0.0, 0.0], atol=1e-9)
    chase = by_name[_tok("ann", "chasing_car", 1)]
    np.testing.assert_allclose(objs.centers_ego[chase, :2], [-11.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(objs.relative_velocities_ego[chase], [10.0, 0.0], atol=1e-9)
    crit = objs.criticality(CFG.criticality)
    buckets = [facts["ann_buckets"][t] for t in objs.annotation_tokens]
    assert crit.geometry_critical.tolist() == [b == "geometry" for b in buckets]
    assert crit.safety_critical.tolist() == [b == "safety" for b in buckets]


def test_fit_velocity_least_squares_and_unknown_case():
    t = np.array([-0.04, -0.01, 0.0, 0.02, 0.03])
    p = np.stack([9.2 * t + 3.0, -0.1 * t, np.zeros_like(t)], axis=1)
    v, used = fit_velocity(t, p)
    np.testing.assert_allclose(v, [9.2, -0.1, 0.0], atol=1e-9)
    assert used == 5
    v, used = fit_velocity(np.array([0.0]), np.zeros((1, 3)))
    assert used == 1 and not v.any()


def test_greedy_matching_by_score_class_and_distance():
    gt_xy = np.array([[0.0, 0.0], [1.5, 0.0], [10.0, 0.0]])
    gt_cls = ["car", "car", "pedestrian"]
    pred_xy = np.array([[0.8, 0.0], [0.7, 0.0], [10.0, 0.5], [12.5, 0.0]])
    pred_cls = ["car", "car", "car", "pedestrian"]
    # The top-scored prediction takes its nearest GT (gt1, 0.7 m, over gt0, 0.8 m), the next one the GT left
    # (gt0); a prediction of the wrong class (at the pedestrian) or too far away (2.5 m) matches nothing.
    matched = match_greedy(gt_xy, gt_cls, pred_xy, pred_cls, np.array([0.9, 0.8, 0.7, 0.6]), 2.0)
    assert matched.tolist() == [True, True, False]
    # Each GT is matched once: two predictions on one GT leave the other GT unmatched when it is too far.
    matched = match_greedy(gt_xy[:1], gt_cls[:1], pred_xy[:2], pred_cls[:2], np.array([0.9, 0.8]), 2.0)
    assert matched.tolist() == [True]


# --- full evaluation on the synthetic dataset ---------------------------------------------------------------------

def test_ground_truth_as_results_scores_recall_one_and_ap_one(synthetic, tmp_path):
    root, facts, nusc = synthetic
    results = _write(tmp_path / "gt.json", gt_as_results(nusc, facts["sample_tokens"]))
    report = evaluate(root, results, CFG, eval_set=SYNTH_SPLIT)
    buckets = report["criticality_recall"]["buckets"]
    for bucket in ("all", "geometry_critical", "safety_critical", "mandatory", "optional"):
        assert buckets[bucket]["recall"] == 1.0, bucket
    assert buckets["all"]["objects"] == len(OBJECTS) * N_SAMPLES
    assert buckets["geometry_critical"]["objects"] == N_SAMPLES
    assert buckets["safety_critical"]["objects"] == N_SAMPLES
    assert buckets["optional"]["objects"] == 2 * N_SAMPLES
    aps = report["nuscenes"]["per_class_ap"]
    for name in ("car", "pedestrian", "barrier"):
        assert aps[name] == pytest.approx(1.0), name
    assert aps["truck"] == 0.0
    assert report["nuscenes"]["mAP"] == pytest.approx(0.3)
    assert report["nuscenes"]["tp_errors"]["mATE"] < 0.75  # perfect on 3 classes, 1.0 on the 7 absent ones


def test_removing_mandatory_boxes_zeroes_critical_recall_only(synthetic, tmp_path):
    root, facts, nusc = synthetic
    mandatory = {t for t, b in facts["ann_buckets"].items() if b in ("geometry", "safety")}
    full = evaluate(root, _write(tmp_path / "gt.json", gt_as_results(nusc, facts["sample_tokens"])), CFG,
                    eval_set=SYNTH_SPLIT)
    doc = gt_as_results(nusc, facts["sample_tokens"],
                        keep=lambda ann: ann["token"] not in mandatory)
    report = evaluate(root, _write(tmp_path / "optional_only.json", doc), CFG, eval_set=SYNTH_SPLIT)
    buckets = report["criticality_recall"]["buckets"]
    assert buckets["geometry_critical"]["recall"] == 0.0
    assert buckets["safety_critical"]["recall"] == 0.0
    assert buckets["mandatory"]["recall"] == 0.0
    assert buckets["optional"] == full["criticality_recall"]["buckets"]["optional"]
    assert buckets["all"]["recall"] == pytest.approx(2 / 4)
    assert report["nuscenes"]["per_class_ap"]["car"] == 0.0
    assert report["nuscenes"]["per_class_ap"]["pedestrian"] == pytest.approx(1.0)


def test_no_predictions_at_all_scores_zero(synthetic, tmp_path):
    root, facts, _ = synthetic
    doc = {"meta": dict(META), "results": {t: [] for t in facts["sample_tokens"]}}
    report = evaluate(root, _write(tmp_path / "empty.json", doc), CFG, eval_set=SYNTH_SPLIT)
    assert report["nuscenes"]["mAP"] == 0.0 and report["nuscenes"]["NDS"] == 0.0
    assert report["criticality_recall"]["buckets"]["all"]["recall"] == 0.0


def _malformed_cases(doc, token):
    def edit(fn):
        d = copy.deepcopy(doc)
        fn(d)
        return d
    box = lambda d: d["results"][token][0]  # noqa: E731
    return [
        ("not json {", "not valid JSON"),
        ([1, 2], "JSON object"),
        (edit(lambda d: d.pop("meta")), "lacks 'meta'"),
        (edit(lambda d: d["meta"].pop("use_lidar")), "use_lidar"),
        (edit(lambda d: d.__setitem__("results", [])), "must map sample tokens"),
        (edit(lambda d: box(d).pop("size")), "lacks 'size'"),
        (edit(lambda d: box(d).__setitem__("translation", [1.0, 2.0])), ".translation: not a list of 3"),
        (edit(lambda d: box(d).__setitem__("translation", ["a", 0, 0])), ".translation[0]: input should be a valid number"),
        (edit(lambda d: box(d).__setitem__("detection_name", "spaceship")), "unknown detection_name 'spaceship'"),
        (edit(lambda d: box(d).__setitem__("detection_score", "high")), "detection_score"),
        (edit(lambda d: box(d).__setitem__("attribute_name", "flying")), "unknown attribute_name"),
        (edit(lambda d: d["results"].__setitem__("not_a_sample", [])), "not in the dataset"),
        (edit(lambda d: d["results"].pop(token)), "results lack 1"),
        (json.dumps(doc).replace('"detection_score": 0.5', '"detection_score": NaN', 1), "NaN"),
    ]


def test_malformed_results_are_refused_with_what_is_wrong(synthetic, tmp_path, capsys):
    root, facts, nusc = synthetic
    doc = gt_as_results(nusc, facts["sample_tokens"])
    token = facts["sample_tokens"][0]
    tokens = set(facts["sample_tokens"])
    for i, (bad, expected) in enumerate(_malformed_cases(doc, token)):
        path = _write(tmp_path / f"bad{i}.json", bad)
        with pytest.raises(EvaluationError) as err:
            load_results(path, tokens, facts["sample_tokens"])
        assert expected in str(err.value), (expected, str(err.value))
    # Through the CLI: exit code 2, the reason on stderr, no traceback.
    bad_name = next(i for i, (_, why) in enumerate(_malformed_cases(doc, token)) if "spaceship" in why)
    rc = _run_cli(evaluation_cli, ["--dataset", root, "--results", tmp_path / f"bad{bad_name}.json",
                                   "--eval-set", SYNTH_SPLIT])
    captured = capsys.readouterr()
    assert rc == 2
    assert "unknown detection_name 'spaceship'" in captured.err and "Traceback" not in captured.err
    rc = _run_cli(evaluation_cli, ["--dataset", tmp_path / "nowhere", "--results", tmp_path / "bad8.json"])
    assert rc == 2 and "does not exist" in capsys.readouterr().err


def test_eval_cli_prints_and_writes_json(synthetic, tmp_path, capsys):
    root, facts, nusc = synthetic
    results = _write(tmp_path / "gt.json", gt_as_results(nusc, facts["sample_tokens"]))
    out = tmp_path / "metrics" / "metrics.json"
    rc = _run_cli(evaluation_cli, ["--dataset", root, "--results", results, "--eval-set", SYNTH_SPLIT, "--out", out])
    assert rc == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "mAP: 0.3000" in printed and "geometry_critical" in printed
    phases = [ln for ln in captured.err.splitlines() if ln.startswith("mmbev eval [")]
    assert [ln.split("]")[0] for ln in phases] == [f"mmbev eval [{k}/4" for k in range(1, 5)]  # progress by phase
    report = json.loads(out.read_text())  # strict JSON: NaN was written as null
    assert report["eval_set"] == SYNTH_SPLIT and report["samples"] == N_SAMPLES
    assert report["criticality_recall"]["buckets"]["safety_critical"]["recall"] == 1.0
    assert report["nuscenes"]["per_class_tp_errors"]["traffic_cone"]["attr_err"] is None


def test_criticality_cli_reports_fractions_and_writes_png(synthetic, tmp_path, capsys):
    root, _, _ = synthetic
    png, js = tmp_path / "crit.png", tmp_path / "crit.json"
    assert _run_cli(criticality_cli, ["--dataset", root, "--out", png, "--json", js]) == 0
    assert "mandatory: 6 (50.0%)" in capsys.readouterr().out
    summary = json.loads(js.read_text())
    assert summary["per_class"]["car"]["fraction"] == 1.0
    assert summary["per_class"]["pedestrian"]["fraction"] == 0.0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- the real nuScenes keyframe -------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def real_sample():
    if not SHARED_SAMPLE.is_dir():
        pytest.skip(f"shared nuScenes sample not found at {SHARED_SAMPLE}")
    return SHARED_SAMPLE.resolve(), load_nuscenes(SHARED_SAMPLE.resolve())


@pytest.mark.realdata
def test_real_sample_ego_velocity_from_camera_poses(real_sample):
    root, nusc = real_sample
    objs = sample_objects(nusc, nusc.sample[0]["token"], EgoPoseIndex(nusc), load_velocity_sidecar(root))
    assert objs.ego.poses_used == 7
    assert objs.ego.velocity_ego[0] == pytest.approx(9.2, abs=0.1)
    assert abs(objs.ego.velocity_ego[1]) < 0.5
    assert len(objs.class_names) == 68  # 69 annotations less the trolley outside the ten classes
    # The two annotations whose sidecar velocity is null count as static: relative velocity = -ego velocity.
    unknown = np.isnan(objs.velocities_ego).any(axis=1)
    assert unknown.sum() == 2
    np.testing.assert_allclose(objs.relative_velocities_ego[unknown], -np.tile(objs.ego.velocity_ego[:2], (2, 1)))
    assert not np.isnan(objs.relative_velocities_ego).any()


@pytest.mark.realdata
def test_real_sample_criticality_cli(real_sample, tmp_path, capsys):
    root, _ = real_sample
    js = tmp_path / "crit.json"
    assert _run_cli(criticality_cli, ["--dataset", root, "--json", js]) == 0
    summary = json.loads(js.read_text())
    assert summary["overall"]["objects"] == 68
    assert summary["samples_without_ego_velocity"] == 0
    assert sum(e["objects"] for e in summary["per_class"].values()) == 68


@pytest.mark.realdata
def test_real_sample_ground_truth_as_results(real_sample, tmp_path):
    root, nusc = real_sample
    results = _write(tmp_path / "gt.json", gt_as_results(nusc, [s["token"] for s in nusc.sample]))
    report = evaluate(root, results, CFG, eval_set="mini_train")
    aps = report["nuscenes"]["per_class_ap"]
    for name in ("car", "truck", "pedestrian", "traffic_cone", "barrier"):
        assert aps[name] == pytest.approx(1.0), name
    assert report["nuscenes"]["mAP"] == pytest.approx(0.5)
    assert report["criticality_recall"]["buckets"]["all"]["recall"] == 1.0
    with pytest.raises(EvaluationError, match="none of this dataset's scenes"):
        evaluate(root, results, CFG, eval_set="mini_val")


def _moving_box(x, vx):
    from mmbev.core.sensors import Box3D
    return Box3D("car", np.array([x, 0.0, 1.0]), np.array([1.9, 4.5, 1.6]), 0.0, np.array([vx, 0.0]), score=0.9)


def test_skipped_keyframes_are_scored_from_the_latest_earlier_frame_moved_by_velocity():
    from mmbev.evaluation.publications import keyframe_detections
    s = 1_000_000_000
    processed = [(1 * s, "kf1", [_moving_box(10.0, 5.0)]),  # keyframe processed itself
                 (int(1.9 * s), "", [_moving_box(20.0, 5.0)])]  # a non-keyframe frame
    keyframes = [("kf1", 1 * s), ("kf2", 2 * s), ("kf3", 3 * s), ("kf0", int(0.5 * s))]
    boxes, cov = keyframe_detections(keyframes, processed, max_age_s=0.5)
    assert boxes["kf1"][0].center[0] == 10.0  # its own frame, untouched
    # kf2: carried from the 1.9 s frame, 0.1 s at 5 m/s
    assert boxes["kf2"][0].center[0] == pytest.approx(20.5)
    assert processed[1][2][0].center[0] == 20.0  # the input is not modified
    assert boxes["kf3"] == []  # 1.1 s after the last frame: older than max_age_s
    assert boxes["kf0"] == []  # only later frames exist: the system could not have known them yet
    assert cov.as_dict() == {"own": 1, "carried": 1, "none": 2}
    _, cov0 = keyframe_detections(keyframes, processed, max_age_s=0.0)
    assert cov0.as_dict() == {"own": 1, "carried": 0, "none": 3}
    with pytest.raises(ValueError, match="max_age_s"):
        keyframe_detections(keyframes, processed, max_age_s=float("nan"))


def test_the_recall_timeline_scores_each_keyframe_and_counts_from_the_first_output(synthetic, tmp_path):
    """evaluation.nuscenes.recall_timeline (the demo's recall.png, the bench's from-first-output columns): per
    keyframe in time order, pooled strictly and from the first keyframe whose results hold anything."""
    from mmbev.evaluation.nuscenes import recall_timeline
    root, facts, nusc = synthetic
    doc = gt_as_results(nusc, facts["sample_tokens"])
    order = sorted(facts["sample_tokens"], key=lambda t: nusc.get("sample", t)["timestamp"])
    doc["results"][order[0]] = []  # nothing published yet at the first keyframe
    tl = recall_timeline(root, _write(tmp_path / "late.json", doc), CFG, eval_set=SYNTH_SPLIT)
    assert [r["token"] for r in tl["keyframes"]] == order and not tl["keyframes"][0]["output"]
    assert tl["keyframes_before_first_output"] == 1
    per = len(OBJECTS)
    assert tl["strict"]["all"] == {"matched": per * (N_SAMPLES - 1), "objects": per * N_SAMPLES,
                                   "recall": (N_SAMPLES - 1) / N_SAMPLES}
    assert tl["from_first_output"]["all"]["recall"] == 1.0
    assert tl["from_first_output"]["geometry_critical"]["objects"] == N_SAMPLES - 1
    assert [r["all"] for r in tl["keyframes"]][1:] == [[per, per]] * (N_SAMPLES - 1)
