"""One instant of a mesh's messages, encoded as they travel: every topic the recorder converts, built with the
project's own codecs, the shipped rig and a real plan from the coordinator core."""
import numpy as np
import pytest

from mmbev.config.schema import load_config
from mmbev.coordinator.coordination import CoordinatorCore, predict_pose
from mmbev.core.geometry import make_transform, yaw_to_quat
from mmbev.core.sensors import (Box3D, CameraFrame, EgoPose, EgoState, GroundTruth, LidarSweep, load_rig,
                                rig_to_dict)
from mmbev.transport import messages
from mmbev.transport.messages import Detections, Message

RIG = load_rig()
T0 = 1_700_000_000_000_000_000
EGO_T, EGO_YAW, EGO_V = np.array([100.0, 50.0, 0.0]), 0.5, 8.0


def ego_pose(stamp):
    return EgoPose(stamp, EGO_T, yaw_to_quat(EGO_YAW))


def global_box(cls, x, y, vx=0.0, vy=0.0, score=0.8, iid=""):
    """A box at ego-frame (x, y) with ego-frame velocity (vx, vy), in the global frame."""
    pose = make_transform(EGO_T, yaw_to_quat(EGO_YAW))
    c = pose[:3, :3] @ np.array([x, y, 0.8]) + EGO_T
    v = pose[:2, :2] @ np.array([vx, vy])
    return Box3D(cls, c, np.array([1.9, 4.5, 1.6]), EGO_YAW + 0.1, v, instance_id=iid, score=score)


# ego frame: a car straight ahead in the cone (geometry), a pedestrian closing fast from the side (safety),
# a car far behind (optional)
# (relative to the ego: the car ahead keeps pace, the pedestrian's path crosses the ego's in 0.75 s)
BOXES = [global_box("car", -40.0, 5.0, iid="far"), global_box("car", 8.0, 0.5, vx=EGO_V, iid="ahead"),
         global_box("pedestrian", 6.0, -3.0, vy=4.0, iid="crossing")]


def cfg():
    return load_config(environ={})


def frame_meta(stamp):
    return {"frame": 7, "exposure_wall_ns": stamp, "t": [float(v) for v in EGO_T],
            "q": [float(v) for v in yaw_to_quat(EGO_YAW)]}


def real_plan():
    core = CoordinatorCore(cfg(), RIG)
    v = [EGO_V * np.cos(EGO_YAW), EGO_V * np.sin(EGO_YAW), 0.0]
    pose = make_transform(EGO_T, yaw_to_quat(EGO_YAW))
    core.plan(T0, pose, v, EGO_V, source_frame=0)
    boxes = [BOXES[1], BOXES[2]]
    core.update_cache(boxes, T0)
    return core.plan(T0 + 50_000_000, predict_pose(pose, v, 0.0, 0.05), v, EGO_V, source_frame=1).meta


def instant(stamp=T0, points=2000, image_hw=(90, 160)):
    """[(topic, Encoded)] of one instant, in the order a mesh would deliver them."""
    rng = np.random.default_rng(0)
    pose = ego_pose(stamp)
    v = np.array([EGO_V * np.cos(EGO_YAW), EGO_V * np.sin(EGO_YAW), 0.0])
    calib = Message("calibration", stamp, "ego", meta={"rig": rig_to_dict(RIG)})
    out = [("calibration", messages.encode_message(calib)),
           ("sensor/ego", messages.encode_ego_state(EgoState(stamp, pose, v, EGO_V, 0.0, 0.0)))]
    pts = np.column_stack([rng.uniform(-30, 30, (points, 2)), rng.uniform(-1, 2, points),
                           rng.uniform(0, 1, points), np.zeros(points)]).astype(np.float32)
    out.append(("sensor/lidar/LIDAR_TOP", messages.encode_lidar_sweep(LidarSweep("LIDAR_TOP", stamp, pts, pose))))
    img = rng.integers(0, 255, (*image_hw, 3), dtype=np.uint8)
    for i, ch in enumerate(RIG.cameras):
        enc = "jpeg" if i else "raw"  # CAM_FRONT raw: the converter JPEG-encodes it
        out.append((f"sensor/camera/{ch}", messages.encode_camera_frame(CameraFrame(ch, stamp, img, pose), enc)))
    out.append(("truth", messages.encode_ground_truth(GroundTruth(stamp, BOXES, 0, "tok"))))
    out.append(("criticality", messages.encode_message(Message("criticality", stamp, "global",
                                                               meta={"frame": 7, "mandatory_ids": ["far"]}))))
    out.append(("detections/mandatory", messages.encode_detections(
        Detections(stamp, [BOXES[1]], "global", dict(frame_meta(stamp), lane="mandatory")))))
    out.append(("detections", messages.encode_detections(Detections(stamp, BOXES, "global", frame_meta(stamp)))))
    out.append(("plan", messages.encode_message(Message("plan", stamp, "ego", meta=real_plan()))))
    out.append(("bundle", messages.encode_message(Message(
        "bundle", stamp, "ego", {"points": np.zeros((10, 5), np.float32), "img": np.zeros((4, 4, 3), np.uint8)},
        meta=dict(frame_meta(stamp), cameras={})))))
    return out


@pytest.fixture
def mesh_instant():
    return instant()
