"""sync: LiDAR sweep buffer, ego-motion compensation of the previous sweeps into the current frame, and bundles of
each sweep with the nearest frame of every planned camera inside the slop window — never blocking on a late camera.

The coordinator's latest plan decides the bundle: its sweep count, its cameras (ROI cameras only on ROI frames, all
on keyframes), its slop window (from ego speed and minimum TTC, when pipeline.roi is on). The plan rides in the
bundle meta ("plan"), its LiDAR ROIs moved into the bundle's own ego frame. A keyframe plan is never skipped: when
several plans arrived since the last bundle, a pending keyframe plan goes first.

async mode: the freshest sweep wins (ring of one); a bundle leaves as soon as its sweep arrives (paced, see Pacer).
lockstep mode (the live dense baseline, the paper's synchronous pipeline): one frame in the whole pipeline at a time,
and whenever the fusion head has answered it, the next bundle is built from the newest sweep (stale ones skipped).
sync mode (the baseline): every sweep queued FIFO and bundled in order, one bundle in flight through the whole
pipeline at a time (the next leaves when the fusion head has answered the last), so a slow pipeline backs up.
"""
from __future__ import annotations

import dataclasses
import logging
import time


from mmbev import servicekit
from mmbev.health import InputHealth
from mmbev.coordination import parse_plan, plan_for_bundle, pose_matrix
from mmbev.sensors import CameraFrame
from mmbev.sync import CameraBuffer, SweepBuffer, assemble_bundle
from mmbev.transport import messages, topics

log = logging.getLogger("mmbev.sync")
LOCKSTEP_TIMEOUT_S = 5.0  # lockstep: a frame the fusion head never answers (lost, crashed stage) releases the next


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def _camera_decoder(header, payload):
    """Validate the header and keep the encoded image; decoding is the camera encoder's job."""
    m = messages.decode_message(header, payload, "camera_frame")
    data = m.arrays.get("jpeg" if m.encoding == "jpeg" else "image")
    if data is None:
        raise messages.DecodeError("shape", f"camera_frame without its {m.encoding} array")
    return CameraFrame(m.frame_id, m.stamp_ns, data if m.encoding == "raw" else None, None,
                       jpeg=data if m.encoding == "jpeg" else None)


class CameraIntake:
    """Moves camera frames from their subscribers into a CameraBuffer up to a stamp; a frame newer than the stamp
    stays held for the next bundle (so the FIFO order of the sync baseline is kept)."""

    def __init__(self, subscribers: dict, depth: int):
        self.subs = subscribers
        self.buffer = CameraBuffer(depth)
        self._held: dict = {}

    def fill_until(self, stamp_ns: int) -> None:
        for ch, sub in self.subs.items():
            while True:
                frame = self._held.pop(ch, None) or sub.poll()
                if frame is None:
                    break
                if frame.stamp_ns > stamp_ns:
                    self._held[ch] = frame
                    break
                self.buffer.push(frame)


class Pacer:
    """Freshest-wins at the source (async mode): after bundle N goes out, later sweeps only refill the sweep buffer
    until both encoders have published N's features and the fusion head has published frame N-1 (at most one frame
    in the encoders and one in the fusion head); then the next bundle is built from the newest sweep. Without it
    each stage grabs the newest input it sees: the faster encoder works on frames the slower one skips, the fusion
    head gets features of different frames and skips encoder output it has no time for (wasted work, LiDAR-only
    frames). A stage is awaited only once it has answered at all (the first bundles may go out before every
    subscriber is up), the camera only while its encoder is publishing (a LiDAR-only model or a dead encoder must
    not stall the LiDAR), and pace_timeout_s bounds every wait."""

    ACTIVE_S = 3.0

    def __init__(self, node, strict: bool = False):
        """strict (lockstep mode): the next bundle waits for the fusion head to answer this one, not the one before
        (one frame in the whole pipeline at a time)."""
        self.strict = strict
        header_only = lambda h, p: messages.decode_header(h)  # noqa: E731 -- the frame id is all that is needed
        self._subs = {name: node.subscriber(topics.topic(key), decoder=header_only)
                      for name, key in (("lidar", "feature/lidar"), ("camera", "feature/camera"),
                                        ("fusion", "detections"))}
        self._last = {name: -1 for name in self._subs}  # newest frame each stage answered
        self._seen = {name: -1e9 for name in self._subs}  # when
        self.frame = None
        self._since = 0.0
        self._need_camera = False

    def _drain(self) -> None:
        for name, sub in self._subs.items():
            for h in iter(sub.poll, None):
                self._seen[name] = time.monotonic()
                self._last[name] = max(self._last[name], int(h.get("m", {}).get("frame", -1)))

    def _active(self, name: str) -> bool:
        return time.monotonic() - self._seen[name] < self.ACTIVE_S

    def sent(self, frame: int, camera_planned: bool) -> None:
        self._drain()
        self.frame, self._since = frame, time.monotonic()
        self._need_camera = camera_planned

    def ready(self, timeout_s: float) -> bool:
        if self.frame is None:
            return True
        self._drain()
        f = self.frame
        done = ((self._last["lidar"] >= f or not self._active("lidar"))
                and (self._last["camera"] >= f or not self._need_camera or not self._active("camera"))
                and (self._last["fusion"] >= f - (0 if self.strict else 1) or not self._active("fusion")))
        if done or time.monotonic() - self._since > timeout_s:
            self.frame = None
            return True
        return False


