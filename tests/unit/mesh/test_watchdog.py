"""The watchdog's parts without processes: the heartbeat thread of StatusReporter (a fake node), the stall watch's
busy-loop rule and heartbeat gaps (a fake clock), the fault suite's figures and the soak's summary (instants in,
figures out)."""
from __future__ import annotations

import threading

import pytest

from mmbev.config.schema import Config, ConfigError, load_config
from mmbev.mesh.faults import analyse, report, status_line
from mmbev.mesh.heartbeat import StatusReporter
from mmbev.mesh.soak import per_minute, summarise
from mmbev.mesh.supervisor import StallWatch


class _Pub:
    def __init__(self):
        self.messages, self.cond = [], threading.Condition()

    def put(self, m):
        with self.cond:
            self.messages.append(m)
            self.cond.notify_all()


class _Node:
    def __init__(self):
        self.pub, self.stop_event = _Pub(), threading.Event()

    def publisher(self, _topic):
        return self.pub

    def ok(self):
        return not self.stop_event.is_set()


def test_the_heartbeat_goes_on_while_the_loop_is_busy_and_says_for_how_long():
    node = _Node()
    st = StatusReporter(node, "fusion_head", period_s=0.01)
    st.maybe_publish({"frames": 3})
    assert len(node.pub.messages) == 1  # the first status leaves at once
    # the loop now "computes" and never turns: the heartbeat keeps publishing, its loop age grows
    with node.pub.cond:
        assert node.pub.cond.wait_for(lambda: len(node.pub.messages) >= 6, timeout=30)
    ages = [m.meta["loop_age_s"] for m in node.pub.messages]
    assert ages == sorted(ages) and ages[-1] > ages[0]
    assert all(m.meta["counters"] == {"frames": 3} for m in node.pub.messages)
    st.maybe_publish({"frames": 4}, force=True)  # forced: out now, with the new counters and a fresh age
    assert node.pub.messages[-1].meta["counters"] == {"frames": 4}
    assert node.pub.messages[-1].meta["loop_age_s"] < ages[-1]
    node.stop_event.set()
    st._thread.join(timeout=30)
    assert not st._thread.is_alive(), "the heartbeat must end with the node"


def test_a_busy_loop_is_a_stall_a_slow_heartbeat_is_not_until_silent():
    w = StallWatch(silent_s=2.5, stuck_s=10.0, grace_s=1.0)
    seen = []
    for k in range(25):  # the heartbeat goes on every 0.5 s; the loop stopped turning at t = 1
        t = 0.5 * k
        w.observe("lidar_encoder", {"frames": 1}, 5, t, loop_age_s=max(0.0, t - 1.0))
        seen += [(t, name, reason) for name, reason in w.stalled(t)]
    (t, name, reason), = seen  # once, as soon as the loop age passed stuck_s
    assert t == 11.5 and name == "lidar_encoder" and "loop has not turned" in reason
    # silence: a process stopped as a whole; seen once silent_s has passed, not before
    w2 = StallWatch(silent_s=2.5, stuck_s=10.0, grace_s=1.0)
    for k in range(6):
        w2.observe("sync", {"bundles": k}, k, k * 0.5, loop_age_s=0.1)
    assert w2.stalled(2.5 + 2.4) == []
    (name, reason), = w2.stalled(2.5 + 2.6)
    assert name == "sync" and "no status" in reason
    assert w2.heartbeat_gaps()["sync"] == pytest.approx(0.5)


def test_watchdog_config_is_checked():
    assert Config().watchdog.silent_s >= 2 * Config().watchdog.heartbeat_s
    with pytest.raises(ConfigError, match="silent_s"):
        load_config(overrides={"watchdog": {"heartbeat_s": 2.0, "silent_s": 3.0}})


