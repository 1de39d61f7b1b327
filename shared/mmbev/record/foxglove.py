"""Project messages -> Foxglove messages (foxglove-sdk's protobuf schemas), so a standard viewer shows a run. Pure:
no zenoh; each input is the (header, payload) pair as it travels (messages.Encoded), checked by the topic's own
decoder (mmbev.mesh.decoders), so what fails there raises messages.DecodeError and the caller counts it.

Frames (Foxglove's transform tree, on FOXGLOVE_TF): "world" (the global frame) -> "ego" from every sensor/ego state;
"ego" -> each sensor channel ("LIDAR_TOP", "CAM_FRONT", ...) from the calibration (the rig). Every scene entity is
in the ego frame.

    project topic               Foxglove topic              schema
    sensor/camera/<CH>          /camera/<CH>                foxglove.CompressedImage (JPEG; a raw image is encoded)
    sensor/lidar/LIDAR_TOP      /lidar/LIDAR_TOP            foxglove.PointCloud (x, y, z, intensity float32)
    sensor/ego, calibration     /tf                         foxglove.FrameTransform
    detections                  /detections                 foxglove.SceneUpdate (a cube and a label per box)
    detections/mandatory        /detections/mandatory       foxglove.SceneUpdate
    truth                       /truth                      foxglove.SceneUpdate
    plan                        /plan                       foxglove.SceneUpdate (LiDAR ROI windows, braking cone,
                                                                                  the lane's threat corridor)

Boxes are coloured by criticality bucket (BUCKET_COLORS), judged here as the coordinator judges them
(coordinator.criticality.classify at the ego-frame position, relative to the newest ego velocity): safety-critical,
else geometry-critical, else mandatory (on the mandatory topic, or named in the newest criticality record's
mandatory_ids), else optional. Mandatory entities come first in each SceneUpdate.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np
from foxglove.messages import (Color, CompressedImage, CubePrimitive, FrameTransform, KeyValuePair, LinePrimitive,
                               LinePrimitiveLineType, PackedElementField, PackedElementFieldNumericType, Point3,
                               PointCloud, Pose, Quaternion, SceneEntity, SceneEntityDeletion,
                               SceneEntityDeletionType, SceneUpdate, TextPrimitive, Timestamp, Vector3)

from mmbev.coordinator.criticality import braking_range_m, classify, cone_half_angle_rad
from mmbev.coordinator.step import ego_frame_motion
from mmbev.core.geometry import invert_transform, make_transform, quat_to_yaw, transform_points, wrap_angle
from mmbev.core.sensors import Rig, rig_from_dict
from mmbev.mesh import decoders
from mmbev.transport import messages

log = logging.getLogger("mmbev.record")

WORLD, EGO = "world", "ego"
FOXGLOVE_TF = "/tf"
BOX_TOPICS = ("detections", "detections/mandatory", "truth")
# bucket -> RGBA; the order is the order entities are listed in (mandatory first)
BUCKETS = ("safety_critical", "geometry_critical", "mandatory", "optional")
BUCKET_COLORS = {
    "safety_critical": (0.95, 0.15, 0.15, 0.55),
    "geometry_critical": (1.0, 0.55, 0.0, 0.55),
    "mandatory": (1.0, 0.9, 0.1, 0.55),
    "optional": (0.2, 0.6, 1.0, 0.45),
}
TRUTH_COLOR = (0.6, 0.6, 0.6, 0.25)
ROI_COLORS = {True: (1.0, 0.2, 0.6, 0.9), False: (0.3, 0.9, 0.9, 0.7)}  # mandatory ROI?
CONE_COLOR = (1.0, 0.35, 0.0, 0.9)
CORRIDOR_COLOR = (1.0, 0.85, 0.1, 0.8)  # the mandatory lane's threat corridor
JPEG_QUALITY = 85  # a raw camera image is encoded at this quality for the viewer (the raw channel keeps it as sent)
CONE_ARC_POINTS = 24


def foxglove_topic(name: str) -> Optional[str]:
    """The Foxglove topic a project topic converts to (None: it has no Foxglove form, only its raw channel)."""
    if name.startswith("sensor/camera/"):
        return "/camera/" + name.rsplit("/", 1)[1]
    if name.startswith("sensor/lidar/"):
        return "/lidar/" + name.rsplit("/", 1)[1]
    if name in ("sensor/ego", "calibration"):
        return FOXGLOVE_TF
    if name in BOX_TOPICS or name == "plan":
        return "/" + name
    return None


SCHEMAS = {"/camera/": CompressedImage, "/lidar/": PointCloud, FOXGLOVE_TF: FrameTransform}


def foxglove_schema(topic: str):
    """The foxglove.messages class a Foxglove topic of this module carries."""
    for prefix, cls in SCHEMAS.items():
        if topic.startswith(prefix):
            return cls
    return SceneUpdate


@dataclass(frozen=True)
class Converted:
    """One Foxglove message for one Foxglove topic; stamp_ns is the sensor instant it shows."""
    topic: str
    message: object  # a foxglove.messages instance (.encode() -> protobuf bytes)
    stamp_ns: int


def timestamp(stamp_ns: int) -> Timestamp:
    return Timestamp(int(stamp_ns) // 1_000_000_000, int(stamp_ns) % 1_000_000_000)


def _color(rgba) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _yaw_quat(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def _wxyz(q) -> Quaternion:
    w, x, y, z = (float(v) for v in q)
    return Quaternion(x=x, y=y, z=z, w=w)


def _transform(stamp_ns: int, parent: str, child: str, translation, rotation_wxyz) -> FrameTransform:
    t = [float(v) for v in translation]
    return FrameTransform(timestamp=timestamp(stamp_ns), parent_frame_id=parent, child_frame_id=child,
                          translation=Vector3(x=t[0], y=t[1], z=t[2]), rotation=_wxyz(rotation_wxyz))


def rig_transforms(rig: Rig, stamp_ns: int) -> list:
    """ego -> every sensor of the rig (its calibrated_sensor pose)."""
    return [_transform(stamp_ns, EGO, ch, s.translation, s.rotation) for ch, s in sorted(rig.sensors.items())]


# ------------------------------------------------------------------------------------------------ sensors
def camera_image(header, payload, channel: str) -> CompressedImage:
    """A camera frame as a JPEG CompressedImage in its camera's frame (a raw image is JPEG-encoded here)."""
    frame = messages.decode_camera_header(header, payload, channel)
    if frame.jpeg is not None:
        data = np.asarray(frame.jpeg, dtype=np.uint8).tobytes()
    else:
        ok, buf = cv2.imencode(".jpg", np.asarray(frame.image), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise messages.DecodeError("image", f"the {channel} image does not JPEG-encode")
        data = buf.tobytes()
    return CompressedImage(timestamp=timestamp(frame.stamp_ns), frame_id=channel, data=data, format="jpeg")


POINT_FIELDS = ("x", "y", "z", "intensity")


def point_cloud(points: np.ndarray, stamp_ns: int, frame_id: str) -> PointCloud:
    """(N, >=4) points (x, y, z, intensity, ...) in `frame_id` as a PointCloud of four packed float32 fields."""
    packed = np.ascontiguousarray(np.asarray(points)[:, :4], dtype="<f4")
    fields = [PackedElementField(name=n, offset=4 * i, type=PackedElementFieldNumericType.Float32)
              for i, n in enumerate(POINT_FIELDS)]
    return PointCloud(timestamp=timestamp(stamp_ns), frame_id=frame_id,
                      pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)), point_stride=16, fields=fields,
                      data=packed.tobytes())


