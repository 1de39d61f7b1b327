"""CPU priorities with the mandatory lane on (resources.raise_priority / lower_priority): who asks for what, the
fallbacks when the OS refuses, and that niceness lowered after the session opened stays off the threads already
running (Linux keeps it per thread) — Zenoh's network threads must keep the normal priority."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from mmbev.mesh import resources
from mmbev.config.schema import load_config


def _fake_os(monkeypatch, allow_fifo: bool, allow_nice: bool):
    calls = []

    def sched(pid, policy, param):
        calls.append(("sched", policy, param.sched_priority))
        if not allow_fifo:
            raise PermissionError(1, "Operation not permitted")

    def setprio(which, who, value):
        calls.append(("nice", value))
        if not allow_nice:
            raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(os, "sched_setscheduler", sched, raising=False)
    monkeypatch.setattr(os, "setpriority", setprio)
    return calls


@pytest.mark.skipif(not hasattr(os, "SCHED_FIFO"), reason="POSIX scheduling policies only")
def test_lane_and_ingest_take_fifo_where_allowed_then_nice_then_normal(monkeypatch):
    cfg = load_config(environ={})
    calls = _fake_os(monkeypatch, allow_fifo=True, allow_nice=True)
    assert resources.raise_priority(cfg, "mandatory_lane") == "SCHED_FIFO 10"
    assert resources.raise_priority(cfg, "ingest") == "SCHED_FIFO 11"  # the sensor side, one above
    assert resources.raise_priority(cfg, "fusion_head") == "normal" and len(calls) == 2  # not asked at all
    calls = _fake_os(monkeypatch, allow_fifo=False, allow_nice=True)
    assert resources.raise_priority(cfg, "mandatory_lane") == "nice -10"
    calls = _fake_os(monkeypatch, allow_fifo=False, allow_nice=False)
    assert resources.raise_priority(cfg, "mandatory_lane") == "normal" and len(calls) == 2
    cfg.lane.realtime_priority = 0
    calls = _fake_os(monkeypatch, allow_fifo=True, allow_nice=True)
    assert resources.raise_priority(cfg, "mandatory_lane") == "normal" and calls == []
    cfg.lane.realtime_priority, cfg.lane.enabled = 10, False  # the baselines: nobody is raised
    assert resources.raise_priority(cfg, "mandatory_lane") == "normal" and calls == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is Linux behaviour")
def test_lowered_after_the_session_opened_the_running_threads_keep_their_priority():
    """A thread started first (Zenoh's, in a service) keeps nice 0; the compute thread and what it starts later
    run at lane.optional_nice. Run in a child process: nice cannot be raised back."""
    script = textwrap.dedent('''
        import os, threading, time
        from mmbev.mesh import resources
        from mmbev.config.schema import load_config
        def nice_of(tid):
            with open(f"/proc/self/task/{tid}/stat") as f:
                return int(f.read().rsplit(")", 1)[1].split()[16])
        ready, stop = threading.Event(), threading.Event()
        tids = {}
        def network():
            tids["net"] = threading.get_native_id(); ready.set(); stop.wait()
        threading.Thread(target=network, daemon=True).start(); ready.wait()
        level = resources.lower_priority(load_config(environ={}), "fusion_head")
        later = threading.Thread(target=lambda: (tids.__setitem__("later", threading.get_native_id()), stop.wait()),
                                 daemon=True)
        later.start(); time.sleep(0.1)
        print(level, nice_of(threading.get_native_id()), nice_of(tids["net"]), nice_of(tids["later"]))
        stop.set()
    ''')
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    level, main, net, later = map(int, out.stdout.split())
    base = os.getpriority(os.PRIO_PROCESS, 0)  # the child started at this test's own nice level
    assert level == main == later == min(base + 10, 19)
    assert net == base, "a thread already running (Zenoh's network threads) must keep the normal priority"
