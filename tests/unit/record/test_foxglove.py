"""Project messages -> Foxglove messages (mmbev.record.foxglove), read back through the protobuf schemas the
messages declare: images, point clouds, frames, boxes by criticality bucket, the plan's ROIs and braking cone."""
import cv2
import numpy as np
import pytest

from mmbev.coordinator.criticality import braking_range_m
from mmbev.core.geometry import quat_to_yaw
from mmbev.record.foxglove import (BUCKET_COLORS, FoxgloveConverter, foxglove_schema, foxglove_topic, roi_outline)
from mmbev.record.mcap_writer import decode_foxglove
from mmbev.transport import messages

from conftest import EGO_YAW, RIG, T0, cfg, instant


def converted(items=None):
    conv = FoxgloveConverter(cfg().criticality)
    out = {}
    for name, enc in items or instant():
        for c in conv.convert(name, enc.header, enc.payload):
            schema = foxglove_schema(c.topic).get_schema()
            out.setdefault(c.topic, []).append((c, decode_foxglove(schema, c.message.encode())))
    return out


def test_cameras_become_jpeg_images_in_their_own_frame_raw_ones_encoded():
    out = converted()
    assert {t for t in out if t.startswith("/camera/")} == {f"/camera/{ch}" for ch in RIG.cameras}
    for ch in RIG.cameras:
        (c, img), = out[f"/camera/{ch}"]
        assert img.format == "jpeg" and img.frame_id == ch and c.stamp_ns == T0
        assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == T0
        decoded = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR)
        assert decoded.shape == (90, 160, 3)  # CAM_FRONT travelled raw and was encoded here


def test_a_sweep_becomes_a_point_cloud_of_four_packed_floats_in_the_lidar_frame():
    items = instant()
    sweep = messages.decode_lidar_sweep(*dict(items)["sensor/lidar/LIDAR_TOP"])
    (_, pc), = converted(items)["/lidar/LIDAR_TOP"]
    assert pc.frame_id == "LIDAR_TOP" and pc.point_stride == 16
    assert [(f.name, f.offset, f.type) for f in pc.fields] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7),
                                                                ("intensity", 12, 7)]  # 7: FLOAT32
    pts = np.frombuffer(pc.data, "<f4").reshape(-1, 4)
    np.testing.assert_array_equal(pts, sweep.points[:, :4])


def test_ego_state_and_calibration_give_world_to_ego_and_ego_to_every_sensor():
    tfs = [m for _, m in converted()["/tf"]]
    pairs = {(t.parent_frame_id, t.child_frame_id) for t in tfs}
    assert ("world", "ego") in pairs
    assert {("ego", ch) for ch in RIG.sensors} <= pairs
    world = next(t for t in tfs if t.child_frame_id == "ego")
    assert (world.translation.x, world.translation.y) == (100.0, 50.0)
    q = world.rotation
    assert quat_to_yaw([q.w, q.x, q.y, q.z]) == pytest.approx(EGO_YAW)
    lidar = next(t for t in tfs if t.child_frame_id == "LIDAR_TOP")
    assert lidar.translation.z == pytest.approx(RIG["LIDAR_TOP"].translation[2])
    assert sum(t.child_frame_id == "LIDAR_TOP" for t in tfs) == 1  # the rig once, not per ego state


def _buckets(update):
    return [{kv.key: kv.value for kv in e.metadata}["bucket"] for e in update.entities]


