"""`mmbev replay RUN.mcap`: a recorded drive fed back into the mesh, so a run recorded once is re-run after a
change. It is `mmbev up --source mcap:RUN.mcap` (mmbev.stages.ingest.mcap_source: the recorded sensor messages,
calibration and sample tokens, stamps kept) with up's other arguments; --fast plays as fast as the mesh goes
(sync mode: every sweep queued and each frame waits for its detections, nothing dropped)."""
from __future__ import annotations

import argparse
import sys

from mmbev.commands import up

HELP = "replay an MCAP recording (mmbev up --record / mmbev record) through the mesh, real rate or as fast as it goes"
FAST_RATE = 1000.0  # --fast: ingest publishes at once; sync mode's FIFOs and lockstep waits set the pace


def add_arguments(p) -> None:
    p.add_argument("recording", help="the MCAP file to replay (its sensor, ego, truth and calibration channels)")
    up.add_arguments(p)
    for action in p._actions:  # the recording is the source (and its stamps the clock): up's own are not taken
        if action.dest in ("source", "seed"):
            action.help = argparse.SUPPRESS
    p.set_defaults(source=None)
    p.add_argument("--fast", action="store_true",
                   help=f"as fast as the mesh goes: --rate {FAST_RATE:g} in sync mode unless --mode says otherwise")


def run(args) -> int:
    if args.source is not None:
        print("mmbev replay: the recording is the source; --source is not taken", file=sys.stderr)
        return 2
    args.source = f"mcap:{args.recording}"
    args.command = "replay"
    if args.fast:
        args.rate = FAST_RATE
        args.mode = args.mode or "sync"
    return up.run(args)
