"""sync: each LiDAR sweep (past sweeps compensated into it) bundled with the nearest image of every planned camera,
under the coordinator's latest plan (mmbev.stages.sync.step: async, lockstep and sync modes)."""
from __future__ import annotations

import time

from mmbev.mesh import decoders, servicekit
from mmbev.stages.sync.step import LOCKSTEP_TIMEOUT_S, Pacer, SyncStage, await_frame, await_plan
from mmbev.transport import topics


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def main(args, node=None) -> int:
    with servicekit.pipeline_stage("sync", args, node=node) as st:
        if st.rig is None:
            return 0
        n, pc, counter, mode = st.node, st.cfg.pipeline, st.counter, st.cfg.pipeline.mode
        lockstep = mode == "lockstep"
        sub = lambda name, **kw: decoders.subscriber(n, name, mode, backlog=pc.sync_backlog, **kw)  # noqa: E731
        lidar_sub, plan_sub = sub(topics.lidar_topic().name), sub("plan")
        cam_subs = {ch: sub(topics.camera_topic(ch).name) for ch in st.rig.cameras}
        det_sub = sub("detections") if mode == "sync" else None
        frame_ids = decoders.decode_frame_header  # all the pacer reads of what the later stages publish
        subs = {k: sub(t, decoder=frame_ids) for k, t in Pacer.TOPICS} if mode != "sync" else {}
        pacer = Pacer(subs, lockstep, pc.pace_jit, 0.5 / st.cfg.sim.lidar_hz, pc.pace_overlap, counter)
        stage, bundle_pub = SyncStage(st.rig, cam_subs, counter, mode == "sync"), n.publisher(topics.topic("bundle"), mode)
        every = [lidar_sub, *cam_subs.values(), plan_sub, *([det_sub] if det_sub else []), *subs.values()]
        beat = lambda: st.status.maybe_publish(counter.counts, every)  # noqa: E731
        n.announce()  # alive once subscribed: ingest starts streaming when every stage is alive
        while n.ok():
            beat()
            sweep = lidar_sub.recv(timeout=0.5)
            if sweep is None:
                continue
            walls = servicekit.stage_walls(lidar_sub, t_start := time.time_ns())
            pc = st.live.poll().pipeline  # slop and sweeps as of this frame
            for p in iter(plan_sub.poll, None):
                stage.offer_plan(p.meta)
            if (use_plan := stage.push(sweep)) is None:
                continue
            timeout = max(pc.pace_timeout_s, LOCKSTEP_TIMEOUT_S) if lockstep else pc.pace_timeout_s
            if subs and (pc.pace or lockstep) and not pacer.ready(timeout, lost_s=pc.pace_timeout_s):
                stage.hold(use_plan)
                continue
            frame = stage.frame
            bundle = stage.bundle(sweep, lidar_sub.last_header["m"], lidar_sub.valid, use_plan, pc, walls, t_start)
            bundle_pub.put(bundle)
            counter.count("bundles")
            pacer.sent(frame, camera_planned=stage.last_camera_planned)
            if mode == "sync":  # the first bundle goes again if nothing came back (a peer link up just after it)
                resend = lambda: (bundle_pub.put(bundle), counter.count("bundle_resent", "no detections for the first "  # noqa: E731
                                                                        "bundle yet; sent again"))
                await_frame(n.ok, det_sub, frame, counter, beat=beat, resend=resend if frame == 0 else None)
                if pc.roi:  # lockstep: the next bundle runs under the plan made from this frame's detections
                    stage.plan_meta, stage.pending_key = await_plan(n.ok, plan_sub, frame, stage.plan_meta, counter,
                                                                    beat=beat)
    return 0
