"""`mmbev view`: join a running mesh and serve its Foxglove channels live (foxglove-sdk's WebSocket server)."""
from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time

HELP = "show a running mesh live in Foxglove: the recorder's channels on a WebSocket server (ws://127.0.0.1:8765)"


def add_arguments(p) -> None:
    p.add_argument("--host", default="127.0.0.1",
                   help="address the WebSocket server binds to (default loopback; it has no authentication)")
    p.add_argument("--port", type=int, default=8765, help="its port (0: a free one, printed)")
    p.add_argument("--topics", nargs="+", default=None,
                   help="project topics to show (family wildcards like sensor/camera/*); default: sensors, "
                        "calibration, truth, plan, criticality, detections, detections/mandatory")
    p.add_argument("--duration", type=float, default=0.0, help="seconds to serve; 0 = until Ctrl-C / SIGTERM")
    p.add_argument("--connect", default=None, help="endpoint of the router (default tcp/127.0.0.1:<router_port>)")
    p.add_argument("--robot", default=None, help="robot id (default: the config's)")
    p.add_argument("--summary", default=None, help="also write what was shown (JSON) here at the end")
    p.add_argument("--nice", type=int, default=0, help="lower this process's CPU priority by N (beside a mesh)")
    p.add_argument("--config", default=None, help="config YAML (the criticality thresholds the boxes are coloured by)")


def run(args) -> int:
    from mmbev.config.schema import load_config
    from mmbev.record.live import LiveRecorder
    from mmbev.record.mcap_writer import expand_topics
    from mmbev.record.view import VIEW_TOPICS, FoxgloveServerSink
    from mmbev.transport.runtime import open_session
    cfg = load_config(args.config)
    try:
        names = expand_topics(args.topics or VIEW_TOPICS)
    except KeyError as err:
        print(f"mmbev view: {err.args[0]}", file=sys.stderr)
        return 2
    if args.nice:
        os.nice(args.nice)
    try:
        sink = FoxgloveServerSink(cfg.criticality, host=args.host, port=args.port, names=names)
    except Exception as err:  # noqa: BLE001 - the SDK's own error type: the port taken, an address not ours
        print(f"mmbev view: cannot serve on {args.host}:{args.port}: {err}", file=sys.stderr)
        return 2
    print(f"mmbev view: serving on {sink.url} (Foxglove: open connection, Foxglove WebSocket)", flush=True)
    connect = args.connect or f"tcp/127.0.0.1:{cfg.transport.router_port}"
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with open_session(cfg.transport.zenoh_profile, connect=[connect]) as session:
            feed = LiveRecorder(session, args.robot or cfg.robot, None, cfg, names, sink=sink).start()
            deadline = time.monotonic() + args.duration if args.duration > 0 else float("inf")
            try:
                while not stop.wait(min(0.5, max(deadline - time.monotonic(), 0.0))) and time.monotonic() < deadline:
                    pass
            finally:
                summary = feed.close()
    finally:
        sink.close()
        for s, h in previous.items():
            signal.signal(s, h)
    text = json.dumps(summary, indent=2)
    if args.summary:
        with open(args.summary, "w") as f:
            f.write(text)
    print(text)
    return 0 if summary.get("failed") is None else 1
