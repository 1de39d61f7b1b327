"""Process replay, one test per pipeline service (openpilot's process_replay): the real service process
(`python -m mmbev.cli service NAME`, real Zenoh on a router at 127.0.0.1:<free port>) fed the committed inputs of
tests/replay/data/ in lockstep (frame k's inputs, wait for its outputs, then frame k+1; chain.py says what each gets),
its outputs compared with tests/replay/refs/<service>.json (+ arrays) by harness.compare:

- arrays: np.allclose with atol 1e-4, rtol 1e-4 (BEV features, points); integer and byte arrays exactly;
- boxes: matched by centre (within 5 cm), then size, yaw, velocity, score, visibility, point count within
  atol/rtol 1e-4 and class, instance id (track id) and attribute exactly;
- metadata: strings, ints, bools, lists exactly, floats within rtol 1e-6;
- and the service's status record after the last frame: no replay input refused (decode_errors), no wait timed
  out (a counter named *timeout*), so a frame that only came through late is a failure too;
- excluded: the wall-clock fields harness.WALL_KEYS (exposure/ingest/bundle/output instants, walls, stage_s,
  latencies) and the header's publish stamp: they measure this run's machine.

Default config (learned detector, 1 torch thread). A deliberate change of behaviour regenerates the references:
`make replay-refs` (python -m tests.replay.regen). The ingest test needs no reference: it replays sensors.mcap
through the ingest service (source mcap:...) and compares what ingest publishes with the file itself.
"""
from __future__ import annotations

import os
import time

import numpy as np
import pytest

import chain
from harness import DATA, WALL_KEYS, compare
from mmbev.mesh.processes import free_port
from mmbev.transport import messages, runtime, topics
from service_procs import Proc

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sensors():
    return chain.load("sensors.mcap")


def test_sync(sensors):
    compare("sync", chain.run_sync(sensors))


@pytest.mark.parametrize("service", ["camera_encoder", "lidar_encoder"])
def test_encoder(service, sensors):
    compare(service, chain.run_encoder(service, chain.load("bundles.mcap"), sensors))


def test_fusion_head(sensors):
    compare("fusion_head", chain.run_fusion(chain.load("features.mcap"), sensors))


def test_coordinator(sensors):
    compare("coordinator", chain.run_coordinator(chain.load("detections.mcap"), sensors))


def test_mandatory_lane(sensors):
    compare("mandatory_lane", chain.run_lane(sensors, chain.load("detections.mcap")))


def _same_message(recorded: tuple, published: messages.Encoded) -> list:
    """What differs between a recorded sensor message and the one ingest published (wall fields aside)."""
    _, h, p = recorded
    a, b = messages.decode_message(h, p), messages.decode_message(published.header, published.payload)
    diffs = [f for f in ("message_type", "stamp_ns", "frame_id", "encoding", "valid")
             if getattr(a, f) != getattr(b, f)]
    meta = lambda m: {k: v for k, v in m.meta.items() if k not in WALL_KEYS}  # noqa: E731
    if meta(a) != meta(b):
        diffs.append(f"meta {meta(b)} != recorded {meta(a)}")
    if sorted(a.arrays) != sorted(b.arrays) or not all(np.array_equal(a.arrays[k], b.arrays[k]) for k in a.arrays):
        diffs.append("arrays")
    return diffs


def test_ingest_replays_a_recording_as_recorded(sensors):
    """`mmbev service ingest --source mcap:tests/replay/data/sensors.mcap`: every recorded sensor message is
    published once, on its topic, with its stamp, metadata (the sample token among it) and bytes, and the
    recorded rig on calibration."""
    names = [chain.LIDAR, *chain.CAMS, "sensor/ego", "truth"]
    want = {n: sorted((m for m in sensors if m[0] == n), key=lambda m: chain.stamp(m[1])) for n in names}
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, MMBEV_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1", MMBEV_METRICS__BASE_PORT="0")
    env.pop("MMBEV_ZENOH_LISTEN", None)
    router = Proc(["-m", "mmbev.transport.router", "--listen", endpoint], env)
    router.wait_line("mmbev router listening", 30)
    got = {n: [] for n in names + ["calibration"]}
    try:
        with runtime.Node("sync", robot="replay", connect=[endpoint], handle_signals=False) as node:
            subs = {n: runtime.TopicSubscriber(node.session, topics.topic(n), "replay", queue="fifo", depth=1024,
                                               decoder=lambda h, p: messages.Encoded(bytes(h), bytes(p)))
                    for n in got}
            node.announce()  # ingest --wait-for sync: it streams once this (subscribed) node is alive
            ingest = Proc(["-m", "mmbev.cli", "service", "ingest", "--robot", "replay", "--source",
                           f"mcap:{DATA / 'sensors.mcap'}", "--wait-for", "sync", "--linger-s", "0.5"], env)
            try:
                assert ingest.popen.wait(timeout=60) == 0, ingest.drain()[-20:]  # the source ends: it exits
                time.sleep(0.3)
                for n, s in subs.items():
                    got[n] += list(iter(s.poll, None))
            finally:
                ingest.stop(strict=False)
                for s in subs.values():
                    s.close()
    finally:
        router.stop(strict=False)
    for n in names:
        assert len(got[n]) == len(want[n]), (n, len(got[n]), len(want[n]), ingest.drain()[-10:])
        for r, e in zip(want[n], got[n]):
            assert not _same_message(r, e), (n, _same_message(r, e))
    assert len(got["calibration"]) == 1
    rig = lambda h: messages.decode_header(h)["m"]["rig"]  # noqa: E731
    assert rig(got["calibration"][0].header) == rig(chain.calibration(sensors)[0])
