"""Wire format: round trips for every type, each malformation rejected with its reason."""
from dataclasses import replace

import msgpack
import numpy as np
import pytest

from mmbev.core.sensors import Box3D, CameraFrame, EgoPose, EgoState, GroundTruth, LidarSweep
from mmbev.transport import messages as m
from mmbev.transport import topics


def pose(stamp=5):
    return EgoPose(stamp, np.array([411.3, 1180.9, 0.0]), np.array([0.57, -0.0, 0.01, 0.82]))


def sweep(n=100, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 5)).astype(np.float32)
    return LidarSweep("LIDAR_TOP", 1_533_151_603_547_590_000, pts, pose(), is_key_frame=True, sample_index=3,
                      point_dt_s=-rng.random(n).astype(np.float32) * 0.05)


def boxes():
    return [Box3D("car", np.array([1.0, 2.0, 0.5]), np.array([1.9, 4.6, 1.7]), 0.3, np.array([1.5, -0.2]),
                  instance_id="abc", num_lidar_pts=42, visibility=0.75, score=0.9, attribute="vehicle.moving"),
            Box3D("pedestrian", np.array([-3.0, 8.0, 0.9]), np.array([0.6, 0.7, 1.8]), -1.2,
                  np.array([np.nan, np.nan]))]


def test_lidar_sweep_round_trip_is_exact_and_zero_copy():
    s = sweep()
    header, payload = m.encode_lidar_sweep(s)
    assert len(payload) == s.points.nbytes + s.point_dt_s.nbytes
    back = m.decode_lidar_sweep(header, payload)
    np.testing.assert_array_equal(back.points, s.points)
    np.testing.assert_array_equal(back.point_dt_s, s.point_dt_s)
    assert back.stamp_ns == s.stamp_ns and back.channel == "LIDAR_TOP" and back.sample_index == 3
    assert back.is_key_frame and back.ego_pose.stamp_ns == 5
    np.testing.assert_array_equal(back.ego_pose.translation, s.ego_pose.translation)
    assert np.shares_memory(back.points, np.frombuffer(payload, np.uint8))  # a view, not a copy
    assert not back.points.flags.writeable


def test_camera_frame_raw_and_jpeg():
    rng = np.random.default_rng(1)
    img = np.zeros((36, 64, 3), np.uint8)
    img[:, :32] = (30, 120, 220)
    depth = rng.random((36, 64)).astype(np.float32)
    frame = CameraFrame("CAM_FRONT", 77, img, pose(), sample_index=None, depth=depth)
    back = m.decode_camera_frame(*m.encode_camera_frame(frame))
    np.testing.assert_array_equal(back.image, img)
    np.testing.assert_array_equal(back.depth, depth)
    assert back.sample_index is None and back.jpeg is None
    header, payload = m.encode_camera_frame(frame, encoding="jpeg", jpeg_quality=95)
    assert len(payload) < img.nbytes + depth.nbytes
    back = m.decode_camera_frame(header, payload)
    assert back.image.shape == img.shape and np.abs(back.image.astype(int) - img).mean() < 3
    assert back.jpeg is not None and m.decode_header(header)["e"] == "jpeg"


def test_ego_truth_detections_and_generic_round_trip():
    ego = EgoState(9, pose(), np.array([3.0, 0.5, 0.0]), 3.04, 0.1, -0.4)
    back = m.decode_ego_state(*m.encode_ego_state(ego))
    assert back.speed == 3.04 and back.acceleration == -0.4
    np.testing.assert_array_equal(back.velocity, ego.velocity)
    np.testing.assert_array_equal(back.pose.rotation, ego.pose.rotation)

    truth = GroundTruth(11, boxes(), sample_index=2, sample_token="tok")
    gt = m.decode_ground_truth(*m.encode_ground_truth(truth))
    assert [b.class_name for b in gt.boxes] == ["car", "pedestrian"] and gt.sample_token == "tok"
    np.testing.assert_array_equal(gt.boxes[0].center, truth.boxes[0].center)
    assert gt.boxes[0].num_lidar_pts == 42 and gt.boxes[0].attribute == "vehicle.moving"
    assert np.isnan(gt.boxes[1].velocity).all()  # unknown velocity is allowed to be NaN
    assert m.decode_ground_truth(*m.encode_ground_truth(GroundTruth(1, []))).boxes == []

    det = m.decode_detections(*m.encode_detections(m.Detections(12, boxes(), meta={"frame": 4}, valid=False)))
    assert det.meta == {"frame": 4} and det.valid is False and len(det.boxes) == 2

    plan = m.Message("plan", 13, "ego", {"roi": np.arange(12, dtype=np.int32).reshape(3, 4)},
                     {"sweeps": 5, "lidar_only": False})
    got = m.decode("plan", *m.encode("plan", plan))
    assert got.meta == plan.meta and got.arrays["roi"].dtype == np.int32
    np.testing.assert_array_equal(got.arrays["roi"], plan.arrays["roi"])
    # the one-blob framing for files carries the same message
    blob = m.pack_blob(m.encode("plan", plan))
    np.testing.assert_array_equal(m.decode("plan", *m.unpack_blob(blob)).arrays["roi"], plan.arrays["roi"])


def test_every_table_payload_round_trips_through_its_codec():
    samples = {"lidar_sweep": sweep(8), "ground_truth": GroundTruth(1, boxes()),
               "camera_frame": CameraFrame("CAM_BACK", 1, np.zeros((8, 8, 3), np.uint8), pose()),
               "ego_state": EgoState(1, pose(), np.zeros(3), 0.0, 0.0, 0.0),
               "detections": m.Detections(1, boxes())}
    for payload_type in {t.payload for t in topics.TOPICS.values()}:
        obj = samples.get(payload_type, m.Message(payload_type, 1, "ego", {"x": np.ones(3, np.float32)}))
        assert type(m.decode(payload_type, *m.encode(payload_type, obj))) is type(obj)