# --------------------------------------------------------------------------------------------------- boxes
def boxes_in_ego(boxes: list, t, q, ego_velocity_global) -> tuple:
    """(centres (N, 3), yaws (N,), velocities relative to the ego (N, 2)) of global boxes in the ego frame at (t, q)."""
    if not boxes:
        return np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2))
    centers = np.array([b.center for b in boxes], dtype=float).reshape(-1, 3)
    ego_centers = transform_points(invert_transform(make_transform(t, q)), centers)
    _, v_rel = ego_frame_motion(boxes, t, q, ego_velocity_global)
    yaw0 = quat_to_yaw(q)
    yaws = np.array([float(wrap_angle(b.yaw - yaw0)) for b in boxes])
    return ego_centers, yaws, v_rel


def box_buckets(boxes: list, centers_ego, v_rel, ego_speed: float, criticality_cfg, mandatory=None) -> list:
    """The criticality bucket (BUCKETS) of each box: safety-critical, else geometry-critical, else mandatory
    (`mandatory[i]`: it is in the mandatory set), else optional."""
    n = len(boxes)
    if n == 0:
        return []
    crit = classify(np.asarray(centers_ego)[:, :2], v_rel, [b.class_name for b in boxes], max(ego_speed, 0.0),
                    criticality_cfg)
    mand = np.zeros(n, dtype=bool) if mandatory is None else np.asarray(mandatory, dtype=bool)
    return ["safety_critical" if crit.safety_critical[i] else "geometry_critical" if crit.geometry_critical[i]
            else "mandatory" if mand[i] else "optional" for i in range(n)]