def main(args) -> int:
    with servicekit.pipeline_stage("sync", args) as st:
        cfg, counter, _, node, live, status, rig = st
        if rig is None:
            return 0
        pc = cfg.pipeline
        sync_mode = pc.mode == "sync"
        lidar_cal = rig["LIDAR_TOP"]
        queue = {"queue": "fifo", "depth": pc.sync_backlog} if sync_mode else {}
        lidar_sub = node.subscriber(topics.lidar_topic(), **queue)
        cam_subs = {ch: node.subscriber(topics.camera_topic(ch), queue="fifo",
                                        depth=pc.sync_backlog if sync_mode else 16, decoder=_camera_decoder)
                    for ch in rig.cameras}
        plan_sub = node.subscriber(topics.topic("plan"), queue="fifo", depth=16)
        det_sub = node.subscriber(topics.topic("detections"), queue="fifo", depth=64) if sync_mode else None
        bundle_topic = topics.topic("bundle")
        if sync_mode:  # the baseline skips nothing: a full link must stall the sender, not drop the bundle
            bundle_topic = dataclasses.replace(bundle_topic, congestion="block")
        bundle_pub = node.publisher(bundle_topic)
        intake = CameraIntake(cam_subs, depth=8)
        sweeps = SweepBuffer(capacity=20)
        plan_meta: dict = {}
        pending_key: dict = {}  # a keyframe plan not yet applied
        lockstep = pc.mode == "lockstep"
        pacer = Pacer(node, strict=lockstep) if not sync_mode else None
        node.announce()  # alive once subscribed: ingest starts streaming when every stage is alive
        frame = 0
        while node.ok():
            status.maybe_publish(counter.counts, [lidar_sub, *cam_subs.values()])
            sweep = lidar_sub.recv(timeout=0.5)
            if sweep is None:
                continue
            t_start = time.time_ns()
            walls = servicekit.stage_walls(lidar_sub, t_start)
            pc = live.poll().pipeline  # slop and sweeps as of this frame
            meta_in = lidar_sub.last_header["m"]
            for p in iter(plan_sub.poll, None):
                if not _valid_plan(p.meta, counter):
                    continue
                plan_meta = p.meta
                if p.meta.get("keyframe"):
                    pending_key = p.meta
            use_plan = pending_key or plan_meta
            pending_key = {}
            if not sweeps.push(sweep):
                counter.count("out_of_order_sweep", f"sweep stamp {sweep.stamp_ns} not after the previous one")
                continue
            pace_timeout_s = max(pc.pace_timeout_s, LOCKSTEP_TIMEOUT_S) if lockstep else pc.pace_timeout_s
            if pacer is not None and (pc.pace or lockstep) and not pacer.ready(pace_timeout_s):
                if use_plan.get("keyframe"):  # a keyframe plan waits for the next bundle that goes out
                    pending_key = use_plan
                counter.count("paced_sweeps", "async: sweeps arriving while both encoders are busy only refill the "
                                              "sweep buffer (freshest-wins at the source)")
                continue
            # pipeline.sweeps and pipeline.slop_s (live) bound what a plan asks for: a PATCH shows in the next bundle
            n_sweeps = min(int(use_plan.get("sweeps", pc.sweeps)), pc.sweeps)
            wanted = [c for c in use_plan.get("cameras", rig.cameras) if c in rig.cameras]
            slop_s = min(float(use_plan.get("slop_s", pc.slop_s)), pc.slop_s) if pc.roi and use_plan else pc.slop_s
            slop_ns = int(slop_s * 1e9)
            intake.fill_until(sweep.stamp_ns + slop_ns)
            bundle = assemble_bundle(frame, sweeps, intake.buffer, lidar_cal, n_sweeps, wanted, slop_s)
            bundle_plan = plan_for_bundle(use_plan, pose_matrix(sweep.ego_pose.translation, sweep.ego_pose.rotation))
            arrays = {"points": bundle.points}
            for ch, f in bundle.cameras.items():
                arrays[f"jpeg/{ch}" if f.jpeg is not None else f"image/{ch}"] = f.jpeg if f.jpeg is not None else f.image
            meta = {
                "frame": frame, "exposure_wall_ns": int(meta_in.get("exposure_wall_ns", sweep.stamp_ns)),
                "keyframe": bool(sweep.is_key_frame), "sample_index": sweep.sample_index,
                "sample_token": meta_in.get("sample_token", ""),
                "t": [float(v) for v in sweep.ego_pose.translation], "q": [float(v) for v in sweep.ego_pose.rotation],
                "sweeps": bundle.sweeps, "cameras": {ch: int(f.stamp_ns) for ch, f in bundle.cameras.items()},
                "missing_cameras": list(bundle.missing_cameras),
                "resolution": float((bundle_plan or {}).get("resolution_scale", 1.0)) / pc.image_reduce,
                "plan": bundle_plan, "slop_s": slop_s,
                "bundle_wall_ns": time.time_ns(),
                "stage_s": {"sync": (time.time_ns() - t_start) * 1e-9},
            }
            walls[2] = meta["bundle_wall_ns"]
            meta["walls"] = {"sync": walls}
            if isinstance(meta_in.get("ingest_wall_ns"), int):  # when ingest published the sweep
                meta["walls"]["ingest"] = [int(meta_in["ingest_wall_ns"])] * 3
            if bundle.missing_cameras:
                counter.count("missing_camera", f"frame {frame}: no frame within {slop_s}s from "
                                                f"{', '.join(bundle.missing_cameras)}")
            # the bundle's own flag is its LiDAR sweep's; a missing camera is the camera branch's concern (meta
            # missing_cameras: the camera encoder's features are the ones computed without it)
            health = InputHealth("sync")
            health.upstream(lidar_sub.valid, meta_in, "the LiDAR sweep")
            if not health.valid:
                counter.count("invalid_input", f"frame {frame}: {health.summary()}")
            bundle_msg = messages.Message("bundle", sweep.stamp_ns, str(frame), arrays, health.stamp(meta),
                                          valid=health.valid)
            bundle_pub.put(bundle_msg)
            counter.count("bundles")
            if pacer is not None:
                pacer.sent(frame, camera_planned=bool(bundle.cameras) and not (bundle_plan or {}).get("lidar_only"))
            if sync_mode:
                # At start-up a peer link to an encoder may come up just after the first put, which is then lost:
                # the first bundle is sent again if nothing has come back after a few seconds.
                def resend(msg=bundle_msg):
                    bundle_pub.put(msg)
                    counter.count("bundle_resent", "lockstep: no detections for the first bundle yet; sent again")

                beat = lambda: status.maybe_publish(counter.counts, [lidar_sub])  # noqa: E731 -- alive while waiting
                _await_frame(node, det_sub, frame, counter, resend=resend if frame == 0 else None, beat=beat)
                if pc.roi:  # lockstep: the next bundle runs under the plan made from this frame's detections
                    plan_meta, pending_key = _await_plan(node, plan_sub, frame, plan_meta, counter, beat=beat)
            frame += 1
    return 0


