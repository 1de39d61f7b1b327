"""The per-service logic that sits between the transport and the algorithms, without a network."""
import cv2
import numpy as np
import pytest

from mmbev.core.geometry import yaw_to_quat
from mmbev.core.sensors import Box3D
from mmbev.mesh.counters import FrameCounter
from mmbev.transport.records import frame_meta
from mmbev.transport import messages
from mmbev.stages.camera.step import bundle_images
from mmbev.coordinator.step import ego_frame_motion
from mmbev.core.geometry import boxes_to_global as to_global
from mmbev.stages.fusion.step import fuse_scores
from mmbev.stages.lidar.step import occupancy
from mmbev.transport.messages import decode_bundle as bundle_decoder
from mmbev.transport.messages import decode_camera_header as _camera_decoder


def _bundle(points, arrays=None, **meta):
    m = {"frame": 3, "exposure_wall_ns": 5, "t": [0, 0, 0], "q": [1, 0, 0, 0], **meta}
    enc = messages.encode_message(messages.Message("bundle", 1, "3", {"points": points, **(arrays or {})}, m))
    return enc.header, bytes(enc.payload)


def test_bundle_decoder_rejects_nan_points_and_missing_metadata():
    ok = bundle_decoder(*_bundle(np.zeros((4, 5), np.float32)))
    assert ok.meta["frame"] == 3
    with pytest.raises(messages.DecodeError) as e:
        bundle_decoder(*_bundle(np.full((4, 5), np.nan, np.float32)))
    assert e.value.reason == "non_finite"
    with pytest.raises(messages.DecodeError) as e:
        bundle_decoder(*_bundle(np.zeros((4, 3), np.float32)))
    assert e.value.reason == "shape"


def test_camera_images_jpeg_raw_and_broken():
    img = np.full((900, 1600, 3), 120, np.uint8)
    jpeg = np.frombuffer(cv2.imencode(".jpg", img)[1].tobytes(), np.uint8)
    h, p = _bundle(np.zeros((1, 5), np.float32), {"jpeg/CAM_FRONT": jpeg, "image/CAM_BACK": img,
                                                   "jpeg/CAM_BACK_LEFT": np.zeros(10, np.uint8)})
    counter = FrameCounter("test")
    images = bundle_images(bundle_decoder(h, p), 4, counter)
    assert images["CAM_FRONT"].shape == (225, 400, 3)
    assert images["CAM_BACK"].shape == (225, 400, 3)
    assert "CAM_BACK_LEFT" not in images and counter.counts["bad_image"] == 1


def test_sync_keeps_jpeg_bytes_without_decoding():
    from mmbev.core.sensors import CameraFrame, EgoPose
    img = np.zeros((90, 160, 3), np.uint8)
    frame = CameraFrame("CAM_FRONT", 42, img, EgoPose(42, np.zeros(3), np.array([1.0, 0, 0, 0])))
    enc = messages.encode_camera_frame(frame, "jpeg")
    f = _camera_decoder(enc.header, bytes(enc.payload))
    assert f.image is None and f.jpeg is not None and f.stamp_ns == 42
    assert cv2.imdecode(np.asarray(f.jpeg), cv2.IMREAD_COLOR).shape == (90, 160, 3)


def test_camera_evidence_reweights_only_covered_boxes():
    lidar = np.array([0.5, 0.5, 0.5], np.float32)
    out = fuse_scores(lidar, np.array([0.25, 0.0, np.nan], np.float32))
    assert out[0] > out[1] and out[2] == 0.5


def test_ego_to_global_and_relative_motion():
    box = Box3D("car", np.array([10.0, 0.0, 0.8]), np.array([2, 4, 1.6]), 0.0, np.array([0.0, 0.0]))
    (g,) = to_global([box], [100.0, 50.0, 0.0], yaw_to_quat(np.pi / 2))
    assert np.allclose(g.center, [100.0, 60.0, 0.8]) and g.yaw == pytest.approx(np.pi / 2)
    # a static object ahead of an ego driving at 5 m/s along its heading (global +y) approaches at 5 m/s
    p, v = ego_frame_motion([g], [100.0, 50.0, 0.0], yaw_to_quat(np.pi / 2), np.array([0.0, 5.0, 0.0]))
    assert np.allclose(p, [[10.0, 0.0]]) and np.allclose(v, [[-5.0, 0.0]])


def test_occupancy_counts_above_ground_points():
    pts = np.array([[1.0, 1.0, 1.0], [1.1, 1.1, 1.5], [1.0, 1.0, 0.0], [99.0, 0, 1.0]], np.float32)
    occ = occupancy(pts, range_m=10.0, cell_m=0.5)
    assert occ.sum() == 2 and occ[22, 22] == 2


def test_frame_meta_keeps_frame_fields_and_merges_stage_timings():
    m = frame_meta({"frame": 1, "stage_s": {"sync": 0.1}, "junk": 1}, stage_s={"fusion": 0.2}, lidar_only=True)
    assert m == {"frame": 1, "stage_s": {"sync": 0.1, "fusion": 0.2}, "walls": {}, "lidar_only": True}
    # the per-stage wall stamps ride along and merge the same way (mmbev.evaluation.latency reads them)
    m = frame_meta({"frame": 1, "walls": {"sync": [1, 2, 3]}}, walls={"lidar_encoder": [4, 5, 6]})
    assert m["walls"] == {"sync": [1, 2, 3], "lidar_encoder": [4, 5, 6]}


def test_the_camera_encoder_reads_any_source_size_at_its_working_width():
    from mmbev.stages.camera.step import decode_factor
    assert decode_factor(1600, 4) == 4  # nuScenes' cameras: decoded at 1/4 (400 px)
    assert decode_factor(400, 4) == 1  # the live source renders 400 px: read whole
    assert decode_factor(800, 4) == 2
    assert decode_factor(1600, 2) == 2 and decode_factor(1600, 1) == 1
    assert decode_factor(200, 4) == 1  # smaller than the working width: read as it is