def box_scene(boxes: list, centers_ego, yaws_ego, buckets: Optional[list], stamp_ns: int, prefix: str,
              labels: bool = True) -> SceneUpdate:
    """One cube (and a "class score" label) per box in the ego frame, mandatory buckets first; the update replaces
    everything shown before on its topic (a delete-all first). buckets None: ground truth, one grey colour."""
    order = sorted(range(len(boxes)), key=lambda i: BUCKETS.index(buckets[i]) if buckets else 0)
    ts = timestamp(stamp_ns)
    entities = []
    for rank, i in enumerate(order):
        b, c = boxes[i], np.asarray(centers_ego[i], dtype=float)
        w, l, h = (max(float(v), 0.05) for v in b.size_wlh)
        bucket = buckets[i] if buckets else "truth"
        rgba = BUCKET_COLORS[bucket] if buckets else TRUTH_COLOR
        pose = Pose(position=Vector3(x=c[0], y=c[1], z=c[2]), orientation=_yaw_quat(float(yaws_ego[i])))
        texts = []
        if labels:
            text = b.class_name if not buckets else f"{b.class_name} {b.score:.2f}"
            texts = [TextPrimitive(pose=Pose(position=Vector3(x=c[0], y=c[1], z=c[2] + h / 2 + 0.3),
                                             orientation=Quaternion(w=1.0)),
                                   billboard=True, font_size=12.0, scale_invariant=True, color=_color((1, 1, 1, 1)),
                                   text=text)]
        entities.append(SceneEntity(
            timestamp=ts, frame_id=EGO, id=f"{prefix}/{rank}", frame_locked=False,
            metadata=[KeyValuePair(key="bucket", value=bucket), KeyValuePair(key="class", value=b.class_name),
                      KeyValuePair(key="score", value=f"{b.score:.3f}"),
                      KeyValuePair(key="instance_id", value=b.instance_id)],
            cubes=[CubePrimitive(pose=pose, size=Vector3(x=l, y=w, z=h), color=_color(rgba))], texts=texts))
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.All)],
                       entities=entities)


# ---------------------------------------------------------------------------------------------------- plan
def _points(xy, z: float = 0.05) -> list:
    return [Point3(x=float(x), y=float(y), z=z) for x, y in xy]


def roi_outline(roi) -> np.ndarray:
    """(5, 2) closed outline of a LiDAR ROI row (cx, cy, length, width, yaw)."""
    cx, cy, length, width, yaw = (float(v) for v in roi)
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[length / 2, width / 2], [-length / 2, width / 2], [-length / 2, -width / 2],
                        [length / 2, -width / 2], [length / 2, width / 2]])
    return corners @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])


def cone_outline(ego_speed: float, criticality_cfg) -> np.ndarray:
    """(K, 2) closed outline of the braking cone (ego frame): the apex, the arc at d_max(v) across +-theta(v)."""
    d, theta = braking_range_m(ego_speed, criticality_cfg), cone_half_angle_rad(ego_speed, criticality_cfg)
    a = np.linspace(-theta, theta, CONE_ARC_POINTS)
    arc = np.column_stack([d * np.cos(a), d * np.sin(a)])
    return np.vstack([[0.0, 0.0], arc, [0.0, 0.0]])


