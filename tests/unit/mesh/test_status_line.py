"""`mmbev up`'s one-line live status: frames, latencies, the lane's rate, live recall, the world clock's slip."""
import time
from types import SimpleNamespace

from mmbev.mesh.watch import live_status_line


def _recorder(n_frames, n_lane):
    now = time.time_ns()
    frames = [{"lidar_only": i % 4 == 0, "e2e_latency_s": 0.5 + 0.01 * i} for i in range(n_frames)]
    lane = [{"arrival_wall_ns": now - int(i * 0.1e9), "mandatory_latency_s": 0.08} for i in range(n_lane)]
    return SimpleNamespace(frames=frames, lane_records=lane)


def test_before_the_source_plays_it_says_what_it_waits_for():
    line = live_status_line(_recorder(0, 0), {}, 12.0)
    assert "starting" in line


def test_the_status_line_carries_every_figure():
    latest = {"ingest": {"messages": 900, "clock_slip_s": 2.5},
              "coordinator": {"live_recall": {"all": [40, 30], "geometry_critical": [10, 9],
                                              "safety_critical": [0, 0], "mandatory": [10, 9], "optional": [30, 21]}}}
    line = live_status_line(_recorder(20, 60), latest, 30.0)
    assert "full 20 frames (5 LiDAR-only)" in line
    assert "e2e 595/680 ms" in line  # p50 / p95 of 500..690 ms
    assert "mandatory 10.0 Hz 80/80 ms" in line
    assert "live recall all 30/40, geometry 9/10" in line and "safety" not in line  # no safety object yet
    assert "world clock slip 2.5 s" in line
