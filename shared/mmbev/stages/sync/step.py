"""What sync does with each sweep (services/sync runs it): the LiDAR sweep buffer, ego-motion compensation of the
previous sweeps into the current frame (stages.sync.bundle), and the bundle of the sweep with the nearest frame of
every planned camera inside the slop window — never blocking on a late camera.

The coordinator's latest plan decides the bundle: its sweep count, its cameras (ROI cameras only on ROI frames, all
on keyframes), its slop window (from ego speed and minimum TTC, when pipeline.roi is on), each bounded by the live
pipeline.sweeps and pipeline.slop_s. The plan rides in the bundle meta ("plan"), its LiDAR ROIs moved into the
bundle's own ego frame. A keyframe plan is never skipped: when several plans arrived since the last bundle, a
pending keyframe plan goes first. And it runs once: the bundles after it run under the ROI plan it carries ("then")
until a newer plan arrives.

async mode: the freshest sweep wins (ring of one); a bundle leaves as soon as its sweep arrives (paced, see Pacer).
lockstep mode (the live dense baseline, the paper's synchronous pipeline): one frame in the whole pipeline at a time,
and whenever the fusion head has answered it, the next bundle is built from the newest sweep (stale ones skipped).
sync mode (the baseline): every sweep queued FIFO and bundled in order, one bundle in flight through the whole
pipeline at a time (the next leaves when the fusion head has answered the last), so a slow pipeline backs up.
"""
from __future__ import annotations

import time
from collections import OrderedDict
from typing import Optional

import numpy as np

from mmbev.coordinator.coordination import parse_plan, plan_for_bundle, pose_matrix
from mmbev.core.health import InputHealth
from mmbev.stages.sync.bundle import CameraBuffer, SweepBuffer, assemble_bundle
from mmbev.transport import messages
from mmbev.transport.records import FrameRecord

LOCKSTEP_TIMEOUT_S = 5.0  # lockstep: a frame the fusion head never answers (lost, crashed stage) releases the next


WINDOW_WAIT_S = 0.1  # sync baseline: beyond slop_s, how long a bundle waits for its window's camera frames