def corridor_outlines(ego_speed: float, criticality_cfg, reach_m: float = 51.2) -> list:
    """Closed (K, 2) outlines (ego frame) of the threat corridor the mandatory lane decodes at this ego speed
    (coordinator.roi.threat_corridor_rois: the union of its rectangles); empty when it is off."""
    from shapely.geometry import MultiPolygon, Polygon as ShapelyPolygon
    from shapely.ops import unary_union
    from mmbev.coordinator.roi import threat_corridor_rois
    rows = threat_corridor_rois(ego_speed, criticality_cfg, 0.0, reach_m=reach_m)
    if not len(rows):
        return []
    union = unary_union([ShapelyPolygon(roi_outline(r)[:4]) for r in rows])
    parts = union.geoms if isinstance(union, MultiPolygon) else [union]
    return [np.asarray(p.exterior.coords, dtype=float) for p in parts]


def plan_scene(plan: dict, stamp_ns: int, criticality_cfg) -> SceneUpdate:
    """The plan's LiDAR ROI windows (line loops on the ground; mandatory ones in their own colour) and the braking
    cone of the plan's ego speed, in the ego frame the plan targets."""
    ts = timestamp(int(plan.get("target_stamp_ns") or stamp_ns))
    rois = np.asarray(plan.get("lidar_rois") or [], dtype=float).reshape(-1, 5)
    mand = list(plan.get("lidar_roi_mandatory") or [])
    mand = mand if len(mand) == len(rois) else [False] * len(rois)
    entities = []
    for i, (roi, m) in enumerate(sorted(zip(rois, mand), key=lambda rm: not rm[1])):
        entities.append(SceneEntity(
            timestamp=ts, frame_id=EGO, id=f"roi/{i}",
            metadata=[KeyValuePair(key="kind", value="lidar_roi"),
                      KeyValuePair(key="mandatory", value=str(bool(m)).lower())],
            lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.15, points=_points(roi_outline(roi)),
                                 color=_color(ROI_COLORS[bool(m)]))]))
    speed = float(plan.get("ego_speed_mps") or 0.0)
    entities.insert(0, SceneEntity(
        timestamp=ts, frame_id=EGO, id="braking_cone",
        metadata=[KeyValuePair(key="kind", value="braking_cone"),
                  KeyValuePair(key="ego_speed_mps", value=f"{speed:.2f}"),
                  KeyValuePair(key="keyframe", value=str(bool(plan.get("keyframe"))).lower())],
        lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.2,
                             points=_points(cone_outline(max(speed, 0.0), criticality_cfg)),
                             color=_color(CONE_COLOR))]))
    for i, outline in enumerate(corridor_outlines(max(speed, 0.0), criticality_cfg)):
        entities.insert(1 + i, SceneEntity(
            timestamp=ts, frame_id=EGO, id=f"threat_corridor/{i}",
            metadata=[KeyValuePair(key="kind", value="threat_corridor"),
                      KeyValuePair(key="ego_speed_mps", value=f"{speed:.2f}")],
            lines=[LinePrimitive(type=LinePrimitiveLineType.LineStrip, thickness=0.15, points=_points(outline),
                                 color=_color(CORRIDOR_COLOR))]))
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.All)],
                       entities=entities)


