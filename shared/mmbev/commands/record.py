"""`mmbev record`: join a running mesh and record its topics into one MCAP file (Foxglove channels + raw messages).

`add_feed_arguments` and `feed` are shared with `mmbev view`, which serves the same feed live instead."""
from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time

HELP = "record a running mesh into an MCAP file: Foxglove channels for a viewer, and every raw message"


def add_feed_arguments(p, what: str, default_topics: str) -> None:
    """The arguments of a process that joins a running mesh and feeds its topics somewhere (`what`: "record")."""
    p.add_argument("--topics", nargs="+", default=None,
                   help=f"project topics to {what} (family wildcards like sensor/camera/*); default: {default_topics}")
    p.add_argument("--duration", type=float, default=0.0, help=f"seconds to {what}; 0 = until Ctrl-C / SIGTERM")
    p.add_argument("--connect", default=None, help="endpoint of the router (default tcp/127.0.0.1:<router_port>)")
    p.add_argument("--robot", default=None, help="robot id (default: the config's)")
    p.add_argument("--summary", default=None, help="also write the run's summary (JSON) here at the end")
    p.add_argument("--nice", type=int, default=0, help="lower this process's CPU priority by N (beside a mesh)")
    p.add_argument("--config", default=None, help="config YAML (the criticality thresholds the boxes are coloured by)")


def topic_names(args, default_topics, command: str):
    """The expanded topic names, or None after printing why they are not topics."""
    from mmbev.record.mcap_writer import expand_topics
    try:
        return expand_topics(args.topics or default_topics)
    except KeyError as err:
        print(f"mmbev {command}: {err.args[0]}", file=sys.stderr)
        return None


def feed(args, cfg, names, out_path=None, sink=None) -> int:
    """Join the mesh, feed `names` into an MCAP file (out_path) or a sink (LiveRecorder's), until --duration or
    SIGINT / SIGTERM; print (and with --summary write) the summary. Exit 0, or 1 when the feed failed."""
    from mmbev.record.live import LiveRecorder
    from mmbev.transport.runtime import open_session
    connect = args.connect or f"tcp/127.0.0.1:{cfg.transport.router_port}"
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with open_session(cfg.transport.zenoh_profile, connect=[connect]) as session:
            rec = LiveRecorder(session, args.robot or cfg.robot, out_path, cfg, names, sink=sink).start()
            deadline = time.monotonic() + args.duration if args.duration > 0 else float("inf")
            try:
                while not stop.wait(min(0.5, max(deadline - time.monotonic(), 0.0))) and time.monotonic() < deadline:
                    pass
            finally:
                summary = rec.close()
    finally:
        if sink is not None:
            sink.close()
        for s, h in previous.items():
            signal.signal(s, h)
    text = json.dumps(summary, indent=2)
    if args.summary:
        with open(args.summary, "w") as f:
            f.write(text)
    print(text)
    return 0 if summary.get("failed") is None else 1


def add_arguments(p) -> None:
    p.add_argument("--out", required=True, help="the MCAP file to write (replaced if it exists)")
    add_feed_arguments(p, "record", "sensors, calibration, truth, bundle records, plan, criticality, detections, "
                                    "detections/mandatory")


def run(args) -> int:
    from mmbev.config.schema import load_config
    from mmbev.record.mcap_writer import DEFAULT_TOPICS
    cfg = load_config(args.config)
    names = topic_names(args, DEFAULT_TOPICS, "record")
    if names is None:
        return 2
    if args.nice:
        os.nice(args.nice)
    return feed(args, cfg, names, out_path=args.out)
