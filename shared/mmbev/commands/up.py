"""`mmbev up`: every service as its own process on this machine, supervised; results and frame records out."""
from __future__ import annotations

import json
import logging
import sys

HELP = "start the whole mesh locally (synthetic urban by default), supervise it, write results"


def add_arguments(p) -> None:
    from mmbev.config.schema import schema_default
    p.add_argument("--source", default="sim:urban", help="sim:SCENARIO | nuscenes:DIR | mcap:RUN.mcap")
    p.add_argument("--seed", type=int, default=schema_default("sim.seed"))
    p.add_argument("--mode", choices=("sync", "lockstep", "async"), default=None, help="override the profile's mode")
    p.add_argument("--profile", default=None, help="configs/profiles/NAME.yaml (e.g. dense)")
    p.add_argument("--config", default=None, help="config YAML (default configs/default.yaml)")
    p.add_argument("--duration", type=float, default=0.0, help="seconds of source time; 0 = until the source ends")
    p.add_argument("--rate", type=float, default=1.0, help="replay speed factor")
    p.add_argument("--loop", type=int, default=1, help="play the source this many times (0 = until stopped)")
    p.add_argument("--results", default=None, help="write nuScenes detection results JSON here")
    p.add_argument("--tracking-results", default=None, metavar="FILE",
                   help="write the same results in nuScenes tracking format here (tracking_id: the fusion head's "
                        "track; mmbev eval --tracking scores it)")
    p.add_argument("--frames", default=None, help="write one JSON line per processed frame here")
    p.add_argument("--port", type=int, default=None, help="local router port (default transport.router_port)")
    p.add_argument("--log-dir", default=None, help="per-service log files (default: inherit this terminal)")
    p.add_argument("--summary", default=None, help="write the run summary JSON here")
    p.add_argument("--record", default=None, metavar="FILE.mcap",
                   help="record the run into this MCAP file (Foxglove channels + every raw message; mmbev record)")
    p.add_argument("--view", nargs="?", type=int, const=8765, default=None, metavar="PORT",
                   help="serve the run live to Foxglove on ws://127.0.0.1:PORT (default 8765; mmbev view)")
    p.add_argument("--status-every", type=float, default=5.0,
                   help="print a one-line live status this often (s; 0 = never)")


def run(args) -> int:
    from mmbev.config.schema import ConfigError
    from mmbev.mesh.run import run_up, UpOptions
    logging.basicConfig(level=logging.INFO, format="%(asctime)s up %(levelname)s: %(message)s")
    try:
        summary = run_up(UpOptions(source=args.source, seed=args.seed, mode=args.mode, profile=args.profile,
                                   config=args.config, duration_s=args.duration, rate=args.rate, loop=args.loop,
                                   results_path=args.results, tracking_results_path=args.tracking_results,
                                   frames_path=args.frames, port=args.port, log_dir=args.log_dir,
                                   status_every_s=args.status_every, record_path=args.record, view_port=args.view))
    except (ConfigError, ValueError) as e:
        print(f"mmbev {getattr(args, 'command', 'up')}: {e}", file=sys.stderr)
        return 2
    text = json.dumps(summary, indent=2)
    if args.summary:
        with open(args.summary, "w") as f:
            f.write(text)
    print(text)
    return 0