# --------------------------------------------------------------------------------------------- the converter
class FoxgloveConverter:
    """Project (topic, header, payload) -> Converted messages. Holds what later messages need: the rig (from the
    calibration), the newest ego state (velocity for criticality, pose for ground truth) and the newest
    criticality record's mandatory ids. convert() raises messages.DecodeError for a message its topic's decoder
    refuses; the caller counts it."""

    def __init__(self, criticality_cfg, rig: Optional[Rig] = None):
        self.criticality_cfg = criticality_cfg
        self.rig = rig
        self.ego = None
        self.mandatory_ids: set = set()
        self._rig_sent = False

    def convert(self, name: str, header, payload) -> list:
        if name.startswith("sensor/camera/"):
            channel = name.rsplit("/", 1)[1]
            img = camera_image(header, payload, channel)
            return [Converted(foxglove_topic(name), img, messages.decode_header(header)["s"])]
        if name.startswith("sensor/lidar/"):
            sweep = messages.decode_lidar_sweep(header, payload)
            return [Converted(foxglove_topic(name), point_cloud(sweep.points, sweep.stamp_ns, sweep.channel),
                              sweep.stamp_ns)]
        if name == "sensor/ego":
            self.ego = messages.decode_ego_state(header, payload)
            p = self.ego.pose
            out = [Converted(FOXGLOVE_TF, _transform(p.stamp_ns, WORLD, EGO, p.translation, p.rotation), p.stamp_ns)]
            return out + self._rig_once(p.stamp_ns)
        if name == "calibration":
            msg = decoders.decode_calibration(header, payload)
            self.rig = rig_from_dict(msg.meta["rig"])
            self._rig_sent = False
            return self._rig_once(self.ego.stamp_ns if self.ego is not None else msg.stamp_ns)
        if name == "criticality":
            msg = messages.decode_message(header, payload, "criticality")
            ids = msg.meta.get("mandatory_ids")
            self.mandatory_ids = {i for i in ids if isinstance(i, str)} if isinstance(ids, list) else set()
            return []
        if name in ("detections", "detections/mandatory"):
            return [self._detections(name, decoders.decode_detections(header, payload))]
        if name == "truth":
            return self._truth(messages.decode_ground_truth(header, payload))
        if name == "plan":
            msg = decoders.decode_plan(header, payload)
            return [Converted("/plan", plan_scene(msg.meta, msg.stamp_ns, self.criticality_cfg), msg.stamp_ns)]
        return []

    def convert_counted(self, name: str, header, payload, errors, consequence: str) -> list:
        """convert(), a refusal counted in `errors` (count_refusal) instead of raised: the sinks' way (the recorder,
        the live view), so bad input never stops them."""
        try:
            return self.convert(name, header, payload)
        except (ValueError, KeyError, TypeError) as err:  # DecodeError among them
            count_refusal(errors, name, err, consequence)
            return []

    def _rig_once(self, stamp_ns: int) -> list:
        """The sensor frames, once per rig, stamped with the first instant they are known at."""
        if self.rig is None or self._rig_sent:
            return []
        self._rig_sent = True
        return [Converted(FOXGLOVE_TF, tf, stamp_ns) for tf in rig_transforms(self.rig, stamp_ns)]

    def _ego_motion(self) -> tuple:
        if self.ego is None:
            return np.zeros(3), 0.0
        return np.asarray(self.ego.velocity, dtype=float), float(self.ego.speed)

    def _detections(self, name: str, det) -> Converted:
        v_ego, speed = self._ego_motion()
        centers, yaws, v_rel = boxes_in_ego(det.boxes, det.meta["t"], det.meta["q"], v_ego)
        on_mandatory = name == "detections/mandatory"
        mandatory = [on_mandatory or (b.instance_id != "" and b.instance_id in self.mandatory_ids) for b in det.boxes]
        buckets = box_buckets(det.boxes, centers, v_rel, speed, self.criticality_cfg, mandatory)
        return Converted("/" + name, box_scene(det.boxes, centers, yaws, buckets, det.stamp_ns, name), det.stamp_ns)

    def _truth(self, truth) -> list:
        if self.ego is None:  # no pose to put the boxes in the ego frame with yet
            return []
        p = self.ego.pose
        centers, yaws, _ = boxes_in_ego(truth.boxes, p.translation, p.rotation, np.zeros(3))
        return [Converted("/truth", box_scene(truth.boxes, centers, yaws, None, truth.stamp_ns, "truth",
                                              labels=False), truth.stamp_ns)]


def count_refusal(errors, name: str, err: Exception, consequence: str) -> None:
    """A message with no Foxglove form, counted in `errors` ({"topic: reason": n}) and logged once per topic and
    reason: refused by its decoder (the reason), or by the conversion itself (a value the decoder let through that a
    Foxglove form cannot hold: the exception's type). `consequence` says what the sink does with it instead."""
    reason = err.reason if isinstance(err, messages.DecodeError) else f"conversion {type(err).__name__}"
    kind = f"{name}: {reason}"
    errors[kind] += 1
    if errors[kind] == 1:
        log.warning("%s: a message without a Foxglove form (%s) %s: %s — further ones are only counted", name,
                    reason, consequence, err)


def sensor_points_in_ego(points: np.ndarray, sensor_to_ego: np.ndarray) -> np.ndarray:
    """(N, 3) points of a sensor frame in the ego frame (sensor_to_ego: 4x4)."""
    return transform_points(sensor_to_ego, np.asarray(points, dtype=float)[:, :3])
