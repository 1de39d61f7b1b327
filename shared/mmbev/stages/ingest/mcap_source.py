"""A recording as an ingest source (`mcap:RUN.mcap`): the sensor messages an `mmbev up --record` / `mmbev record`
run wrote on its raw project channels (cameras, LiDAR, ego, ground truth), decoded back into the objects the
nuScenes reader yields (LidarSweep, CameraFrame, EgoState, GroundTruth), in stamp order, and the rig of the
recorded calibration. The ingest service, its Replay timeline (rate, loop, duration), lockstep pacing and
`mmbev up` then play it like any dataset: `mmbev replay RUN.mcap` is `mmbev up --source mcap:RUN.mcap`.

- Stamps stay the recorded ones; a keyframe sweep's sample_token (ingest put it in the sweep's metadata) comes
  back as the sweep's extra, and ground truth keeps its own, so live scoring matches the recorded run's truth.
- Stamp order: the recorder writes in arrival order, which is stamp order per topic but not across topics (the
  cameras and the LiDAR travel on different links). A reorder window of REORDER_NS sorts them without holding the
  file in memory; a message recorded twice (the same topic and stamp: an ingest restarted mid-recording) plays once.
- A recording without a LiDAR channel or without a calibration is refused (ValueError, one line); a torn file (a
  writer killed) plays what it holds (transport.mcap_raw.read_messages stops at the torn record).
- A recorded message that does not decode is counted in `errors` ({"topic: reason": n}), logged once per topic and
  reason, and skipped: the replay goes on.

Pure: this module imports no zenoh.
"""
from __future__ import annotations

import collections
import heapq
import logging
from pathlib import Path
from typing import Iterator, Optional

import cv2
import numpy as np

from mmbev.core.sensors import CameraFrame, LidarSweep, Rig, rig_from_dict
from mmbev.transport.mcap_raw import read_messages
from mmbev.transport import messages, topics

log = logging.getLogger("mmbev.ingest")

LIDAR_TOPIC = topics.lidar_topic().name
SENSOR_TOPICS: tuple = tuple(t.name for t in topics.TOPICS.values()
                             if t.group in ("sensor/camera", "sensor/lidar")) + ("sensor/ego", "truth")
REORDER_NS = 2_000_000_000  # sensor stamps may arrive this much out of order across topics


class McapSource:
    """Duck-typed like sources.Source: kind, rig, description, streaming, messages(), start(), close()."""
    kind = "mcap"
    streaming = False

    def __init__(self, path, reorder_ns: int = REORDER_NS):
        self.path = self.dataroot = Path(path)  # dataroot: what a run summary names as its data
        self.reorder_ns = int(reorder_ns)
        self.errors: collections.Counter = collections.Counter()  # "topic: reason" -> messages skipped
        self.rig, counts = self._scan()
        self.counts = counts  # topic -> raw messages recorded (sensor topics and calibration)
        sweeps = counts.get(LIDAR_TOPIC, 0)
        self.description = (f"mcap:{self.path} ({sweeps} sweeps, "
                            f"{sum(counts.get(f'sensor/camera/{c}', 0) for c in self.rig.cameras)} images)")

    def _scan(self) -> tuple:
        counts: collections.Counter = collections.Counter()
        rig: Optional[Rig] = None
        for _, ch, rec in read_messages(self.path, SENSOR_TOPICS + ("calibration",)):
            counts[ch.topic] += 1
            if ch.topic == "calibration" and rig is None:
                try:
                    _, msg = _decode(rec.data, "calibration")
                    rig = rig_from_dict(msg.meta["rig"])
                except (messages.DecodeError, KeyError, TypeError, ValueError) as err:
                    self._refused("calibration", getattr(err, "reason", "rig"), err)
        if not counts[LIDAR_TOPIC]:
            raise ValueError(f"recording {self.path} has no LiDAR messages (channel {LIDAR_TOPIC}): nothing to replay")
        if rig is None:
            raise ValueError(f"recording {self.path} has no readable calibration (channel calibration): the "
                             f"stages need the rig; record it (mmbev record --topics calibration ...)")
        return rig, counts

    def _refused(self, topic: str, reason: str, err: Exception) -> None:
        key = f"{topic}: {reason}"
        if not self.errors[key]:
            log.warning("%s: skipped a recorded %s message (%s); further ones of this kind are only counted",
                        self.path, topic, err)
        self.errors[key] += 1

    def _typed(self, topic: str, data: bytes, decode_images: bool):
        """(object, extra) of one recorded message; DecodeError when it is not a valid one."""
        payload = topics.topic(topic).payload
        header, body = messages.unpack_blob(data)
        h = messages.decode_header(header)
        extra = {}
        if payload == "camera_frame":
            frame = messages.decode_camera_header(header, body, topic.rsplit("/", 1)[-1])
            if frame.channel not in self.rig.cameras:
                raise messages.DecodeError("garbage", f"camera {frame.channel!r} is not in the recorded rig")
            if frame.jpeg is not None:
                jpeg = bytes(frame.jpeg)
                image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR) if decode_images else None
                if decode_images and image is None:
                    raise messages.DecodeError("image", f"JPEG from {frame.channel} does not decode")
                frame = CameraFrame(frame.channel, frame.stamp_ns, image, frame.ego_pose, frame.is_key_frame,
                                    frame.sample_index, jpeg=jpeg)
            else:
                frame.image = np.array(frame.image)  # own it (the view is on the file's bytes)
            return frame, extra
        obj = messages.decode(payload, header, body)
        if isinstance(obj, LidarSweep):
            obj.points = np.array(obj.points)
            token = h["m"].get("sample_token")
            if obj.is_key_frame and isinstance(token, str) and token:
                extra["sample_token"] = token
        return obj, extra

    def messages(self, decode_images: bool = False) -> Iterator[tuple]:
        """One pass: (message, extra) in stamp order; extra holds a keyframe sweep's recorded sample_token."""
        heap: list = []
        seen: dict = {}  # (topic, stamp) -> stamp of what was played lately
        seq = 0
        newest = None
        for _, ch, rec in read_messages(self.path, SENSOR_TOPICS):
            try:
                obj, extra = self._typed(ch.topic, rec.data, decode_images)
            except messages.DecodeError as err:
                self._refused(ch.topic, err.reason, err)
                continue
            key = (ch.topic, obj.stamp_ns)
            if key in seen:
                self.errors[f"{ch.topic}: duplicate"] += 1
                continue
            seen[key] = obj.stamp_ns
            if len(seen) > 4096 and newest is not None:  # a duplicate comes within the reorder window: keep that
                seen = {k: s for k, s in seen.items() if newest - s <= 2 * self.reorder_ns}
            heapq.heappush(heap, (obj.stamp_ns, seq, obj, extra))
            seq += 1
            newest = obj.stamp_ns if newest is None else max(newest, obj.stamp_ns)
            while heap and newest - heap[0][0] > self.reorder_ns:
                stamp, _, o, e = heapq.heappop(heap)
                yield o, e
        while heap:
            _, _, o, e = heapq.heappop(heap)
            yield o, e

    def start(self) -> None:
        log.info("source %s", self.description)

    def close(self) -> None:
        if self.errors:
            log.warning("%s: skipped recorded messages: %s", self.path, dict(self.errors))


def _decode(data: bytes, payload_type: str):
    header, body = messages.unpack_blob(data)
    return messages.decode_header(header), messages.decode(payload_type, header, body)