class CameraIntake:
    """Moves camera frames from their subscribers into a CameraBuffer up to a stamp; a frame newer than the stamp
    stays held for the next bundle (so the FIFO order of the sync baseline is kept)."""

    def __init__(self, subscribers: dict, keep: int):
        self.subs = subscribers
        self.buffer = CameraBuffer(keep)  # frames kept per camera
        self._held: dict = {}

    def complete(self, channels) -> bool:
        """Whether each of `channels` has delivered a frame past the window (held): its window is all in."""
        return all(ch in self._held for ch in channels if ch in self.subs)

    def await_window(self, channels, stamp_ns: int, timeout_s: float) -> bool:
        """Fill up to stamp_ns until every channel's window is complete or timeout_s passed (a camera that stopped,
        the end of the source); whether it was complete."""
        deadline = time.monotonic() + timeout_s
        while not self.complete(channels) and time.monotonic() < deadline:
            time.sleep(0.005)
            self.fill_until(stamp_ns)
        return self.complete(channels)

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
    frames). Each stage is awaited from the first bundle on (ingest streams only once every stage is up), but one that
    has not answered within the timeout, or has been silent for ACTIVE_S, is not (a LiDAR-only model or a dead encoder
    must not stall the LiDAR); the camera only when the frame asks for it; and pace_timeout_s bounds every wait.

    Just in time (jit, pipeline.pace_jit): when the encoders are faster than the fusion head, bundle N+1's features
    would wait in the fusion head's queue for frame N to finish, ageing there. So N+1 leaves only once frame N's
    fusion, started when both its features and frame N-1's output were in, is predicted to end within the
    encoders' time (medians of the last JIT_HISTORY frames as this pacer saw the topics), less lead_s (half a sweep
    period: a bundle can only leave when a sweep arrives). Fresher inputs, but a frame can lose up to a sweep period
    to those release points. overlap (pipeline.pace_overlap) is the share of the encoders' time that may run
    beside frame N's fusion: 1 releases N+1 so its features arrive as N ends; 0 releases it when N's fusion is
    predicted to end (lockstep's admission, without waiting for N's output to come back). On a CPU with no idle
    core, overlapping stages only slows both, so MM-BEV admits at 0."""

    ACTIVE_S = 3.0
    JIT_HISTORY = 9
    JIT_MIN_SAMPLES = 3

    TOPICS = (("lidar", "feature/lidar"), ("camera", "feature/camera"), ("fusion", "detections"))

    def __init__(self, subscribers: dict, strict: bool = False, jit: bool = False, lead_s: float = 0.025,
                 overlap: float = 1.0, counter=None):
        """subscribers: {"lidar", "camera", "fusion"} -> poll() of the decoded headers of the feature/lidar,
        feature/camera and detections topics (the frame id is all that is needed). strict (lockstep mode): the
        next bundle waits for the fusion head to answer this one, not the one before (one frame in the whole
        pipeline at a time). jit, lead_s: see the class doc (async only)."""
        self.strict = strict
        self.jit = bool(jit) and not strict
        self.lead_s = float(lead_s)
        self.overlap = min(1.0, max(0.0, float(overlap)))
        self._subs = subscribers
        self._last = {name: -1 for name in self._subs}  # newest frame each stage answered
        self._seen = {name: -1e9 for name in self._subs}  # when
        self._first_sent: Optional[float] = None  # when the first bundle left
        self._at: dict = {name: OrderedDict() for name in self._subs}  # frame -> when its answer was first seen
        self._sent_at: OrderedDict = OrderedDict()  # frame -> when its bundle left
        self.frame = None
        self._since = 0.0
        self._need_camera = False
        self.held_jit = 0  # sweeps held back only by the just-in-time rule
        self.lost = 0  # bundles the LiDAR encoder never answered within ready's lost_s
        self.frame_lost: Optional[int] = None  # the newest of them
        self.counter = counter  # a FrameCounter: lost bundles are counted (and the first logged) there too

    def _drain(self) -> None:
        for name, sub in self._subs.items():
            for h in iter(sub.poll, None):
                now = time.monotonic()
                self._seen[name] = now
                f = int(h.get("m", {}).get("frame", -1))
                self._last[name] = max(self._last[name], f)
                at = self._at[name]
                if f not in at:
                    at[f] = now
                    while len(at) > 4 * self.JIT_HISTORY:
                        at.popitem(last=False)

    def _active(self, name: str, first_wait_s: float, timeout_s: float) -> bool:
        """Whether a stage is awaited: it answered within ACTIVE_S, or it has never answered and the first bundle
        left less than a grace ago. Ingest streams only once every stage is up, so the LiDAR encoder and the fusion
        head owe an answer from the first bundle on (grace first_wait_s + ACTIVE_S + timeout_s; without this the
        first sweeps all left at once, 3 frames in 150 ms competing for the CPU with e2e 0.9-1.6 s); the camera
        encoder for first_wait_s (a LiDAR-only model's may never answer)."""
        now = time.monotonic()
        if self._seen[name] < 0 and self._first_sent is not None:
            grace = first_wait_s + (0.0 if name == "camera" else self.ACTIVE_S + timeout_s)
            return now - self._first_sent < grace
        return now - self._seen[name] < self.ACTIVE_S

    def sent(self, frame: int, camera_planned: bool) -> None:
        self._drain()
        self.frame, self._since = frame, time.monotonic()
        if self._first_sent is None:
            self._first_sent = self._since
        self._need_camera = camera_planned
        self._sent_at[frame] = self._since
        while len(self._sent_at) > 4 * self.JIT_HISTORY:
            self._sent_at.popitem(last=False)

    def _features_at(self, f: int) -> Optional[float]:
        """When frame f's features were all in (the camera's only where it answered f)."""
        lidar = self._at.get("lidar", {}).get(f)
        if lidar is None:
            return None
        camera = self._at.get("camera", {}).get(f)
        return lidar if camera is None else max(lidar, camera)

    def timings(self) -> Optional[tuple]:
        """(encoders, fusion) seconds, medians over the recent frames seen whole; None until enough were."""
        enc, fus = [], []
        fusion_at = self._at.get("fusion", {})
        for f, sent in list(self._sent_at.items())[-self.JIT_HISTORY - 1:]:
            feats = self._features_at(f)
            if feats is None:
                continue
            enc.append(feats - sent)
            done = fusion_at.get(f)
            if done is not None:  # its fusion began when its features and the previous frame's output were in
                start = max(feats, fusion_at.get(f - 1, feats))
                fus.append(done - start)
        if len(enc) < self.JIT_MIN_SAMPLES or len(fus) < self.JIT_MIN_SAMPLES:
            return None
        return float(np.median(enc)), float(np.median(fus))

    def _jit_wait(self) -> bool:
        """True while frame N's fusion is predicted to outlast the next bundle's encoders by more than lead_s."""
        f = self.frame
        feats = self._features_at(f)
        t = self.timings()
        if feats is None or t is None or "fusion" not in self._at:
            return False
        enc_s, fus_s = t
        start = max(feats, self._at["fusion"].get(f - 1, feats))
        return time.monotonic() < start + fus_s - self.overlap * enc_s - self.lead_s

    def ready(self, timeout_s: float, lost_s: Optional[float] = None) -> bool:
        """Whether the next bundle may leave. timeout_s bounds the wait for the current frame; lost_s (lockstep only,
        shorter): a bundle the LiDAR encoder has not answered by then was lost on the way (a DROP topic under a
        starved CPU can lose one, at start-up mostly) and is not waited for further (counted in `lost`)."""
        if self.frame is None:
            return True
        self._drain()
        lost_s = lost_s if self.strict else None
        first_wait_s = min(timeout_s, lost_s) if lost_s else timeout_s
        f = self.frame
        if lost_s and self._last["lidar"] < f and time.monotonic() - self._since > lost_s:
            self.lost, self.frame_lost = self.lost + 1, f
            if self.counter is not None:
                self.counter.count("lost_bundle", f"frame {f}: no LiDAR features within {lost_s:g} s (lost on "
                                                  f"the way): the next bundle goes")
            self.frame = None
            return True
        active = lambda name: self._active(name, first_wait_s, timeout_s)  # noqa: E731
        done = ((self._last["lidar"] >= f or not active("lidar"))
                and (self._last["camera"] >= f or not self._need_camera or not active("camera"))
                and (self._last["fusion"] >= f - (0 if self.strict else 1) or not active("fusion")))
        timed_out = time.monotonic() - self._since > timeout_s
        if done and self.jit and not timed_out and active("fusion") and self._jit_wait():
            self.held_jit += 1
            return False
        if done or timed_out:
            self.frame = None
            return True
        return False


class SyncStage:
    """Sweeps in, bundles out; plans offered as they arrive (offer_plan), a keyframe plan kept until it applies."""

    def __init__(self, rig, cam_subs: dict, counter, await_cameras: bool = False):
        """await_cameras (the sync baseline's service): a bundle waits until the camera frames of its window have
        arrived (at most slop_s + WINDOW_WAIT_S), so the first one is not built before its cameras are published."""
        self.rig, self.counter = rig, counter
        self.await_cameras = await_cameras
        self.lidar_cal = rig["LIDAR_TOP"]
        self.intake = CameraIntake(cam_subs, keep=8)
        self.sweeps = SweepBuffer(capacity=20)
        self.plan_meta: dict = {}
        self.pending_key: dict = {}  # a keyframe plan not yet applied
        self.frame = 0
        self.last_camera_planned = False  # whether the last bundle asked the camera encoder for work

    def offer_plan(self, meta) -> None:
        if valid_plan(meta, self.counter):
            if "then" in meta and not (meta.get("keyframe") and valid_plan(meta["then"], self.counter)):
                meta = {k: v for k, v in meta.items() if k != "then"}  # counted by valid_plan; the keyframe stays
            self.plan_meta = meta
            if meta.get("keyframe"):
                self.pending_key = meta

    def push(self, sweep) -> Optional[dict]:
        """The sweep into the buffer; the plan this bundle would run under (None: out of order, dropped).
        A keyframe plan runs once: the bundles after it, until a newer plan arrives, run under the ROI plan it
        carries ("then", the same instant's ROIs), not the full pass again."""
        use_plan = self.pending_key or self.plan_meta
        self.pending_key = {}
        if use_plan.get("keyframe") and use_plan.get("then") and \
                self.plan_meta.get("plan_id") == use_plan.get("plan_id"):
            self.plan_meta = use_plan["then"]
        if not self.sweeps.push(sweep):
            self.counter.count("out_of_order_sweep", f"sweep stamp {sweep.stamp_ns} not after the previous one")
            return None
        return use_plan

    def hold(self, use_plan: dict) -> None:
        """The pacer held this sweep back: a keyframe plan waits for the next bundle that goes out."""
        if use_plan.get("keyframe"):
            self.pending_key = use_plan
        self.counter.count("paced_sweeps", "async: sweeps arriving while both encoders are busy only refill the "
                                           "sweep buffer (freshest-wins at the source)")

    def bundle(self, sweep, meta_in: dict, valid: bool, use_plan: dict, pc, walls: list,
               t_start: int) -> messages.Message:
        """The bundle of `sweep` under `use_plan` (pc: the live pipeline section)."""
        frame = self.frame
        # pipeline.sweeps and pipeline.slop_s (live) bound what a plan asks for: a PATCH shows in the next bundle
        n_sweeps = min(int(use_plan.get("sweeps", pc.sweeps)), pc.sweeps)
        wanted = [c for c in use_plan.get("cameras", self.rig.cameras) if c in self.rig.cameras]
        slop_s = min(float(use_plan.get("slop_s", pc.slop_s)), pc.slop_s) if pc.roi and use_plan else pc.slop_s
        self.intake.fill_until(sweep.stamp_ns + int(slop_s * 1e9))
        if self.await_cameras and not self.intake.await_window(wanted, sweep.stamp_ns + int(slop_s * 1e9),
                                                               slop_s + WINDOW_WAIT_S):
            self.counter.count("camera_window_incomplete", f"frame {frame}: a camera sent nothing past the window "
                                                           f"within {slop_s + WINDOW_WAIT_S:.2f} s")
        far_sweeps = min(int(use_plan.get("far_sweeps", n_sweeps)), pc.sweeps)  # range-split sweeps (planner)
        bundle = assemble_bundle(frame, self.sweeps, self.intake.buffer, self.lidar_cal, n_sweeps, wanted, slop_s,
                                 far_sweeps, float(use_plan.get("far_range_m", 0.0)))
        bundle_plan = plan_for_bundle(use_plan, pose_matrix(sweep.ego_pose.translation, sweep.ego_pose.rotation))
        arrays = {"points": bundle.points}
        for ch, f in bundle.cameras.items():
            arrays[f"jpeg/{ch}" if f.jpeg is not None else f"image/{ch}"] = f.jpeg if f.jpeg is not None else f.image
        walls[2] = time.time_ns()
        stage_walls = {"sync": walls}
        if isinstance(meta_in.get("ingest_wall_ns"), int):  # when ingest published the sweep
            stage_walls["ingest"] = [int(meta_in["ingest_wall_ns"])] * 3
        meta = FrameRecord.build(
            frame=frame, exposure_wall_ns=int(meta_in.get("exposure_wall_ns", sweep.stamp_ns)),
            keyframe=bool(sweep.is_key_frame), sample_index=sweep.sample_index,
            sample_token=meta_in.get("sample_token", ""),
            t=[float(v) for v in sweep.ego_pose.translation], q=[float(v) for v in sweep.ego_pose.rotation],
            sweeps=bundle.sweeps, far_sweeps=bundle.far_sweeps,
            cameras={ch: int(f.stamp_ns) for ch, f in bundle.cameras.items()},
            missing_cameras=list(bundle.missing_cameras),
            resolution=float((bundle_plan or {}).get("resolution_scale", 1.0)) / pc.image_reduce,
            plan=bundle_plan, slop_s=slop_s, bundle_wall_ns=walls[2],
            stage_s={"sync": (walls[2] - t_start) * 1e-9}, walls=stage_walls)
        if bundle.missing_cameras:
            self.counter.count("missing_camera", f"frame {frame}: no frame within {slop_s}s from "
                                                 f"{', '.join(bundle.missing_cameras)}")
        # the bundle's own flag is its LiDAR sweep's; a missing camera is the camera branch's concern (meta
        # missing_cameras: the camera encoder's features are the ones computed without it)
        health = InputHealth("sync")
        health.upstream(valid, meta_in, "the LiDAR sweep")
        if not health.valid:
            self.counter.count("invalid_input", f"frame {frame}: {health.summary()}")
        self.frame += 1
        self.last_camera_planned = bool(bundle.cameras) and not (bundle_plan or {}).get("lidar_only")
        return messages.Message("bundle", sweep.stamp_ns, str(frame), arrays, health.stamp(meta), valid=health.valid)


def valid_plan(meta, counter) -> bool:
    """A plan is used only when it parses (planner.Plan.from_dict's checks); a bad one is counted and dropped."""
    try:
        parse_plan(meta)
        return bool(meta)
    except ValueError as err:
        counter.count("bad_plan", str(err))
        return False


def await_plan(ok, plan_sub, frame: int, plan_meta: dict, counter, timeout_s: float = 2.0, beat=None):
    """Sync baseline with ROIs: wait (briefly) for the plan the coordinator makes from frame's detections.
    beat(): called while waiting (the status heartbeat the stall watch reads)."""
    deadline = time.monotonic() + timeout_s
    pending = {}
    while ok() and time.monotonic() < deadline:
        if beat is not None:
            beat()
        p = plan_sub.recv(timeout=0.1)
        if p is None or not valid_plan(p.meta, counter):
            continue
        plan_meta = p.meta
        if p.meta.get("keyframe"):
            pending = p.meta
        if int(p.meta.get("source_frame", -1)) >= frame:
            return plan_meta, pending
    counter.count("plan_timeout", f"no plan from frame {frame} within {timeout_s}s; the latest one is used")
    return plan_meta, pending


def await_frame(ok, det_sub, frame: int, counter, timeout_s: float = 10.0, resend=None,
                 resend_after_s: float = 3.0, beat=None) -> None:
    """Sync baseline: hold the next bundle until the fusion head has published this frame. resend: called once
    when nothing has come back after resend_after_s; beat(): called while waiting (status heartbeat)."""
    start = time.monotonic()
    deadline = start + timeout_s
    while ok() and time.monotonic() < deadline:
        if beat is not None:
            beat()
        if resend is not None and time.monotonic() - start > resend_after_s:
            resend()
            resend = None
        det = det_sub.recv(timeout=0.2)
        if det is not None and det.meta.get("frame", -1) >= frame:
            return
    if ok():
        counter.count("lockstep_timeout", f"no detections for frame {frame} within {timeout_s}s; moving on")