def _valid_plan(meta, counter) -> bool:
    """A plan is used only when it parses (planner.Plan.from_dict's checks); a bad one is counted and dropped."""
    try:
        parse_plan(meta)
        return bool(meta)
    except ValueError as err:
        counter.count("bad_plan", str(err))
        return False


def _await_plan(node, plan_sub, frame: int, plan_meta: dict, counter, timeout_s: float = 2.0, beat=None):
    """Sync baseline with ROIs: wait (briefly) for the plan the coordinator makes from frame's detections.
    beat(): called while waiting (the status heartbeat the stall watch reads)."""
    deadline = time.monotonic() + timeout_s
    pending = {}
    while node.ok() and time.monotonic() < deadline:
        if beat is not None:
            beat()
        p = plan_sub.recv(timeout=0.1)
        if p is None or not _valid_plan(p.meta, counter):
            continue
        plan_meta = p.meta
        if p.meta.get("keyframe"):
            pending = p.meta
        if int(p.meta.get("source_frame", -1)) >= frame:
            return plan_meta, pending
    counter.count("plan_timeout", f"no plan from frame {frame} within {timeout_s}s; the latest one is used")
    return plan_meta, pending


def _await_frame(node, det_sub, frame: int, counter, timeout_s: float = 10.0, resend=None,
                 resend_after_s: float = 3.0, beat=None) -> None:
    """Sync baseline: hold the next bundle until the fusion head has published this frame. resend: called once
    when nothing has come back after resend_after_s; beat(): called while waiting (status heartbeat)."""
    start = time.monotonic()
    deadline = start + timeout_s
    while node.ok() and time.monotonic() < deadline:
        if beat is not None:
            beat()
        if resend is not None and time.monotonic() - start > resend_after_s:
            resend()
            resend = None
        det = det_sub.recv(timeout=0.2)
        if det is not None and det.meta.get("frame", -1) >= frame:
            return
    if node.ok():
        counter.count("lockstep_timeout", f"no detections for frame {frame} within {timeout_s}s; moving on")
