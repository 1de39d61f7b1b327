"""The async pacer (mmbev.stages.sync.step.Pacer) on a fake clock: freshest-wins release, and just in time."""
import pytest

from mmbev.stages.sync import step as sync_stage
from mmbev.stages.sync.step import Pacer


class FakeTopic:
    def __init__(self):
        self.queue = []

    def poll(self):
        return self.queue.pop(0) if self.queue else None

    def answer(self, frame):
        self.queue.append({"m": {"frame": frame}})


@pytest.fixture
def clock(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(sync_stage.time, "monotonic", lambda: now[0])
    return now


def run_pipeline(pacer, topics, clock, enc_s, fus_s, sweep_s=0.05, until_s=6.0):
    """A pipeline with fixed stage times: encoders enc_s after a bundle leaves, fusion fus_s once the features and
    the previous frame's output are in. Sweeps arrive every sweep_s; ready() is asked at each. Returns, per frame,
    (sent, features in, fusion start, fusion done)."""
    frames, events, t_end, fusion_free = {}, [], clock[0] + until_s, clock[0]
    frame = 0
    while clock[0] < t_end:
        for when, topic, f in sorted(e for e in events if e[0] <= clock[0]):
            topics[topic].answer(f)
        events = [e for e in events if e[0] > clock[0]]
        if pacer.ready(timeout_s=5.0):
            feats = clock[0] + enc_s
            start = max(feats, fusion_free)
            fusion_free = start + fus_s
            frames[frame] = (clock[0], feats, start, fusion_free)
            events += [(feats, "lidar", frame), (feats, "camera", frame), (fusion_free, "fusion", frame)]
            pacer.sent(frame, camera_planned=True)
            frame += 1
        clock[0] += sweep_s
    return frames


@pytest.mark.parametrize("jit", [False, True])
def test_just_in_time_keeps_the_rate_and_takes_the_queue_out_of_the_fusion_head(clock, jit):
    topics = {k: FakeTopic() for k in ("lidar", "camera", "fusion")}
    pacer = Pacer(topics, jit=jit, lead_s=0.025)
    frames = run_pipeline(pacer, topics, clock, enc_s=0.10, fus_s=0.30)
    steady = [frames[f] for f in sorted(frames)[5:-2]]
    queue = sum(start - feats for _, feats, start, _ in steady) / len(steady)
    period = (steady[-1][0] - steady[0][0]) / (len(steady) - 1)
    if jit:
        assert queue < 0.01 and pacer.held_jit > 0
        assert period < 0.30 + 0.05  # the fusion head idles less than a sweep period per frame
    else:
        assert queue > 0.1 and pacer.held_jit == 0  # features of N+1 wait for N's fusion (0.3 - 0.1 s, less a sweep)
        assert period == pytest.approx(0.30, abs=0.03)


def test_just_in_time_never_waits_when_the_encoders_are_the_slower_stage(clock):
    topics = {k: FakeTopic() for k in ("lidar", "camera", "fusion")}
    pacer = Pacer(topics, jit=True)
    run_pipeline(pacer, topics, clock, enc_s=0.25, fus_s=0.15)
    assert pacer.held_jit == 0
    enc, fus = pacer.timings()
    assert enc == pytest.approx(0.25, abs=0.05) and fus == pytest.approx(0.15, abs=0.05)


def test_lockstep_is_never_just_in_time(clock):
    pacer = Pacer({k: FakeTopic() for k in ("lidar", "camera", "fusion")}, strict=True, jit=True)
    assert not pacer.jit


def test_the_first_bundle_is_awaited_like_any_other(clock):
    """No stage has answered yet: the sweeps after the first bundle are held until it is answered (they used to all
    leave at once, three frames competing for the CPU at start-up), and released after the timeout when a stage
    never answers (a LiDAR-only model's idle camera encoder)."""
    topics = {k: FakeTopic() for k in ("lidar", "camera", "fusion")}
    pacer = Pacer(topics, strict=True)
    assert pacer.ready(timeout_s=1.0)
    pacer.sent(0, camera_planned=True)
    clock[0] += 0.1
    assert not pacer.ready(timeout_s=1.0)
    topics["lidar"].answer(0)
    topics["fusion"].answer(0)
    clock[0] += 0.1
    assert not pacer.ready(timeout_s=1.0)  # the camera is awaited too
    clock[0] += 1.0
    assert pacer.ready(timeout_s=1.0)  # it never answered within the timeout
    pacer.sent(1, camera_planned=True)
    topics["lidar"].answer(1)
    topics["fusion"].answer(1)
    clock[0] += 0.1
    assert pacer.ready(timeout_s=1.0)  # a camera that never answered is not awaited after that


def test_lockstep_lets_a_lost_bundle_go_after_lost_s_not_the_whole_timeout(clock):
    topics = {k: FakeTopic() for k in ("lidar", "camera", "fusion")}
    pacer = Pacer(topics, strict=True)
    pacer.ready(timeout_s=5.0, lost_s=1.0)
    pacer.sent(0, camera_planned=False)
    clock[0] += 0.9
    assert not pacer.ready(timeout_s=5.0, lost_s=1.0)
    clock[0] += 0.2
    assert pacer.ready(timeout_s=5.0, lost_s=1.0)  # no LiDAR features for 1.1 s: lost
    assert pacer.lost == 1 and pacer.frame_lost == 0
    pacer.sent(1, camera_planned=False)
    topics["lidar"].answer(1)
    clock[0] += 2.0
    assert not pacer.ready(timeout_s=5.0, lost_s=1.0)  # encoded: the fusion head gets the whole timeout
    clock[0] += 3.1
    assert pacer.ready(timeout_s=5.0, lost_s=1.0) and pacer.lost == 1
