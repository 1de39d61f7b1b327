"""`mmbev faults`: the fault suite. A looping synthetic scene runs through the whole mesh while every process in
turn (the router and the control plane included) is killed (SIGKILL), stopped (SIGSTOP for a few seconds, then
SIGCONT) and restarted (SIGTERM, start again); the table says, per fault, whether anything else went down, how long
until detections came back, the mandatory lane's longest gap, the frames lost and what GET /v1/status said.
Written to OUT/faults.md and OUT/faults.json (mmbev.mesh.faults)."""
from __future__ import annotations

import json
import logging
import sys
import threading
from pathlib import Path

HELP = "kill, stop and restart every process of a running mesh in turn; the fault table"


def add_arguments(p) -> None:
    from mmbev.config.schema import schema_default
    from mmbev.mesh.faults import FAULTS, TARGETS
    p.add_argument("--scenario", default="urban")
    p.add_argument("--seed", type=int, default=schema_default("sim.seed"))
    p.add_argument("--profile", default=None)
    p.add_argument("--services", default=",".join(TARGETS), help="comma-separated, in order (default: all)")
    p.add_argument("--faults", default=",".join(FAULTS), help="comma-separated, applied to each service in turn")
    p.add_argument("--stop-s", type=float, default=4.0, help="how long a stopped process stays stopped (s)")
    p.add_argument("--window-s", type=float, default=12.0, help="how long each fault is watched (s)")
    p.add_argument("--out", default="out/faults")
    p.add_argument("--port", type=int, default=None, help="local router port (default: a free one)")


def run(args) -> int:
    from mmbev.config.schema import ConfigError
    from mmbev.mesh.faults import FAULTS, TARGETS, FaultInjector, report
    from mmbev.mesh.processes import free_port
    from mmbev.mesh.run import run_up, UpOptions
    logging.basicConfig(level=logging.INFO, format="%(asctime)s faults %(levelname)s: %(message)s")
    services = [s for s in args.services.split(",") if s]
    faults = [f for f in args.faults.split(",") if f]
    bad = [s for s in services if s not in TARGETS] + [f for f in faults if f not in FAULTS]
    if bad:
        print(f"mmbev faults: unknown {', '.join(bad)}; services: {', '.join(TARGETS)}; faults: {', '.join(FAULTS)}",
              file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    until = threading.Event()
    box = {}

    def on_run(handle):
        inj = FaultInjector(handle, [(s, f) for s in services for f in faults], stop_s=args.stop_s,
                            window_s=args.window_s)
        box["injector"] = inj
        threading.Thread(target=lambda: (inj.done.wait(), until.set()), daemon=True).start()
        inj.start()

    try:
        summary = run_up(UpOptions(source=f"sim:{args.scenario}", seed=args.seed, profile=args.profile, loop=0,
                                   frames_path=str(out / "frames.jsonl"), port=args.port or free_port(),
                                   log_dir=str(out / "logs")), until=until, on_run=on_run)
    except (ConfigError, ValueError) as e:
        print(f"mmbev faults: {e}", file=sys.stderr)
        return 2
    inj = box.get("injector")
    if inj is None:
        print("mmbev faults: the mesh ended before the suite started", file=sys.stderr)
        return 1
    header = (f"# mm-bev fault suite: sim:{args.scenario} seed {args.seed} (looped), profile "
              f"{args.profile or 'default (mmbev)'}; stop {args.stop_s:g} s, each fault watched {args.window_s:g} s")
    text = report(inj.results, inj.baseline_hz, inj.lane_baseline_hz, inj.notes, header)
    text += (f"\nRun: {summary['frames']} full frames, restarts {summary['restarts']}, "
             f"stalls {len(summary['stalls'])}, longest heartbeat gap per service "
             f"{summary.get('heartbeat_max_gap_s')}.\n")
    (out / "faults.md").write_text(text)
    (out / "faults.json").write_text(json.dumps({"results": [r.row() for r in inj.results], "notes": inj.notes,
                                                 "baseline_hz": inj.baseline_hz,
                                                 "lane_baseline_hz": inj.lane_baseline_hz, "run": summary},
                                                indent=2, default=str))
    print(text)
    print(f"wrote {out}/faults.md and faults.json")
    crashed = [r for r in inj.results if r.others_exited]
    return 1 if (inj.notes and not inj.results) or crashed else 0
