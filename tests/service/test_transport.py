"""Real processes on loopback with the workstation layout: a rendezvous router plus peer services.

Each test starts `python -m mmbev.transport.router` on a free port and worker processes (the script below) that
are peers connecting to it (MMBEV_ZENOH_CONNECT), so parallel runs never share ports. Every wait is bounded.
"""
from __future__ import annotations

import os
import textwrap
import time

import numpy as np
import pytest

from mmbev.transport import topics
from mmbev.mesh.processes import free_port
from mmbev.transport.runtime import Node
from service_procs import Proc


WORKER = textwrap.dedent('''
    import sys, time, numpy as np
    from mmbev.core.sensors import Box3D
    from mmbev.transport import topics
    from mmbev.transport.messages import Detections
    from mmbev.transport.runtime import Node

    role, service, count, period = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
    with Node(service) as node:
        if role == "publish":        # publish `count` numbered detections at `period`, then idle until SIGTERM
            out = node.publisher(topics.topic("detections"))
            print("ready", flush=True)
            for seq in range(count):
                box = Box3D("car", np.array([seq, 0.0, 0.0]), np.array([1.8, 4.5, 1.6]), 0.0, np.zeros(2))
                out.put(Detections(stamp_ns=seq, boxes=[box], meta={"seq": seq}))
                if node.wait(period):
                    break
            print("published", count, flush=True)
            while node.ok():
                node.wait(0.1)
        elif role == "publish_both":  # the same numbered detections on detections and detections/mandatory
            outs = [node.publisher(topics.topic(k)) for k in ("detections", "detections/mandatory")]
            print("ready", flush=True)
            for seq in range(count):
                for out in outs:
                    out.put(Detections(stamp_ns=seq, boxes=[], meta={"seq": seq}))
                if node.wait(period):
                    break
            print("published", count, flush=True)
            while node.ok():
                node.wait(0.1)
        elif role == "receive":      # print the seq of every detections message until SIGTERM
            sub = node.subscriber(topics.topic("detections"))
            print("ready", flush=True)
            while node.ok():
                det = sub.recv(timeout=0.1)
                if det is not None:
                    print("got", det.meta["seq"], flush=True)
        elif role == "idle":         # only the liveliness token
            print("ready", flush=True)
            while node.ok():
                node.wait(0.1)
    print("closed", flush=True)
''')


