"""A service sets up its shared-memory pool before it says it is alive, not inside its first big message.

Zenoh sets a session's pool up the first time it sends a payload through it, and writes the whole pool then (256 MiB
in the workstation profile): 0.2-0.3 s on an idle 2-core VM, 0.8 s for sync's first bundle while the whole mesh
started, which stalled sync's loop and lost bundle 0. Node.announce() of a service that publishes
bulk payloads now sends one payload to a peer's prime sink first. Real processes on loopback: the rendezvous router (its sink is the only peer here) and this test's nodes.
The pool's pages show in this process's RssShmem, so the test sees where the pool was set up, without timing.
"""
from __future__ import annotations

import json
import os
import sys
import time

import pytest

from mmbev.mesh.processes import free_port
from mmbev.transport import runtime, topics
from service_procs import Proc, shmem_kb

POOL_KB = json.loads(runtime.zenoh_config("workstation").get_json(
    "transport/shared_memory/transport_optimization/pool_size")) // 1024




@pytest.fixture
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = Proc(["-m", "mmbev.transport.router", "--listen", endpoint], dict(os.environ, PYTHONUNBUFFERED="1"))
    try:
        proc.wait_line("mmbev router listening", 30)
        yield endpoint
    finally:
        proc.stop(strict=False)


def _grown_kb(before: int, at_least: int, within_s: float = 10.0) -> int:
    """RssShmem growth since `before`, waited for up to within_s (zenoh may finish the pool in the background)."""
    deadline = time.monotonic() + within_s
    while (grown := shmem_kb() - before) < at_least and time.monotonic() < deadline:
        time.sleep(0.05)
    return grown


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RssShmem is Linux's")
def test_a_bulk_publisher_sets_up_its_shared_memory_pool_when_it_announces_itself(router):
    assert topics.publishes_bulk("sync")
    before = shmem_kb()
    with runtime.Node("sync", connect=[router], handle_signals=False, announce=False) as node:
        assert node.shared_memory, "the workstation profile sends big payloads through shared memory"
        time.sleep(0.5)
        opened = shmem_kb() - before
        assert opened < 8 * 1024, f"{opened} kB of shared memory before anything was sent"
        node.announce()
        assert node.shm_prime_s is not None, "no peer to prime against: the router's prime sink is missing"
        # the whole pool is written when it is set up: that is the cost announce() takes out of the first message
        primed = _grown_kb(before, int(0.9 * POOL_KB))
    assert primed > 0.9 * POOL_KB, f"announce() touched {primed} kB of a {POOL_KB} kB pool: it was not set up"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RssShmem is Linux's")
def test_a_service_of_small_messages_makes_no_pool(router):
    """The coordinator publishes plans and status only: no pool, so none is primed (256 MiB saved per service)."""
    assert not topics.publishes_bulk("coordinator")
    before = shmem_kb()
    with runtime.Node("coordinator", connect=[router], handle_signals=False) as node:
        assert node.shared_memory and node.shm_prime_s is None
        grown = _grown_kb(before, 8 * 1024, within_s=1.0)
    assert grown < 8 * 1024, f"the coordinator mapped {grown} kB of shared memory"


def test_without_shared_memory_nothing_is_primed_and_announce_does_not_wait(router):
    with runtime.Node("sync", connect=[router], handle_signals=False, shared_memory=False) as node:
        assert not node.shared_memory and node.shm_prime_s is None


def test_priming_with_no_peer_on_the_host_gives_up_after_its_wait():
    with runtime.open_session("workstation", listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[]) as session:
        assert runtime.prime_shared_memory(session, "ego", wait_s=0.2) is None