def reason(header, payload, decode=m.decode_lidar_sweep):
    with pytest.raises(m.DecodeError) as info:
        decode(header, payload)
    assert str(info.value).startswith(info.value.reason)
    return info.value.reason


def test_malformed_messages_rejected_with_reason():
    header, payload = m.encode_lidar_sweep(sweep())
    h = msgpack.unpackb(header)
    rng = np.random.default_rng(3)
    # garbage bytes: random, truncated, a msgpack value that is not a map, an empty attachment
    assert reason(rng.bytes(64), payload) == "garbage"
    assert reason(header[: len(header) // 2], payload) == "garbage"
    assert reason(msgpack.packb([1, 2, 3]), payload) == "garbage"
    assert reason(b"", payload) == "garbage"
    assert reason(msgpack.packb({**h, "s": "noon"}), payload) == "garbage"
    # wrong schema version
    assert reason(msgpack.packb({**h, "v": m.SCHEMA_VERSION + 1}), payload) == "schema_version"
    # wrong array size: truncated payload, extra bytes, a shape that no longer matches
    assert reason(header, payload[:-4]) == "array_size"
    assert reason(header, bytes(payload) + b"\0") == "array_size"
    bad_shape = {**h, "a": [["points", "<f4", [101, 5]], h["a"][1]]}
    assert reason(msgpack.packb(bad_shape), payload) == "array_size"
    # NaN / inf in the points
    s = sweep()
    s.points[7, 1] = np.nan
    assert reason(*m.encode_lidar_sweep(s)) == "non_finite"
    s.points[7, 1] = np.inf
    assert reason(*m.encode_lidar_sweep(s)) == "non_finite"
    # dtype and shape the type does not accept; a message of another type on this topic
    assert reason(msgpack.packb({**h, "a": [["points", "|O", [100, 5]], h["a"][1]]}), payload) == "dtype"
    f64 = m.encode_message(m.Message("lidar_sweep", 1, "LIDAR_TOP", {"points": np.zeros((4, 5), np.float64)},
                                     h["m"]))
    assert reason(*f64) == "dtype"  # right shape and size, but points must be float32
    flat = m.encode_message(m.Message("lidar_sweep", 1, "LIDAR_TOP", {"points": np.zeros((4, 3), np.float32)},
                                      msgpack.unpackb(header)["m"]))
    assert reason(*flat) == "shape"
    assert reason(*m.encode_ego_state(EgoState(1, pose(), np.zeros(3), 0, 0, 0))) == "message_type"
    # a broken JPEG
    frame = CameraFrame("CAM_FRONT", 1, np.zeros((8, 8, 3), np.uint8), pose(), jpeg=b"\xff\xd8not a jpeg")
    assert reason(*m.encode_camera_frame(frame, encoding="jpeg"), decode=m.decode_camera_frame) == "image"
    # non-finite ego motion
    assert reason(*m.encode_ego_state(EgoState(1, pose(), np.zeros(3), float("nan"), 0, 0)),
                  decode=m.decode_ego_state) == "non_finite"


def test_encode_rejects_what_cannot_travel():
    with pytest.raises(ValueError, match="dtype"):
        m.encode_message(m.Message("plan", 1, arrays={"x": np.array(["a"], dtype=object)}))
    with pytest.raises(ValueError, match="msgpack"):
        m.encode_message(m.Message("plan", 1, meta={"x": object()}))
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        m.encode_lidar_sweep(LidarSweep("LIDAR_TOP", 1, np.zeros((3, 4), np.float32), pose()))
    with pytest.raises(ValueError, match="Message of type 'plan'"):
        m.encode("plan", m.Message("config", 1))
    with pytest.raises(ValueError, match="unknown decode-error reason"):
        m.DecodeError("bad luck", "x")


def test_box_track_ids_travel_as_an_int64_array_and_bad_ones_are_refused():
    """box_track_id (schema 2): the fusion head's track ids round-trip on detections and ground truth (-1: not
    tracked); an id below -1, a float column or a message without the column is refused with its reason; a header
    of schema 1 (before the column) is refused as schema_version, the project's rule for another version."""
    assert m.SCHEMA_VERSION == 2
    tracked = [replace(b, track_id=i) for b, i in zip(boxes(), (7, -1))]
    header, payload = m.encode_detections(m.Detections(12, tracked))
    h = msgpack.unpackb(header)
    layout = {name: (dtype, shape) for name, dtype, shape in h["a"]}
    assert layout["box_track_id"] == ("<i8", [2])
    assert [b.track_id for b in m.decode_detections(header, payload).boxes] == [7, -1]
    gt = m.decode_ground_truth(*m.encode_ground_truth(GroundTruth(1, tracked)))
    assert [b.track_id for b in gt.boxes] == [7, -1]

    def with_ids(ids):
        arrays, strings = m.boxes_to_arrays(tracked)
        arrays["box_track_id"] = ids
        return m.encode_message(m.Message("detections", 1, "global", arrays, strings))
    assert reason(*with_ids(np.array([7, -2], np.int64)), decode=m.decode_detections) == "range"
    assert reason(*with_ids(np.array([7.0, 1.0])), decode=m.decode_detections) == "dtype"
    arrays, strings = m.boxes_to_arrays(tracked)
    del arrays["box_track_id"]
    assert reason(*m.encode_message(m.Message("detections", 1, "global", arrays, strings)),
                  decode=m.decode_detections) == "shape"
    assert reason(msgpack.packb({**h, "v": 1}), payload, decode=m.decode_detections) == "schema_version"
