"""nuScenes-format writer and reader on a small hand-built stream, checked against the official nuscenes-devkit."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from mmbev.core import tokens
from mmbev.core.geometry import invert_transform, transform_points, yaw_to_quat
from mmbev.nuscenes_io.reader import DatasetError, NuScenesReader
from mmbev.nuscenes_io.writer import DEFAULT_VERSION, EVAL_SPLIT, write_nuscenes
from mmbev.core.sensors import Box3D, CameraFrame, EgoPose, EgoState, GroundTruth, LidarSweep, Rig, load_rig

SCENE = "fake-3"
T0_NS = 1_700_000_000_000_000_000
EGO_SPEED = 5.0
EGO_YAW = 0.3
CAR_VELOCITY = np.array([3.0, -1.0])
CAMERAS = ("CAM_FRONT", "CAM_BACK")
N_KEYFRAMES = 4
IMAGE_W, IMAGE_H = 160, 90


def small_rig() -> Rig:
    """LIDAR_TOP and two cameras of the nuScenes rig, cameras shrunk to 160x90 (intrinsics scaled with them)."""
    full = load_rig()
    sensors = {"LIDAR_TOP": full["LIDAR_TOP"]}
    for cam in CAMERAS:
        c = full[cam]
        k = c.intrinsic.copy()
        k[:2] *= IMAGE_W / c.width
        sensors[cam] = dataclasses.replace(c, intrinsic=k, width=IMAGE_W, height=IMAGE_H)
    return Rig(sensors=sensors, vehicle=full.vehicle)


def ego_pose(t_s: float) -> EgoPose:
    heading = np.array([np.cos(EGO_YAW), np.sin(EGO_YAW), 0.0])
    return EgoPose(stamp_ns=T0_NS + int(round(t_s * 1e9)), translation=np.array([100.0, 200.0, 0.0]) + EGO_SPEED * t_s * heading,
                   rotation=yaw_to_quat(EGO_YAW))


def objects_at(t_s: float) -> list[Box3D]:
    """A moving car ahead, a standing pedestrian and a barrier, in the global frame."""
    start = ego_pose(0.0).translation
    car_center = start + np.array([15.0, 2.0, 0.9]) + np.append(CAR_VELOCITY * t_s, 0.0)
    return [
        Box3D("car", car_center, np.array([1.9, 4.5, 1.7]), float(np.arctan2(CAR_VELOCITY[1], CAR_VELOCITY[0])),
              CAR_VELOCITY.copy(), instance_id="car-1", num_lidar_pts=-1, visibility=0.95),
        Box3D("pedestrian", start + np.array([8.0, -4.0, 0.9]), np.array([0.7, 0.7, 1.8]), 0.5, np.zeros(2),
              instance_id="ped-1", num_lidar_pts=15, visibility=0.5),
        Box3D("barrier", start + np.array([6.0, 5.0, 0.5]), np.array([2.5, 0.5, 1.0]), 0.0, np.zeros(2),
              instance_id="barrier-1", num_lidar_pts=12, visibility=0.3),
    ]


def points_in_global_box(box: Box3D, n: int, rng) -> np.ndarray:
    local = (rng.uniform(-0.45, 0.45, size=(n, 3)) * box.size_wlh[[1, 0, 2]])
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return local @ rot.T + box.center


def fake_stream(rig: Rig, n_keyframes: int = N_KEYFRAMES, seed: int = 0) -> list:
    """20 Hz LiDAR, two 12 Hz cameras, 50 Hz ego, keyframes every 0.5 s (every 10th sweep), GT after each."""
    rng = np.random.default_rng(seed)
    duration = 0.5 * (n_keyframes - 1) + 0.1
    events = []  # (t_s, kind, channel)
    events += [(i / 50.0, "ego", "") for i in range(int(duration * 50) + 1)]
    events += [(i / 20.0, "lidar", "LIDAR_TOP") for i in range(int(duration * 20) + 1)]
    for j, cam in enumerate(CAMERAS):
        events += [(0.013 + 0.02 * j + i / 12.0, "camera", cam) for i in range(int(duration * 12))]
    events.sort()
    key_stamps = [0.5 * k for k in range(n_keyframes)]
    camera_key = {}
    for cam in CAMERAS:
        stamps = [t for t, kind, ch in events if ch == cam]
        for k, tk in enumerate(key_stamps):
            camera_key[(cam, min(stamps, key=lambda t: abs(t - tk)))] = k
    lidar_to_global = {}
    messages = []
    for t, kind, channel in events:
        pose = ego_pose(t)
        if kind == "ego":
            messages.append(EgoState(pose.stamp_ns, pose, np.append(EGO_SPEED * np.array([np.cos(EGO_YAW), np.sin(EGO_YAW)]), 0.0),
                                     EGO_SPEED, 0.0, 0.0))
        elif kind == "lidar":
            boxes = objects_at(t)
            ground = np.column_stack([rng.uniform(-30, 30, 200), rng.uniform(-30, 30, 200), np.zeros(200)])
            world = np.vstack([points_in_global_box(boxes[0], 40, rng), points_in_global_box(boxes[1], 15, rng),
                               points_in_global_box(boxes[2], 12, rng), ground + pose.translation])
            to_sensor = invert_transform(pose.ego_to_global @ rig["LIDAR_TOP"].sensor_to_ego)
            xyz = transform_points(to_sensor, world)
            points = np.column_stack([xyz, rng.uniform(0, 255, len(xyz)), rng.integers(0, 32, len(xyz))]).astype(np.float32)
            k = next((i for i, tk in enumerate(key_stamps) if abs(t - tk) < 1e-9), None)
            messages.append(LidarSweep("LIDAR_TOP", pose.stamp_ns, points, pose, is_key_frame=k is not None, sample_index=k))
            lidar_to_global[pose.stamp_ns] = xyz
            if k is not None:
                messages.append(GroundTruth(pose.stamp_ns, boxes, sample_index=k, sample_token=tokens.sample_token(SCENE, k)))
        else:
            k = camera_key.get((channel, t))
            image = rng.integers(0, 255, size=(IMAGE_H, IMAGE_W, 3), dtype=np.uint8)
            messages.append(CameraFrame(channel, pose.stamp_ns, image, pose, is_key_frame=k is not None, sample_index=k))
    return messages


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    rig = small_rig()
    messages = fake_stream(rig)
    out = tmp_path_factory.mktemp("nusc")
    summary = write_nuscenes(messages, rig, out, scene=SCENE, description="fake stream")
    return out, summary, messages, rig


@pytest.fixture(scope="module")
def nusc(export):
    from nuscenes.nuscenes import NuScenes
    out, summary, _, _ = export
    return NuScenes(version=summary.version, dataroot=str(out), verbose=False)


def test_devkit_loads_samples_and_chains(export, nusc):
    out, summary, messages, _ = export
    assert summary.samples == N_KEYFRAMES == len(nusc.sample)
    sensor_msgs = [m for m in messages if isinstance(m, (LidarSweep, CameraFrame))]
    assert summary.sample_data == len(sensor_msgs) == len(nusc.sample_data)
    scene = nusc.scene[0]
    assert scene["name"] == SCENE and scene["nbr_samples"] == N_KEYFRAMES
    # Sample chain in order, tokens as a live run computes them.
    token, chain = scene["first_sample_token"], []
    while token:
        chain.append(token)
        token = nusc.get("sample", token)["next"]
    assert chain == [tokens.sample_token(SCENE, k) for k in range(N_KEYFRAMES)]
    for s in nusc.sample:
        assert set(s["data"]) == {"LIDAR_TOP", *CAMERAS}
        assert len(s["anns"]) == 3
        assert s["timestamp"] == nusc.get("sample_data", s["data"]["LIDAR_TOP"])["timestamp"]
    # Per-channel sample_data chains cover every message and are time-ordered; ego pose per sample_data.
    lidar = [m for m in sensor_msgs if m.channel == "LIDAR_TOP"]
    sd = nusc.get("sample_data", nusc.sample[0]["data"]["LIDAR_TOP"])
    walked = []
    while sd:
        walked.append(sd["timestamp"])
        assert nusc.get("ego_pose", sd["ego_pose_token"])["timestamp"] == sd["timestamp"]
        assert sd["filename"].startswith("samples/" if sd["is_key_frame"] else "sweeps/")
        assert (out / sd["filename"]).is_file()
        sd = nusc.get("sample_data", sd["next"]) if sd["next"] else None
    assert walked == [m.stamp_ns // 1000 for m in lidar]
    # A sweep belongs to the sample of the next keyframe (the devkit interpolates its boxes back from it).
    sweep = next(r for r in nusc.sample_data if r["channel"] == "LIDAR_TOP" and not r["is_key_frame"]
                 and r["timestamp"] < nusc.sample[1]["timestamp"])
    assert sweep["sample_token"] == nusc.sample[1]["token"]
    # Instances: one per object, annotation at every keyframe, chained.
    assert len(nusc.instance) == 3
    for inst in nusc.instance:
        assert inst["nbr_annotations"] == N_KEYFRAMES
        ann = nusc.get("sample_annotation", inst["first_annotation_token"])
        count = 1
        while ann["next"]:
            nxt = nusc.get("sample_annotation", ann["next"])
            assert nxt["prev"] == ann["token"]
            ann, count = nxt, count + 1
        assert count == N_KEYFRAMES and ann["token"] == inst["last_annotation_token"]


def test_annotation_fields(nusc):
    by_name = {}
    for ann in nusc.sample_annotation:
        by_name.setdefault(ann["category_name"], []).append(ann)
    assert set(by_name) == {"vehicle.car", "human.pedestrian.adult", "movable_object.barrier"}
    attribute = {a["token"]: a["name"] for a in nusc.attribute}
    car, ped, barrier = by_name["vehicle.car"][0], by_name["human.pedestrian.adult"][0], by_name["movable_object.barrier"][0]
    assert [attribute[t] for t in car["attribute_tokens"]] == ["vehicle.moving"]
    assert [attribute[t] for t in ped["attribute_tokens"]] == ["pedestrian.standing"]
    assert barrier["attribute_tokens"] == []
    assert (car["visibility_token"], ped["visibility_token"], barrier["visibility_token"]) == ("4", "2", "1")
    assert car["num_lidar_pts"] == 40  # counted by the writer from the keyframe sweep (the box said -1)
    assert ped["num_lidar_pts"] == 15
    assert car["size"] == pytest.approx([1.9, 4.5, 1.7])


def test_devkit_box_velocity_of_moving_car(nusc):
    for ann in nusc.sample_annotation:
        v = nusc.box_velocity(ann["token"])
        expected = CAR_VELOCITY if ann["category_name"] == "vehicle.car" else np.zeros(2)
        np.testing.assert_allclose(v[:2], expected, atol=1e-6)


def test_devkit_projects_boxes_into_camera(export, nusc):
    from nuscenes.utils.geometry_utils import BoxVisibility
    _, boxes, k = nusc.get_sample_data(nusc.sample[0]["data"]["CAM_FRONT"], box_vis_level=BoxVisibility.ANY)
    assert {nusc.get("sample_annotation", b.token)["category_name"] for b in boxes} >= {"vehicle.car"}
    assert k.shape == (3, 3) and k[0, 2] == pytest.approx(IMAGE_W / 2, rel=0.1)


def test_devkit_renders_camera_and_lidar(nusc, tmp_path):
    import matplotlib
    matplotlib.use("Agg")
    s = nusc.sample[1]
    for channel in ("CAM_FRONT", "LIDAR_TOP"):
        png = tmp_path / f"{channel}.png"
        nusc.render_sample_data(s["data"][channel], underlay_map=False, out_path=str(png), verbose=False)
        assert png.stat().st_size > 1000


def test_detection_eval_on_ground_truth_gives_ap_one(export, nusc, tmp_path):
    from nuscenes.eval.detection.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval
    results = {}
    for s in nusc.sample:
        results[s["token"]] = []
        for token in s["anns"]:
            ann = nusc.get("sample_annotation", token)
            name = {"vehicle.car": "car", "human.pedestrian.adult": "pedestrian",
                    "movable_object.barrier": "barrier"}[ann["category_name"]]
            attrs = [nusc.get("attribute", t)["name"] for t in ann["attribute_tokens"]]
            results[s["token"]].append({
                "sample_token": s["token"], "translation": ann["translation"], "size": ann["size"],
                "rotation": ann["rotation"], "velocity": list(nusc.box_velocity(token)[:2]),
                "detection_name": name, "detection_score": 0.9, "attribute_name": attrs[0] if attrs else ""})
    path = tmp_path / "results.json"
    path.write_text(json.dumps({"meta": {"use_camera": False, "use_lidar": True, "use_radar": False,
                                         "use_map": False, "use_external": False}, "results": results}))
    evaluator = DetectionEval(nusc, config_factory("detection_cvpr_2019"), str(path), eval_set=EVAL_SPLIT,
                              output_dir=str(tmp_path / "eval"), verbose=False)
    metrics, _ = evaluator.evaluate()
    ap = metrics.mean_dist_aps
    for name in ("car", "pedestrian", "barrier"):
        assert ap[name] == pytest.approx(1.0)
    assert ap["truck"] == 0.0


def test_reader_round_trips_export(export):
    out, summary, messages, rig = export
    reader = NuScenesReader(out)
    assert reader.version == DEFAULT_VERSION and reader.scenes == [SCENE]
    assert reader.sample_tokens() == [tokens.sample_token(SCENE, k) for k in range(N_KEYFRAMES)]
    streamed = list(reader.stream())
    sensor_in = [m for m in messages if isinstance(m, (LidarSweep, CameraFrame))]
    sensor_out = [m for m in streamed if isinstance(m, (LidarSweep, CameraFrame))]
    # nuScenes stores microseconds: stamps come back truncated to them.
    assert [(m.channel, m.stamp_ns) for m in sensor_out] == [(m.channel, m.stamp_ns // 1000 * 1000) for m in sensor_in]
    stamps = [m.stamp_ns for m in streamed]
    assert stamps == sorted(stamps)
    for a, b in zip(sensor_in, sensor_out):
        assert (a.is_key_frame, a.sample_index) == (b.is_key_frame, b.sample_index)
        np.testing.assert_allclose(b.ego_pose.translation, a.ego_pose.translation, atol=1e-9)
        if isinstance(a, LidarSweep):
            np.testing.assert_array_equal(b.points, a.points)
        else:
            assert b.image.shape == a.image.shape and b.jpeg[:2] == b"\xff\xd8"
    # Calibration round-trips.
    for channel, calib in rig.sensors.items():
        got = reader.rig[channel]
        np.testing.assert_allclose(got.rotation, calib.rotation)
        np.testing.assert_allclose(got.translation, calib.translation)
        assert (got.width, got.height) == (calib.width, calib.height)
        if calib.intrinsic is not None:
            np.testing.assert_allclose(got.intrinsic, calib.intrinsic)
    # Ground truth right after each keyframe sweep, same boxes, true velocities from the sidecar.
    truths = [m for m in streamed if isinstance(m, GroundTruth)]
    assert [t.sample_index for t in truths] == list(range(N_KEYFRAMES))
    for t in truths:
        i = next(i for i, m in enumerate(streamed) if m is t)
        assert isinstance(streamed[i - 1], LidarSweep) and streamed[i - 1].is_key_frame
        assert t.sample_token == tokens.sample_token(SCENE, t.sample_index)
        original = {b.instance_id: b for b in next(m for m in messages if isinstance(m, GroundTruth)
                                                    and m.sample_index == t.sample_index).boxes}
        assert len(t.boxes) == 3
        for box in t.boxes:
            src = original[{"car": "car-1", "pedestrian": "ped-1", "barrier": "barrier-1"}[box.class_name]]
            np.testing.assert_allclose(box.center, src.center, atol=1e-9)
            np.testing.assert_allclose(box.size_wlh, src.size_wlh)
            assert box.yaw == pytest.approx(src.yaw, abs=1e-9)
            np.testing.assert_allclose(box.velocity, src.velocity)
    # Ego states at every distinct ego pose, velocity from the pose track.
    ego = [m for m in streamed if isinstance(m, EgoState)]
    assert len(ego) == len({m.stamp_ns for m in sensor_in})
    mid = ego[len(ego) // 2]
    assert mid.speed == pytest.approx(EGO_SPEED, rel=1e-6) and mid.yaw_rate == pytest.approx(0.0, abs=1e-9)
    st = reader.sample_tokens()[1]
    np.testing.assert_allclose(reader.ego_velocity(st)[:2], EGO_SPEED * np.array([np.cos(EGO_YAW), np.sin(EGO_YAW)]),
                               atol=1e-6)
    assert reader.ego_pose_at(st).stamp_ns == T0_NS + 500_000_000


def test_reader_velocity_without_sidecar_matches_devkit(export, nusc, tmp_path):
    import shutil
    out, summary, _, _ = export
    copy = tmp_path / "copy"
    shutil.copytree(out / summary.version, copy / summary.version)
    reader = NuScenesReader(copy)
    for st in reader.sample_tokens():
        anns = {nusc.get("sample_annotation", a)["instance_token"]: a for a in nusc.get("sample", st)["anns"]}
        for box in reader.ground_truth(st).boxes:
            np.testing.assert_allclose(box.velocity, nusc.box_velocity(anns[box.instance_id])[:2])


def test_reader_missing_file_strict_and_lenient(export, tmp_path):
    import shutil
    out, summary, _, _ = export
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    victim = next((copy / "sweeps" / "LIDAR_TOP").iterdir())
    victim.unlink()
    with pytest.raises(DatasetError, match=victim.name):
        list(NuScenesReader(copy).stream(cameras=False))
    lenient = NuScenesReader(copy, strict=False)
    with pytest.warns(UserWarning, match="missing"):
        got = [m for m in lenient.stream(cameras=False) if isinstance(m, LidarSweep)]
    assert lenient.skipped_missing_files == 1
    assert len(got) == len(list((out / "sweeps" / "LIDAR_TOP").iterdir())) + N_KEYFRAMES - 1


def test_writer_refuses_bad_input(tmp_path):
    rig = small_rig()
    messages = fake_stream(rig, n_keyframes=1)
    write_nuscenes(messages, rig, tmp_path / "a", scene=SCENE)
    with pytest.raises(FileExistsError):
        write_nuscenes(messages, rig, tmp_path / "a", scene=SCENE)
    write_nuscenes(messages, rig, tmp_path / "a", scene=SCENE, overwrite=True)
    with pytest.raises(ValueError, match="sample_token"):
        write_nuscenes(messages, rig, tmp_path / "b", scene="other-scene")
    no_cam = Rig(sensors={"LIDAR_TOP": rig["LIDAR_TOP"]})
    with pytest.raises(ValueError, match="CAM_"):
        write_nuscenes(messages, no_cam, tmp_path / "c", scene=SCENE)
    bad = [dataclasses.replace(m, points=m.points[:, :4]) if isinstance(m, LidarSweep) else m for m in messages]
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        write_nuscenes(bad, rig, tmp_path / "d", scene=SCENE)
    no_id = [dataclasses.replace(m, boxes=[dataclasses.replace(b, instance_id="") for b in m.boxes])
             if isinstance(m, GroundTruth) else m for m in messages]
    with pytest.raises(ValueError, match="instance_id"):
        write_nuscenes(no_id, rig, tmp_path / "e", scene=SCENE)


def test_reader_detects_version_and_refuses_unknown(tmp_path):
    with pytest.raises(DatasetError, match="no nuScenes version"):
        NuScenesReader(tmp_path)
    with pytest.raises(DatasetError, match="does not exist"):
        NuScenesReader(tmp_path / "absent")


class _FakeWorld:
    """Stands in for mmbev.sim.World in the cache test: same API, the hand-built stream, counts renders."""
    renders = 0
    fail = False

    def __init__(self, scenario: str, seed: int, sim=None):
        self.scene = SCENE
        self.rig = small_rig()
        self.duration_s = 1.0
        self.start_ns = 0

    def rendered_rig(self):
        return self.rig

    def stream(self, duration_s: float, depth: bool = False):
        type(self).renders += 1
        messages = fake_stream(self.rig, n_keyframes=1 + int(duration_s / 0.5))
        if type(self).fail:
            yield messages[0]
            raise RuntimeError("world crashed mid-render")
        yield from messages


def test_cached_export_renders_once_and_atomically(tmp_path, monkeypatch):
    import mmbev.sim
    from mmbev.nuscenes_io import cache
    scenarios = tmp_path / "scenarios"
    scenarios.mkdir()
    (scenarios / "fake.yaml").write_text("name: fake\n")
    monkeypatch.setattr(cache, "SCENARIO_DIR", scenarios)
    monkeypatch.setattr(mmbev.sim, "World", _FakeWorld, raising=False)
    monkeypatch.setattr(_FakeWorld, "renders", 0)
    cache_dir = tmp_path / "cache"

    first = cache.cached_export("fake", 3, 1.0, cache_dir)
    assert first.name == f"fake-3-1-{cache.code_version('fake')}"
    assert NuScenesReader(first).scenes == [SCENE]
    assert cache.cached_export("fake", 3, 1.0, cache_dir) == first
    assert _FakeWorld.renders == 1
    # A changed scenario file is a different world: rendered afresh under a new key.
    (scenarios / "fake.yaml").write_text("name: fake\nactors: 2\n")
    second = cache.cached_export("fake", 3, 1.0, cache_dir)
    assert second != first and _FakeWorld.renders == 2
    # A render that fails leaves nothing behind, neither the final folder nor the temporary one.
    monkeypatch.setattr(_FakeWorld, "fail", True)
    with pytest.raises(RuntimeError, match="crashed"):
        cache.cached_export("fake", 4, 1.0, cache_dir)
    assert sorted(p.name for p in cache_dir.iterdir()) == sorted([first.name, second.name])
    with pytest.raises(ValueError, match="unknown scenario"):
        cache.code_version("absent")


def test_stream_without_decoding_keeps_the_jpeg(export):
    import cv2
    out, _, _, _ = export
    frames = [m for m in NuScenesReader(out).stream(decode_images=False) if isinstance(m, CameraFrame)]
    assert frames and all(m.image is None for m in frames)
    assert cv2.imdecode(np.frombuffer(frames[0].jpeg, np.uint8), cv2.IMREAD_COLOR).shape == (IMAGE_H, IMAGE_W, 3)


def _world_or_skip():
    try:
        from mmbev.sim import World
    except ImportError:
        pytest.skip("mmbev.sim.World not available")
    return World


@pytest.mark.slow
def test_world_export_loads_in_devkit(tmp_path):
    _world_or_skip()
    from nuscenes.nuscenes import NuScenes
    from mmbev.nuscenes_io.export import export_world
    summary = export_world("urban", 7, 2.0, tmp_path)
    nusc = NuScenes(version=summary.version, dataroot=str(tmp_path), verbose=False)
    assert len(nusc.sample) == summary.samples >= 4
    assert summary.scene == tokens.scene_name("urban", 7)
    reader = NuScenesReader(tmp_path)
    assert reader.sample_tokens() == [tokens.sample_token(summary.scene, k) for k in range(summary.samples)]
    for s in nusc.sample:
        assert "LIDAR_TOP" in s["data"] and any(c.startswith("CAM_") for c in s["data"])
    assert summary.annotations > 0 and any(a["num_lidar_pts"] > 0 for a in nusc.sample_annotation)
    assert len([m for m in reader.stream(decode_images=False) if isinstance(m, GroundTruth)]) == summary.samples