@pytest.fixture
def network(tmp_path, monkeypatch):
    """A router on a free port; yields a function that starts worker processes attached to it."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    env = dict(os.environ, MMBEV_ZENOH_CONNECT=endpoint, PYTHONUNBUFFERED="1")
    monkeypatch.setenv("MMBEV_ZENOH_CONNECT", endpoint)  # for Nodes opened inside the test process
    worker = tmp_path / "worker.py"
    worker.write_text(WORKER)
    procs = []
    router = Proc(["-m", "mmbev.transport.router", "--listen", endpoint], env)
    procs.append(router)
    router.wait_line("mmbev router listening", 15)

    def start(role, service, count=0, period=0.0):
        p = Proc([str(worker), role, service, str(count), str(period)], env)
        procs.append(p)
        p.wait_line("ready", 20)
        return p
    yield start
    for p in reversed(procs):
        if p.popen.poll() is None:
            p.popen.kill()
            p.popen.wait(timeout=5)


def test_pub_sub_between_processes(network):
    receiver = network("receive", "fusion_head")
    network("publish", "coordinator", count=60, period=0.02)
    seqs = [int(receiver.wait_line("got", 10).split()[1])]
    while len(seqs) < 10:
        seqs.append(int(receiver.wait_line("got", 5).split()[1]))
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert receiver.stop() == 0


def test_late_joiner_gets_latest_value(network):
    publisher = network("publish", "coordinator", count=3, period=0.01)
    publisher.wait_line("published", 10)
    # This test process joins after the last put and asks for the latest value.
    with Node("control", handle_signals=False) as node:
        latest = None
        deadline = time.monotonic() + 10
        while latest is None and time.monotonic() < deadline:  # discovery through the router takes a moment
            latest = node.get_latest(topics.topic("detections"), timeout=0.5)
        assert latest is not None, "no latest-value reply within 10 s"
        assert latest.meta["seq"] == 2 and latest.boxes[0].class_name == "car"
    assert publisher.stop() == 0


def test_liveliness_shows_killed_process_vanish(network):
    victim = network("idle", "sync")
    network("idle", "ingest")
    with Node("control", handle_signals=False) as node:
        watcher = node.watch_alive()
        assert watcher.wait_for(lambda alive: {"sync", "ingest", "control"} <= alive, 10), watcher.alive
        assert {"sync", "ingest"} <= node.alive_services(timeout=1.0)
        victim.popen.kill()  # SIGKILL: no chance to undeclare, the transport closing must reveal it
        victim.popen.wait(timeout=5)
        assert watcher.wait_for(lambda alive: "sync" not in alive, 5), watcher.alive
        assert "ingest" in watcher.alive


def test_ring_channel_slow_consumer_sees_newest(network):
    with Node("fusion_head", handle_signals=False) as node:
        sub = node.subscriber(topics.topic("detections"))  # table: latest-only, ring of one
        assert sub.queue == "latest"
        publisher = network("publish", "coordinator", count=40, period=0.01)
        first = sub.recv(timeout=10)
        assert first is not None
        publisher.wait_line("published", 10)  # everything is sent while this consumer sleeps on it
        time.sleep(0.3)
        newest = sub.recv(timeout=2)
        assert newest is not None and newest.meta["seq"] == 39
        assert newest.meta["seq"] - first.meta["seq"] > 1  # the ones in between were skipped, not queued
        assert sub.poll() is None  # nothing old is waiting behind it
        assert sub.received < 40 or sub.skipped > 0
        assert publisher.stop(timeout=15) == 0  # shutdown speed is test_sigterm_exits_cleanly_and_fast's subject


def test_a_full_fifo_of_a_drop_topic_never_stops_the_other_topics_of_the_link(network):
    """A FIFO nobody drains, on a DROP topic, drops its oldest: waiting for room would block zenoh's reader for the
    whole link, and every other topic from that peer would stop arriving (the sync stall: its camera queues full
    while it waited for a LiDAR sweep stuck behind them)."""
    with Node("fusion_head", handle_signals=False) as node:
        newest = node.subscriber(topics.topic("detections"))  # latest value
        undrained = node.subscriber(topics.topic("detections/mandatory"), queue="fifo", depth=2)
        assert topics.topic("detections/mandatory").congestion == "drop"
        publisher = network("publish_both", "coordinator", count=300, period=0.005)
        publisher.wait_line("published", 20)
        last = None
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (last is None or last.meta["seq"] < 299):
            got = newest.recv(timeout=0.5)
            last = got or last
        assert last is not None and last.meta["seq"] == 299, "the latest-value topic stopped behind the full FIFO"
        kept = [m.meta["seq"] for m in iter(undrained.poll, None)]
        assert len(kept) == 2 and kept == sorted(kept) and kept[-1] == 299  # the newest two, in order
        assert undrained.skipped >= 290
        assert publisher.stop(timeout=15) == 0


def test_sigterm_exits_cleanly_and_fast(network):
    receiver = network("receive", "lidar_encoder")
    publisher = network("publish", "coordinator", count=1000, period=0.01)
    receiver.wait_line("got", 10)
    for proc in (receiver, publisher):
        t0 = time.monotonic()
        assert proc.stop(timeout=5) == 0
        elapsed = time.monotonic() - t0
        assert "closed" in proc.drain(), proc.seen[-5:]
        assert elapsed < 5


def test_ingest_loops_a_source_with_monotonic_stamps(network, scene_source):
    """`ingest --loop 2` plays the scene twice; the second pass is stamped after the first (clocks stay monotonic,
    so sync and the trackers see time go on) and carries the same data."""
    with Node("sync", handle_signals=False) as node:
        sweeps = node.subscriber(topics.lidar_topic(), queue="fifo", depth=200)
        env = dict(os.environ, PYTHONUNBUFFERED="1", MMBEV_METRICS__BASE_PORT="0")
        ingest = Proc(["-m", "mmbev.cli", "service", "ingest", "--source", f"nuscenes:{scene_source.dataroot}",
                       "--duration", "0.45", "--rate", "2", "--loop", "2", "--wait-for", "", "--linger-s", "2"], env)
        try:
            ingest.wait_line("source finished", 180, anywhere=True)
            got = []
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                sweep = sweeps.recv(timeout=0.5)
                if sweep is None and got:
                    break
                if sweep is not None:
                    got.append(sweep)
        finally:
            ingest.stop(timeout=10, strict=False)
    stamps = [s.stamp_ns for s in got]
    assert len(stamps) >= 8 and len(stamps) % 2 == 0, stamps
    assert all(b > a for a, b in zip(stamps, stamps[1:])), "a later pass went back in time"
    half = len(got) // 2
    first, second = got[:half], got[half:]
    assert second[0].stamp_ns - first[-1].stamp_ns >= 50_000_000  # a period between the passes
    for a, b in zip(first, second):
        assert b.stamp_ns - a.stamp_ns == second[0].stamp_ns - first[0].stamp_ns  # one shift for the whole pass
        assert np.array_equal(a.points, b.points)
