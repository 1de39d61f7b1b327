"""The pipeline in one process: the services' own stage steps (stages.sync.SyncStage, stages.lidar.LidarEncoder,
stages.camera.CameraEncoder, stages.fusion.FusionHead, coordinator.step.CoordinatorStage), called in the order the
sync baseline runs them (pipeline.mode "sync": every sweep a frame, each frame's plan made from the frame before),
with every message through the wire codec between steps (encoded, then decoded with the topic's decoder, as a
service receives it) and no Zenoh.

So one pipeline runs two ways: the services drive these steps over the network, this chain drives the same steps
with function calls, for tests and the bench's offline part (tests/e2e/test_mesh.py: the same boxes as the processes
on the same frames; commands/bench_offline.py: every configuration on the same frames, timed per stage). Timing
(walls, stage seconds) is real but not the mesh's; the boxes do not depend on it in sync mode.

An offline run may process every k-th sweep only (run_chain's `select`): the sweeps between only extend sync's sweep
history (as they would in a mesh that keeps up), and the coordinator plans for the next processed sweep
(frame_period_ns).
"""
from __future__ import annotations

import collections
import time
from typing import Callable, Iterator, Optional

from mmbev.coordinator.coordination import mandatory_first_decode
from mmbev.coordinator.step import CoordinatorStage
from mmbev.core.sensors import CameraFrame, EgoState, LidarSweep
from mmbev.mesh import counters, decoders
from mmbev.mesh.detectors import load_detector
from mmbev.stages.camera.step import CameraEncoder
from mmbev.stages.fusion.step import FusionHead
from mmbev.stages.lidar.step import LidarEncoder
from mmbev.stages.sync.step import SyncStage
from mmbev.transport import messages, topics


class _Feed:
    """A camera topic as SyncStage's intake polls it: decoded frames in arrival (stamp) order."""

    def __init__(self):
        self.items: collections.deque = collections.deque()

    def poll(self):
        return self.items.popleft() if self.items else None


def _wire(topic: str, encoded: messages.Encoded):
    """What a subscriber of `topic` gets for this encoded message: its topic's decoder's output."""
    decode = decoders.decoder(topic)
    if decode is None:
        return messages.decode_message(encoded.header, encoded.payload)
    return decode(encoded.header, encoded.payload)


