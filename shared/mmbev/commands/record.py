"""`mmbev record`: join a running mesh and record its topics into one MCAP file (Foxglove channels + raw messages)."""
from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time

HELP = "record a running mesh into an MCAP file: Foxglove channels for a viewer, and every raw message"


def add_arguments(p) -> None:
    p.add_argument("--out", required=True, help="the MCAP file to write (replaced if it exists)")
    p.add_argument("--topics", nargs="+", default=None,
                   help="project topics to record (family wildcards like sensor/camera/*); default: sensors, "
                        "calibration, truth, bundle records, plan, criticality, detections, detections/mandatory")
    p.add_argument("--duration", type=float, default=0.0, help="seconds to record; 0 = until Ctrl-C / SIGTERM")
    p.add_argument("--connect", default=None, help="endpoint of the router (default tcp/127.0.0.1:<router_port>)")
    p.add_argument("--robot", default=None, help="robot id (default: the config's)")
    p.add_argument("--summary", default=None, help="also write what was recorded (JSON) here")
    p.add_argument("--nice", type=int, default=0, help="lower this process's CPU priority by N (beside a mesh)")
    p.add_argument("--config", default=None, help="config YAML (the criticality thresholds the boxes are coloured by)")


def run(args) -> int:
    from mmbev.config.schema import load_config
    from mmbev.record.live import LiveRecorder
    from mmbev.record.mcap_writer import DEFAULT_TOPICS, expand_topics
    from mmbev.transport.runtime import open_session
    cfg = load_config(args.config)
    try:
        names = expand_topics(args.topics or DEFAULT_TOPICS)
    except KeyError as err:
        print(f"mmbev record: {err.args[0]}", file=sys.stderr)
        return 2
    if args.nice:
        os.nice(args.nice)
    connect = args.connect or f"tcp/127.0.0.1:{cfg.transport.router_port}"
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with open_session(cfg.transport.zenoh_profile, connect=[connect]) as session:
            rec = LiveRecorder(session, args.robot or cfg.robot, args.out, cfg, names).start()
            deadline = time.monotonic() + args.duration if args.duration > 0 else float("inf")
            try:
                while not stop.wait(min(0.5, max(deadline - time.monotonic(), 0.0))) and time.monotonic() < deadline:
                    pass
            finally:
                summary = rec.close()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    text = json.dumps(summary, indent=2)
    if args.summary:
        with open(args.summary, "w") as f:
            f.write(text)
    print(text)
    return 0 if summary.get("failed") is None else 1
