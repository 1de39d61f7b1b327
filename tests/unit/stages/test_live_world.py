"""The live sim source: streamed as it renders, the same messages a replay of its cached export gives, the cache
committed only when the whole scene was streamed, and a clock that slips (not late messages) when rendering falls
behind."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mmbev.config.schema import SimConfig
from mmbev.core.sensors import CameraFrame, EgoState, GroundTruth, LidarSweep
from mmbev.stages.ingest.replay import Replay
from mmbev.stages.ingest.sources import open_source

DURATION = 1.0


def _key(msg):
    return type(msg).__name__, getattr(msg, "channel", ""), int(msg.stamp_ns)


@pytest.mark.slow
def test_streamed_scene_equals_the_replay_of_the_cache_it_leaves(tmp_path):
    sim = SimConfig(render_workers=1)  # one spawned worker: the process pool itself is exercised
    src = open_source("sim:urban", 5, DURATION, str(tmp_path), sim=sim, stream=True)
    assert src.streaming and not src.dataroot.exists()
    assert all(src.rig[c].width == 400 and src.rig[c].height == 225 for c in src.rig.cameras)
    streamed = list(src.messages())
    assert src.dataroot.is_dir(), "a completed stream commits its export into the cache"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == [], "no partial export left"
    replayed = list(src.messages())  # the second pass replays the cache
    assert not src.streaming
    src.close()
    assert [_key(m) for m, _ in streamed] == [_key(m) for m, _ in replayed]
    kinds = {type(m) for m, _ in streamed}
    assert kinds == {EgoState, LidarSweep, GroundTruth, CameraFrame}
    tokens_s = [e["sample_token"] for m, e in streamed if "sample_token" in e]
    tokens_r = [e["sample_token"] for m, e in replayed if "sample_token" in e]
    assert tokens_s == tokens_r and len(tokens_s) >= 2
    for (a, _), (b, _) in zip(streamed, replayed):
        if isinstance(a, CameraFrame):
            assert a.jpeg == b.jpeg  # the cache keeps the streamed JPEG bit-exact
        elif isinstance(a, LidarSweep):
            np.testing.assert_array_equal(a.points, b.points)
        elif isinstance(a, GroundTruth):
            assert a.sample_token == b.sample_token
            def scored(t):
                return sorted((x.class_name, *np.round(x.center, 2), x.num_lidar_pts) for x in t.boxes
                              if x.num_lidar_pts)
            assert scored(a) == scored(b)
    # Ground truth only at keyframes, as the nuScenes export (and so the cached replay) has it.
    assert all(m.sample_index is not None for m, _ in streamed if isinstance(m, GroundTruth))


@pytest.mark.slow
def test_a_stream_stopped_early_leaves_no_cache(tmp_path):
    src = open_source("sim:urban", 6, DURATION, str(tmp_path), sim=SimConfig(render_workers=0), stream=True)
    gen = src.messages()
    for _ in range(20):
        next(gen)
    gen.close()
    src.close()
    assert not src.dataroot.exists()
    assert [p.name for p in tmp_path.iterdir() if not p.name.endswith(".world")] == []


class _SlowSource:
    """Messages 100 ms apart in sensor time that take 150 ms each to 'render' on a fake clock."""
    kind = "sim"

    def __init__(self, clock, streaming):
        self.clock, self.streaming = clock, streaming

    def messages(self, decode_images=False):
        for k in range(10):
            self.clock.now += 150_000_000
            yield EgoState(stamp_ns=1_000_000_000 + k * 100_000_000, pose=None, velocity=np.zeros(3), speed=0.0,
                           yaw_rate=0.0, acceleration=0.0), {}


def test_a_source_rendering_slower_than_real_time_slips_the_clock():
    clock = SimpleNamespace(now=0)
    replay = Replay(_SlowSource(clock, streaming=True), loop=1, clock=lambda: clock.now, lead_ns=0)
    out = [(msg.stamp_ns, exposure) for msg, exposure, _ in replay]
    # Each message is published when it is ready (never behind its instant by more than the tolerance) ...
    assert all(exp >= 150_000_000 * (i + 1) - replay.slip_tolerance_ns for i, (_, exp) in enumerate(out))
    # ... and the clock slipped 50 ms a message after the first.
    assert replay.slipped_s == pytest.approx(0.45, abs=1e-6)
    # A recorded (cached) source never slips: its lateness is the machine's, and is measured as such.
    clock.now = 0
    recorded = Replay(_SlowSource(clock, streaming=False), loop=1, clock=lambda: clock.now, lead_ns=0)
    list(recorded)
    assert recorded.slipped_s == 0.0


class _PosedSource(_SlowSource):
    def messages(self, decode_images=False):
        from mmbev.core.sensors import EgoPose
        for msg, extra in super().messages(decode_images):
            pose = EgoPose(msg.stamp_ns, np.zeros(3), np.array([1.0, 0, 0, 0]))
            yield EgoState(msg.stamp_ns, pose, msg.velocity, 0.0, 0.0, 0.0), extra


def test_a_restarted_replay_carries_on_after_the_meshs_newest_stamp():
    clock = SimpleNamespace(now=0)
    _SlowSource = _PosedSource  # noqa: N806 (messages with poses, which a shifted stamp moves too)
    fresh = [m.stamp_ns for m, _, _ in Replay(_SlowSource(clock, streaming=False), loop=2, clock=lambda: clock.now)]
    assert fresh[0] == 1_000_000_000 and fresh == sorted(fresh)  # a fresh mesh: the scene's own stamps
    restarted = Replay(_SlowSource(clock, streaming=False), loop=2, clock=lambda: clock.now)
    restarted.start_after(fresh[-1])  # the mesh already published detections up to the old process's last sweep
    stamps = [m.stamp_ns for m, _, _ in restarted]
    assert stamps[0] == fresh[-1] + 1_000_000_000 and stamps == sorted(stamps) and len(stamps) == len(fresh)
    assert [b - a for a, b in zip(stamps, stamps[1:])] == [b - a for a, b in zip(fresh, fresh[1:])]
    early = Replay(_SlowSource(clock, streaming=False), loop=1, clock=lambda: clock.now)
    early.start_after(0)  # an older stamp than the scene's: nothing to shift
    assert [m.stamp_ns for m, _, _ in early][0] == 1_000_000_000
