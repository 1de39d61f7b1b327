"""The fault suite's CI share (the whole table is `mmbev faults`): the default MM-BEV mesh on a looping scene, with
hot spares ready, has its LiDAR encoder stopped (SIGSTOP, the way a hung process looks) and then killed. The stall
watch must see the silent stage by its heartbeat and replace it, the spares must take over, nothing else may go
down, the mandatory lane must go on publishing throughout and full detections must come back after each fault.
Events and counts only: no wall-clock thresholds."""
from __future__ import annotations

import threading

import pytest

from mmbev.mesh.faults import FaultInjector
from mmbev.mesh.processes import free_port
from mmbev.mesh.run import UpOptions, run_up

pytestmark = pytest.mark.slow


def test_a_stopped_then_killed_stage_is_replaced_by_its_spare_and_nothing_else_goes_down(scene_cache, tmp_path,
                                                                                         monkeypatch):
    monkeypatch.setenv("MMBEV_SIM__CACHE_DIR", scene_cache)
    monkeypatch.setenv("MMBEV_WATCHDOG__STANDBY", "[lidar_encoder]")
    monkeypatch.setenv("MMBEV_WATCHDOG__STANDBY_DELAY_S", "0")  # the spare loads while the mesh starts
    until, box = threading.Event(), {}

    def on_run(handle):
        # window_s: one fresh-clone run under load (the killed process reloading its model beside the new spare's
        # load, the planner over budget) first showed the spare's own work 10.5 s after the kill; recovery is what
        # this checks, so the window leaves room for it
        inj = FaultInjector(handle, [("lidar_encoder", "stop"), ("lidar_encoder", "kill")], stop_s=4.0,
                            window_s=16.0, warmup_s=240.0, baseline_s=4.0)
        box["inj"] = inj
        threading.Thread(target=lambda: (inj.done.wait(), until.set()), daemon=True).start()
        inj.start()

    summary = run_up(UpOptions(source="sim:urban", seed=11, duration_s=4.0, frames_path=str(tmp_path / "frames.jsonl"),
                               port=free_port(), log_dir=str(tmp_path / "logs"), loop=0, drain_timeout_s=30.0),
                     until=until, on_run=on_run)
    inj = box["inj"]
    assert not inj.notes or len(inj.results) == 2, inj.notes
    stop, kill = inj.results
    assert stop.restarted_by == "watchdog", (stop, summary["stalls"])
    assert any(s["service"] == "lidar_encoder" and "no status" in s["reason"] for s in summary["stalls"])
    assert kill.restarted_by == "supervisor"
    for r in (stop, kill):
        assert r.others_exited == [], r
        assert r.full_resume_s is not None and r.own_resume_s is not None, r  # its own work reached detections
    # the lane did not wait for the stopped stage: it published while the encoder was held
    assert stop.lane_during and stop.lane_during > 0, stop
    assert summary["standby_takeovers"]["lidar_encoder"] >= 1, summary["standby_takeovers"]
    assert summary["restarts"]["lidar_encoder"] == 2 and sum(summary["restarts"].values()) == 2, summary["restarts"]