def test_detections_are_cubes_in_the_ego_frame_coloured_by_bucket_mandatory_first():
    out = converted()
    (_, det), = out["/detections"]
    assert [d.type for d in det.deletions] == [1]  # delete-all: each update replaces the last
    # the pedestrian closing in (TTC) first, the car inside the cone, the car named mandatory, then nothing optional
    assert _buckets(det) == ["safety_critical", "geometry_critical", "mandatory"]
    by_id = {{kv.key: kv.value for kv in e.metadata}["instance_id"]: e for e in det.entities}
    ahead = by_id["ahead"]
    assert ahead.frame_id == "ego"
    cube = ahead.cubes[0]
    assert (cube.pose.position.x, cube.pose.position.y) == pytest.approx((8.0, 0.5))
    assert (cube.size.x, cube.size.y, cube.size.z) == pytest.approx((4.5, 1.9, 1.6))  # length along the heading
    o = cube.pose.orientation
    assert quat_to_yaw([o.w, o.x, o.y, o.z]) == pytest.approx(0.1)  # the box's yaw relative to the ego
    c = BUCKET_COLORS["geometry_critical"]
    assert (cube.color.r, cube.color.g, cube.color.b) == pytest.approx(c[:3])
    assert ahead.texts[0].text == "car 0.80"
    (_, mand), = out["/detections/mandatory"]
    assert _buckets(mand) == ["geometry_critical"]
    (_, truth), = out["/truth"]
    assert len(truth.entities) == 3 and all(not e.texts for e in truth.entities)


def test_without_a_criticality_record_a_box_outside_cone_and_ttc_is_optional():
    items = [(n, e) for n, e in instant() if n != "criticality"]
    (_, det), = converted(items)["/detections"]
    assert _buckets(det)[-1] == "optional"


def test_plan_shows_its_lidar_rois_mandatory_first_and_the_braking_cone():
    items = instant()
    plan = messages.decode_message(*dict(items)["plan"], "plan").meta
    (_, scene), = converted(items)["/plan"]
    cone = scene.entities[0]
    kinds = [{kv.key: kv.value for kv in e.metadata}["kind"] for e in scene.entities]
    corridor = [e for e, k in zip(scene.entities, kinds) if k == "threat_corridor"]
    rois = [e for e, k in zip(scene.entities, kinds) if k == "lidar_roi"]
    assert cone.id == "braking_cone" and len(corridor) == 1  # the lane's threat corridor: one outline
    c_xy = np.array([[p.x, p.y] for p in corridor[0].lines[0].points])
    # wider than R_coll, within the grid, and behind the ego too (a motorcycle closing from behind)
    assert c_xy[:, 1].max() > cfg().criticality.collision_radius_m and c_xy[:, 0].min() < 0
    assert np.abs(c_xy).max() <= 51.2 + 1e-6
    xy = np.array([[p.x, p.y] for p in cone.lines[0].points])
    assert np.hypot(*xy.T).max() == pytest.approx(braking_range_m(plan["ego_speed_mps"], cfg().criticality))
    assert len(rois) == len(plan["lidar_rois"]) > 0
    flags = [{kv.key: kv.value for kv in e.metadata}["mandatory"] == "true" for e in rois]
    assert flags == sorted(flags, reverse=True) and sum(flags) == sum(plan["lidar_roi_mandatory"])
    outline = np.array([[p.x, p.y] for p in rois[0].lines[0].points])
    first = [r for r, m in zip(plan["lidar_rois"], plan["lidar_roi_mandatory"]) if m][0]
    np.testing.assert_allclose(outline, roi_outline(first), atol=1e-9)
    ts = rois[0].timestamp
    assert ts.seconds * 10**9 + ts.nanos == plan["target_stamp_ns"]


def test_a_message_its_decoder_refuses_raises_decode_error():
    conv = FoxgloveConverter(cfg().criticality)
    name, enc = next((n, e) for n, e in instant() if n == "detections")
    with pytest.raises(messages.DecodeError):
        conv.convert("detections", enc.header, bytes(enc.payload)[:-3])
    with pytest.raises(messages.DecodeError):
        conv.convert("sensor/ego", b"\x01garbage", b"")


def test_topic_names():
    assert foxglove_topic("sensor/camera/CAM_BACK") == "/camera/CAM_BACK"
    assert foxglove_topic("detections/mandatory") == "/detections/mandatory"
    assert foxglove_topic("status/sync") is None and foxglove_topic("bundle") is None
