"""`mmbev view`: join a running mesh and serve its Foxglove channels live (foxglove-sdk's WebSocket server)."""
from __future__ import annotations

import os
import sys

HELP = "show a running mesh live in Foxglove: the recorder's channels on a WebSocket server (ws://127.0.0.1:8765)"


def add_arguments(p) -> None:
    from mmbev.commands.record import add_feed_arguments
    p.add_argument("--host", default="127.0.0.1",
                   help="address the WebSocket server binds to (default loopback; it has no authentication)")
    p.add_argument("--port", type=int, default=8765, help="its port (0: a free one, printed)")
    add_feed_arguments(p, "show", "sensors, calibration, truth, plan, criticality, detections, detections/mandatory")


def run(args) -> int:
    from mmbev.commands.record import feed, topic_names
    from mmbev.config.schema import load_config
    from mmbev.record.view import VIEW_TOPICS, FoxgloveServerSink
    cfg = load_config(args.config)
    names = topic_names(args, VIEW_TOPICS, "view")
    if names is None:
        return 2
    if args.nice:
        os.nice(args.nice)
    try:
        sink = FoxgloveServerSink(cfg.criticality, host=args.host, port=args.port, names=names)
    except Exception as err:  # noqa: BLE001 - the SDK's own error type: the port taken, an address not ours
        print(f"mmbev view: cannot serve on {args.host}:{args.port}: {err}", file=sys.stderr)
        return 2
    print(f"mmbev view: serving on {sink.url} (Foxglove: open connection, Foxglove WebSocket)", flush=True)
    return feed(args, cfg, names, sink=sink)
