"""The threat corridor over real Zenoh (issue 25): ingest plays the threat-stepout scene and the mandatory lane runs
alone beside it -- no fusion head, so no full frame ever exists. A child running out between parked cars becomes
safety-critical 14 m ahead, beyond the braking cone (10 m at the ego's 11 m/s): the lane, which decodes the
corridor every sweep, publishes it as mandatory on detections/mandatory by then, with its own velocity. Then the
corridor's live values (criticality.corridor_*, lane.corridor_revisit_steps), announced on config/update as the
control plane announces a PATCH, apply in the running lane: its corridor widens and is decoded whole every step,
then it is switched off."""
from __future__ import annotations

import os
import time

import numpy as np
import pytest

from mmbev.config.schema import load_config
from mmbev.coordinator.criticality import classify
from mmbev.core.geometry import quat_to_rotmat
from mmbev.mesh import decoders
from mmbev.mesh.processes import free_port
from mmbev.sim.world import World
from mmbev.transport import topics
from mmbev.transport.messages import Message
from mmbev.transport.runtime import Node
from service_procs import Proc

SCENARIO, SEED, DURATION_S, RATE = "threat-stepout", 0, 4.5, 0.5
pytestmark = pytest.mark.slow


def _first_threat(world, cfg):
    """(stamp, instance id) of the first pedestrian that is safety-critical outside the braking cone, on the
    20 Hz sweep clock."""
    for stamp in range(world.start_ns, world.start_ns + int(DURATION_S * 1e9), 50_000_000):
        ego = world.ego_state(stamp)
        boxes = [b for b in world.boxes_at(stamp) if b.class_name == "pedestrian"]
        r = quat_to_rotmat(ego.pose.rotation)
        pos = ((np.array([b.center for b in boxes]) - ego.pose.translation) @ r)[:, :2]
        v_rel = (np.column_stack([np.array([b.velocity for b in boxes]) - ego.velocity[:2],
                                  np.zeros(len(boxes))]) @ r)[:, :2]
        crit = classify(pos, v_rel, [b.class_name for b in boxes], ego.speed, cfg.criticality)
        hit = np.flatnonzero(crit.safety_critical & ~crit.geometry_critical & (np.hypot(*pos.T) < 30))
        if len(hit):
            return stamp, boxes[hit[0]].instance_id
    raise AssertionError("the scene holds no pedestrian threat outside the cone")


def test_a_threat_no_full_frame_saw_is_published_by_the_lane_as_mandatory(tmp_path):
    cfg = load_config(environ={})
    world = World(SCENARIO, SEED)
    t_crit, inst = _first_threat(world, cfg)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, MMBEV_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1", MMBEV_METRICS__BASE_PORT="0",
               MMBEV_LANE__OPTIONAL_NICE="0", MMBEV_LANE__REALTIME_PRIORITY="0",
               MMBEV_SIM__CACHE_DIR=os.environ.get("MMBEV_TEST_CACHE") or str(tmp_path / "cache"))
    env.pop("MMBEV_ZENOH_LISTEN", None)
    router = Proc(["-m", "mmbev.transport.router", "--listen", endpoint], env)
    procs = [router]
    try:
        router.wait_line("mmbev router listening", 30)
        with Node("coordinator", connect=[endpoint], handle_signals=False) as node:  # a listener (none runs)
            mand = node.subscriber(topics.topic("detections/mandatory"), queue="fifo", depth=400,
                                   decoder=decoders.decode_detections)
            full = node.subscriber(topics.topic("detections"), queue="fifo", depth=50)
            procs.append(Proc(["-m", "mmbev.cli", "service", "mandatory_lane"], env))
            ingest = Proc(["-m", "mmbev.cli", "service", "ingest", "--source", f"sim:{SCENARIO}", "--seed",
                           str(SEED), "--duration", str(DURATION_S), "--rate", str(RATE),
                           "--wait-for", "mandatory_lane", "--linger-s", "2"], env)
            procs.append(ingest)
            got, deadline = [], time.monotonic() + 240
            while time.monotonic() < deadline:  # until the child's moment has passed
                m = mand.recv(timeout=0.5)
                if m is not None:
                    got.append(m)
                    if m.stamp_ns > t_crit + 500_000_000:
                        break
            updates = node.publisher(topics.topic("config/update"))
            wide = cfg.model_copy(deep=True)
            wide.criticality.corridor_motorized_lateral_mps = 4.0
            wide.criticality.corridor_vulnerable_lateral_mps = 4.0
            wide.lane.corridor_revisit_steps = 1
            off = wide.model_copy(deep=True)
            off.criticality.corridor_enabled = False
            phases = []
            for version, c in ((2, wide), (3, off)):
                meta = {"version": version, "store": "test", "config": c.model_dump(mode="json")}
                updates.put(Message("config_update", time.time_ns(), "", meta=meta))
                after, deadline = [], time.monotonic() + 20
                while time.monotonic() < deadline and len(after) < 4:
                    m = mand.recv(timeout=0.5)
                    if m is not None:
                        after.append(m)
                phases.append(after)
            ingest.wait_line("source finished", 240, anywhere=True)
            assert full.poll() is None, "no full frame runs in this mesh"
    finally:
        for p in reversed(procs):
            p.stop(timeout=10, strict=False)
    # the live values: two steps on, the corridor is whole every step (both ends of the grid) and as wide as
    # R_coll + 4 m/s x tau_motorized; then it is gone
    wide_rows = [np.asarray(m.meta["corridor"], float) for m in phases[0][2:]]
    half = cfg.criticality.collision_radius_m + 4.0 * cfg.criticality.tau_motorized_s + cfg.roi.cone_margin_m
    assert wide_rows and all(np.isclose(r[:, 3].max() / 2, half, atol=0.05) for r in wide_rows), wide_rows
    assert all((r[:, 0] - r[:, 2] / 2).min() < -40 and (r[:, 0] + r[:, 2] / 2).max() > 40 for r in wide_rows)
    assert all(not m.meta["corridor"] for m in phases[1][2:]), [m.meta["corridor"] for m in phases[1]]
    lane = [m for m in got if m.meta.get("lane") == "mandatory"]
    assert len(lane) >= 10, [p.drain()[-10:] for p in procs]
    assert all(m.meta.get("full_frame_stamp_ns", 0) == 0 for m in lane)  # it never followed a full frame
    assert all(m.meta.get("corridor") for m in lane)  # the corridor was decoded on every sweep
    # by the instant the child is safety-critical (and in the 0.3 s after: the lane's own velocity needs a
    # second sweep), the lane published it as mandatory, where it is, with a velocity towards the path
    near = []
    for m in lane:
        if not t_crit - 300_000_000 <= m.stamp_ns <= t_crit + 300_000_000:
            continue
        truth = next(b for b in world.boxes_at(m.stamp_ns) if b.instance_id == inst)
        near += [(m.stamp_ns, b) for b in m.boxes if b.class_name == "pedestrian"
                 and np.hypot(*(np.asarray(b.center[:2]) - truth.center[:2])) <= cfg.eval.match_distance_m]
    assert near, f"no lane output held the child near {(t_crit - world.start_ns) * 1e-9:.2f} s"
    _, box = near[-1]
    assert box.track_id == -1  # no full frame holds it
    truth_v = next(b for b in world.boxes_at(near[-1][0]) if b.instance_id == inst).velocity
    assert np.dot(np.nan_to_num(box.velocity[:2]), truth_v[:2]) > 0  # its own velocity, the right way
