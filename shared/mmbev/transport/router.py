"""The rendezvous router of the one-host layout: `python -m mmbev.transport.router [--listen tcp/127.0.0.1:PORT]`.

Services are peers (configs/zenoh/workstation.json5) that connect only here; the router's gossip introduces them to
each other and they then talk peer to peer. The supervisor starts this first; `--config orin` runs the Orin router
that laptop clients connect to (TLS with mutual authentication and access control: its certificate folder is
MMBEV_ZENOH_CERTS). Runs until SIGTERM/SIGINT, then closes its session. It publishes a heartbeat (status/router)
from its own session, so `mmbev up`'s stall watch sees a hung router and restarts it.
"""
from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import os
import time

import zenoh

from mmbev.transport import messages, topics
from mmbev.transport.runtime import TopicPublisher, _endpoints, declare_prime_sink, shared_memory_on, zenoh_config


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mmbev.transport.router", description=__doc__)
    parser.add_argument("--config", default="workstation",
                        help="zenoh profile or json5 path; for a peer profile the router listens where peers connect")
    parser.add_argument("--listen", default=None, help="comma-separated endpoints (default: from the profile)")
    parser.add_argument("--robot", default=topics.DEFAULT_ROBOT, help="robot id of its heartbeat's key")
    parser.add_argument("--heartbeat-s", type=float, default=0.5,
                        help="publish status/router this often (watchdog.heartbeat_s; 0: never)")
    args = parser.parse_args(argv)
    cfg = zenoh_config(args.config)
    listen = _endpoints(args.listen)
    if listen is None:
        mode = json.loads(cfg.get_json("mode") or '"peer"')
        # A peer profile names the rendezvous in connect/endpoints: that is where this router must listen.
        listen = json.loads(cfg.get_json("listen/endpoints" if mode == "router" else "connect/endpoints"))
    cfg.insert_json5("mode", '"router"')
    cfg.insert_json5("listen/endpoints", json.dumps(listen))
    cfg.insert_json5("connect/endpoints", "[]")
    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    with zenoh.open(cfg) as session:
        # the services of this host set up their shared-memory pools against it as they start (runtime.PRIME_BYTES)
        sink = declare_prime_sink(session) if shared_memory_on(cfg) else None  # noqa: F841 (kept while it runs)
        print(f"mmbev router listening on {', '.join(listen)}", flush=True)
        beat = TopicPublisher(session, topics.topic("status/router"), args.robot) if args.heartbeat_s > 0 else None
        period = args.heartbeat_s if beat is not None else 0.5
        while not stop.wait(period):
            if beat is not None:  # a heartbeat from its own session: silent when the router is hung or stopped
                beat.put(messages.Message("status", time.time_ns(), "router",
                                          meta={"service": "router", "pid": os.getpid(), "counters": {}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
