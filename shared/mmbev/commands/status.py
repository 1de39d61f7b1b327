"""`mmbev status`: which services hold a liveliness token now, and each one's latest status record."""
from __future__ import annotations

import json

HELP = "list the services alive on the Zenoh network and their counters"


def add_arguments(p) -> None:
    p.add_argument("--connect", default=None, help="endpoint of the router (default tcp/127.0.0.1:<router_port>)")
    p.add_argument("--robot", default="ego")
    p.add_argument("--timeout", type=float, default=1.0)
    p.add_argument("--json", action="store_true")


def run(args) -> int:
    from mmbev.config.schema import load_config
    from mmbev.transport import topics
    from mmbev.transport.runtime import collect_alive, open_session
    cfg = load_config()
    connect = args.connect or f"tcp/127.0.0.1:{cfg.transport.router_port}"
    from mmbev.transport import messages
    with open_session(cfg.transport.zenoh_profile, connect=[connect]) as session:
        alive = collect_alive(session, args.robot, timeout=args.timeout)
        status = {}
        for service in sorted(alive):
            t = topics.status_topic(service)
            for reply in session.get(t.key(args.robot), timeout=args.timeout):
                if reply.ok is None:
                    continue
                s = reply.ok
                try:
                    msg = messages.decode_message(s.attachment.to_bytes() if s.attachment else b"",
                                                  s.payload.to_bytes(), "status")
                    status[service] = msg.meta
                except messages.DecodeError:
                    pass
    if args.json:
        print(json.dumps({"alive": sorted(alive), "status": status}, indent=2))
    else:
        for service in topics.SERVICES:
            mark = "alive" if service in alive else "-"
            counters = status.get(service, {}).get("counters", {})
            print(f"{service:<16} {mark:<6} {json.dumps(counters)}")
    return 0 if alive else 1
