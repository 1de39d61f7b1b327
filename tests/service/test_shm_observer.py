"""The supervisor's own session must not map the SHM pools of the services it watches.

Zenoh keeps a peer's shared-memory pool mapped in every process that received a buffer from it, for the life of
that process. The supervisor outlives the services of many runs (a bench, a soak), so with SHM on its memory and
/dev/shm grew by a pool (256 MiB) per publisher per run, until a 72-run bench was OOM-killed. Real processes on
loopback: a publisher with the workstation profile (SHM on) puts 1 MiB payloads; the observer session takes them
over TCP, and a control session with SHM on shows the measurement sees the mapping.
"""
from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import pytest

from mmbev.mesh.processes import free_port

from mmbev.mesh.watch import observer_session
from mmbev.transport.runtime import open_session
from service_procs import shmem_kb

PUBLISHER = textwrap.dedent('''
    import sys, time, numpy as np
    from mmbev.transport.runtime import open_session
    with open_session("workstation", listen=[sys.argv[1]]) as s:
        pub = s.declare_publisher("mmbev/test/shm")
        payload = np.random.default_rng(0).bytes(1 << 20)
        print("ready", flush=True)
        while True:
            pub.put(payload)
            time.sleep(0.05)
''')




def _receive(session, n: int = 10, timeout_s: float = 20.0) -> int:
    got = []
    sub = session.declare_subscriber("mmbev/test/shm", lambda s: got.append(len(s.payload.to_bytes())))
    deadline = time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < deadline:
        time.sleep(0.05)
    sub.undeclare()
    return len(got)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RssShmem is Linux's")
def test_observer_session_takes_no_shm_pool():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, endpoint], stdout=subprocess.PIPE, text=True)
    try:
        assert pub.stdout.readline().strip() == "ready"
        before = shmem_kb()
        with observer_session("workstation", endpoint) as s:
            assert _receive(s) >= 10
        observer_growth = shmem_kb() - before
        with open_session("workstation", connect=[endpoint]) as s:  # the control: SHM on, as the services have it
            assert _receive(s) >= 10
        control_growth = shmem_kb() - before - observer_growth
    finally:
        pub.kill()
        pub.wait()
    assert control_growth > 32 * 1024, f"a session with SHM on mapped only {control_growth} kB: nothing measured"
    assert observer_growth < 8 * 1024, f"the observer session mapped {observer_growth} kB of SHM"