def test_fault_figures_from_arrival_instants():
    s = 1_000_000_000
    t0 = 100 * s
    full = [t0 - s // 2, t0 + s // 10, t0 + 3 * s, t0 + 3 * s + s // 2, t0 + 4 * s]  # a 2.9 s hole after the fault
    fused = [t0 - s // 2, t0 + 4 * s]
    lane = [t0 + k * s // 10 for k in range(0, 50)]  # 10 Hz throughout
    r = analyse("lidar_encoder", "kill", 5.0, t0, t0 + 5 * s, t0 + 1 * s, "supervisor", None, [], full, fused, lane,
                baseline_hz=2.0, status_said=["ok", "degraded: lidar_encoder: was alive, now gone"])
    assert r.recovery_at_s == 1.0 and r.full_resume_s == 2.0 and r.own_resume_s == 3.0
    assert r.full_gap_s == pytest.approx(2.9) and r.lane_gap_s == pytest.approx(0.1)
    assert (r.frames_expected, r.frames_out, r.frames_lost) == (10, 4, 6)
    assert r.lane_during == 11  # lane outputs from the fault to the recovery point (0.0 .. 1.0 s, both ends)
    none = analyse("router", "stop", 0.0, t0, t0 + 5 * s, None, "", None, [], [], [], None, 2.0, [])
    assert none.full_resume_s is None and none.own_resume_s is None and none.full_gap_s == 5.0 and none.lane_gap_s is None
    md = report([r, none], 2.0, 10.0, ["a note"], "# faults")
    assert "| lidar_encoder | kill | none | supervisor |" in md and "a note" in md
    assert status_line({"health": "degraded", "degraded_reasons": ["x"]}) == "degraded: x"
    assert status_line("unreachable (URLError)") == "unreachable (URLError)"


def test_soak_growth_and_drift():
    s = 1_000_000_000
    t0 = 0
    frames = [{"arrival_wall_ns": t0 + int(m * 60 * s + k * s), "e2e_latency_s": 0.4 + 0.01 * m}
              for m in range(10) for k in range(30)]
    lane = [{"arrival_wall_ns": t0 + int(m * 60 * s + k * s), "mandatory_latency_s": 0.05}
            for m in range(10) for k in range(30)]
    rows = per_minute(frames, lane, t0, 10)
    assert [r["frames"] for r in rows] == [30] * 10 and rows[0]["e2e_p95_ms"] == pytest.approx(400.0)
    samples = [{"t_s": 10.0 * i, "rss_mb": {"sync": 100.0 + (i >= 12) * 4.0}, "restarts": {"sync": 0}}
               for i in range(60)]
    out = summarise(samples, rows, warmup_s=120.0, edge_minutes=3)
    assert out["rss"]["sync"]["growth_pct"] == pytest.approx(0.0)  # the step happened before the warm-up ended
    samples[-1] = {"t_s": 600.0, "rss_mb": {"sync": 110.0}, "restarts": {"sync": 1}}
    out = summarise(samples, rows, warmup_s=120.0, edge_minutes=3)
    assert out["rss"]["sync"]["growth_pct"] == pytest.approx(100 * 6 / 104, abs=0.1) and out["rss"]["sync"]["restarted"]
    # one high last sample moves the endpoint figure, not the window median; the peak shows it
    assert out["rss"]["sync"]["median_growth_pct"] == pytest.approx(0.0) and out["rss"]["sync"]["late_peak_mb"] == 110.0
    samples = [{"t_s": 10.0 * i, "rss_mb": {"sync": 100.0 + (i % 2) * 10 + i * 0.1}, "restarts": {"sync": 0}}
               for i in range(120)]  # swings of 10 MB around a slow 1 MB-a-minute climb
    g = summarise(samples, rows, warmup_s=120.0, edge_minutes=3)["rss"]["sync"]
    assert 5 < g["median_growth_pct"] < 10 and 5 < g["peak_growth_pct"] < 10  # the climb, not the swings
    d = out["e2e_p95_drift"]
    assert d["early_p95_ms"] == pytest.approx(430.0) and d["late_p95_ms"] == pytest.approx(480.0)


def test_many_services_silent_at_once_is_the_transport_not_them():
    w = StallWatch(silent_s=2.5, stuck_s=10.0, grace_s=0.0, common_silent=3)
    names = ["sync", "lidar_encoder", "camera_encoder", "fusion_head"]
    for k in range(4):
        for n in names:
            w.observe(n, {"frames": k}, k, 0.5 * k)
    assert w.stalled(1.5 + 3.0) == []  # all four silent together: a router or link outage, nobody restarted
    assert [svc for _, svc in w.transport_silences] == [sorted(names)]
    for n in names[1:]:  # the link is back for three of them; one stays silent: that one is stalled
        w.observe(n, {"frames": 9}, 9, 5.0)
    (name, reason), = w.stalled(5.1)
    assert name == "sync" and "no status" in reason


def test_a_silent_stage_found_running_is_held_until_stuck_s_then_restarted():
    w = StallWatch(silent_s=2.5, stuck_s=10.0, grace_s=0.0)
    for k in range(3):
        w.observe("camera_encoder", {"frames": k}, k, 0.5 * k)
    (name, reason), = w.stalled(4.0)
    assert "no status" in reason and "kept running" not in reason
    w.hold("camera_encoder")  # the shell saw it runnable / using CPU: starved by a busy machine, not hung
    assert w.events == [] and w.stalled(5.0) == [] and w.stalled(11.0) == []
    (name, reason), = w.stalled(11.1)  # silent for stuck_s although running: restarted after all
    assert "kept running" in reason
    w2 = StallWatch(silent_s=2.5, stuck_s=10.0, grace_s=0.0)
    w2.observe("sync", {}, 0, 0.0)
    w2.observe("sync", {}, 0, 0.5)
    w2.stalled(3.1)
    w2.hold("sync")
    w2.observe("sync", {"bundles": 1}, 1, 6.0)  # its status came back: the hold ends, silence is judged at 2.5 s
    assert w2.stalled(8.0) == [] and w2.stalled(8.6) != []