class InProcessChain:
    """step(sweep, meta) per LiDAR sweep -> that frame's detections (as the coordinator receives them) or None;
    camera frames and ego states are fed before the sweeps they precede (feed)."""

    def __init__(self, cfg, rig, detectors: Optional[dict] = None, frame_period_ns: Optional[int] = None):
        """detectors: {service: Detector or None} (default: each stage's own, loaded as the services load it).
        frame_period_ns: the time between processed frames the coordinator plans for (default one LiDAR period:
        every sweep a frame). With pipeline.mandatory_first (the lane off), the fusion head's mandatory set of the
        last frame is kept in `last_mandatory`; the plan the last bundle ran under (moved into its ego frame) in
        `last_plan`."""
        if cfg.pipeline.mode != "sync":
            raise ValueError(f"the in-process chain runs the sync baseline's order; pipeline.mode is "
                             f"{cfg.pipeline.mode!r}")
        self.cfg, self.rig = cfg, rig
        self.counter = counters.FrameCounter("chain")
        det = detectors if detectors is not None else {
            s: load_detector(cfg, s) for s in ("lidar_encoder", "camera_encoder", "fusion_head")}
        self.cam_feeds = {ch: _Feed() for ch in rig.cameras}
        self.sync = SyncStage(rig, self.cam_feeds, self.counter)
        self.lidar = LidarEncoder(rig, det["lidar_encoder"], self.counter)
        cam_det = det["camera_encoder"]
        self.camera = (CameraEncoder(cfg, rig, cam_det, self.counter)
                       if cam_det is None or cam_det.uses_camera else None)
        self.last_plan: Optional[dict] = None
        self.last_mandatory: Optional[messages.Detections] = None
        send = self._mandatory if mandatory_first_decode(cfg) else None
        self.head = FusionHead(cfg, rig, det["fusion_head"], self.counter, send_mandatory=send)
        self.coordinator = CoordinatorStage(cfg, self.counter)
        if frame_period_ns is not None:
            self.coordinator.period_ns = int(frame_period_ns)
        self.coordinator.set_rig(cfg, rig)
        self.frames = 0

    def _mandatory(self, det: messages.Detections) -> None:
        self.last_mandatory = _wire("detections/mandatory", messages.encode_detections(det))

    def feed(self, msg, meta: dict) -> None:
        """A camera frame or an ego state, through the wire as ingest publishes it."""
        if isinstance(msg, CameraFrame):
            topic = topics.camera_topic(msg.channel).name
            enc = messages.encode_camera_frame(msg, self.cfg.pipeline.image_encoding, meta=meta)
            self.cam_feeds[msg.channel].items.append(_wire(topic, enc))
        elif isinstance(msg, EgoState):
            self.coordinator.add_egos([_wire("sensor/ego", messages.encode_ego_state(msg, meta))])

    def skip(self, sweep: LidarSweep, meta: dict) -> None:
        """A sweep that is not a frame of this run: into sync's sweep history (the next frames' earlier sweeps), and
        the camera frames up to it into sync's camera buffer."""
        received = _wire(topics.lidar_topic().name, messages.encode_lidar_sweep(sweep, meta))
        if not self.sync.sweeps.push(received):
            self.counter.count("out_of_order_sweep", f"sweep stamp {sweep.stamp_ns} not after the previous one")
        self.sync.intake.fill_until(received.stamp_ns)

    def step(self, sweep: LidarSweep, meta: dict) -> Optional[messages.Detections]:
        """One LiDAR sweep through sync, both encoders, the fusion head and the coordinator (its plan offered to
        sync for the next bundle)."""
        cfg, pc = self.cfg, self.cfg.pipeline
        enc = messages.encode_lidar_sweep(sweep, meta)
        received = _wire(topics.lidar_topic().name, enc)
        header = messages.decode_header(enc.header)
        t_start = time.time_ns()
        use_plan = self.sync.push(received)
        if use_plan is None:
            return None
        bundle_msg = self.sync.bundle(received, header["m"], bool(header["ok"]), use_plan, pc, [t_start, t_start, 0],
                                      t_start)
        bundle = _wire("bundle", messages.encode_message(bundle_msg))
        self.last_plan, self.last_mandatory = bundle.meta.get("plan"), None
        now = time.time_ns()
        lf = _wire("feature/lidar", messages.encode_message(self.lidar.encode(bundle, cfg, [now, now, 0])))
        if self.camera is not None:
            cf = self.camera.encode(bundle, cfg, [now, now, 0])
            if cf is not None:
                self.head.cameras.add(_wire("feature/camera", messages.encode_message(cf)))
        det = self.head.fuse(lf, cfg, 0.0, [time.time_ns(), time.time_ns(), 0])
        if det is None:
            return None
        det = _wire("detections", messages.encode_detections(det))
        _, plan = self.coordinator.step(det, cfg, None)
        if plan is not None:
            self.sync.offer_plan(_wire("plan", messages.encode_message(plan)).meta)
        self.frames += 1
        return det


def run_chain(chain: InProcessChain, stream: Iterator,
              select: Optional[Callable[[LidarSweep], bool]] = None) -> Iterator[messages.Detections]:
    """Every frame's detections of a (msg, exposure_wall_ns, extra meta) stream (stages.ingest.Replay's), in order.
    A sweep is stepped once every message up to its stamp + pipeline.slop_s has been fed: the camera frames a bundle
    may take, as the sync baseline has them (its FIFOs hold everything the source sent while it worked).
    select(sweep): whether a sweep is a frame (default: every one); the others only extend the history (skip)."""
    slop_ns = int(chain.cfg.pipeline.slop_s * 1e9)
    pending: collections.deque = collections.deque()  # sweeps waiting for the cameras of their window

    def advance(sweep, meta):
        if select is None or select(sweep):
            return chain.step(sweep, meta)
        chain.skip(sweep, meta)
        return None
    for msg, exposure, extra in stream:
        meta = {"exposure_wall_ns": int(exposure), "ingest_wall_ns": time.time_ns(), **extra}
        while pending and msg.stamp_ns > pending[0][0].stamp_ns + slop_ns:
            det = advance(*pending.popleft())
            if det is not None:
                yield det
        if isinstance(msg, LidarSweep):
            pending.append((msg, meta))
        else:
            chain.feed(msg, meta)
    while pending:
        det = advance(*pending.popleft())
        if det is not None:
            yield det
