"""`mmbev soak --minutes N`: the whole mesh on a looping synthetic scene for N minutes, sampled as it runs; a
Markdown report (RSS per process over time and its growth, latency percentiles per minute and their drift,
freshest-wins skips and decode errors over time, restarts and stalls) with a figure (mmbev.mesh.soak). Not for CI:
its point is the length."""
from __future__ import annotations

import json
import logging
import sys
import threading
from pathlib import Path

HELP = "run the mesh on a looping scene for N minutes: memory, latency and error counts over time"


def add_arguments(p) -> None:
    from mmbev.config.schema import schema_default
    p.add_argument("--minutes", type=float, default=30.0)
    p.add_argument("--scenario", default="urban")
    p.add_argument("--seed", type=int, default=schema_default("sim.seed"))
    p.add_argument("--profile", default=None)
    p.add_argument("--sample-s", type=float, default=10.0, help="memory and counter sampling period (s)")
    p.add_argument("--warmup-s", type=float, default=120.0, help="growth and drift are measured after this (s)")
    p.add_argument("--out", default="out/soak")
    p.add_argument("--port", type=int, default=None, help="local router port (default: a free one)")


def run(args) -> int:
    from mmbev.config.schema import ConfigError
    from mmbev.mesh.processes import free_port
    from mmbev.mesh.run import run_up, UpOptions
    from mmbev.mesh.soak import SoakSampler, figure, per_minute, summarise
    logging.basicConfig(level=logging.INFO, format="%(asctime)s soak %(levelname)s: %(message)s")
    if args.minutes <= 0:
        print("mmbev soak: --minutes must be positive", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    until = threading.Event()
    box = {}

    def on_run(handle):
        sampler = SoakSampler(handle, args.sample_s, until)
        box["sampler"], box["handle"] = sampler, handle
        sampler.start()
        threading.Timer(args.minutes * 60.0, until.set).start()

    try:
        summary = run_up(UpOptions(source=f"sim:{args.scenario}", seed=args.seed, profile=args.profile, loop=0,
                                   frames_path=str(out / "frames.jsonl"), port=args.port or free_port(),
                                   log_dir=str(out / "logs"), status_every_s=60.0), until=until, on_run=on_run)
    except (ConfigError, ValueError) as e:
        print(f"mmbev soak: {e}", file=sys.stderr)
        return 2
    sampler = box["sampler"]
    sampler.stop()
    rec = box["handle"].collector
    minutes = int(args.minutes + 0.999)
    rows = per_minute(list(rec.frames), list(rec.lane_records), sampler.t0_ns, minutes)
    result = summarise(sampler.samples, rows, args.warmup_s)
    figure(sampler.samples, rows, out / "soak.png")
    lines = [f"# mm-bev soak: sim:{args.scenario} seed {args.seed} looped, {args.minutes:g} min, profile "
             f"{args.profile or 'default (mmbev)'}", "",
             f"{summary['frames']} full frames, {summary.get('lane_frames', 0)} mandatory-lane outputs; restarts "
             f"{summary['restarts']}; stalls {len(summary['stalls'])}.", "",
             f"RSS growth after the {args.warmup_s:g} s warm-up (goal < 5%): the median and the peak of the samples "
             f"of the last 5 minutes against the first 5, and the last sample against the first:", "",
             "| process | median first 5 min (MB) | median last 5 min (MB) | median growth | peak growth | "
             "first sample (MB) | last sample (MB) | growth | restarted meanwhile |", "|---" * 9 + "|"]
    for n, g in result["rss"].items():
        lines.append(f"| {n} | {g['early_median_mb']} | {g['late_median_mb']} | {g['median_growth_pct']:+.1f}% | "
                     f"{g['peak_growth_pct']:+.1f}% | {g['start_mb']} | {g['end_mb']} | {g['growth_pct']:+.1f}% | "
                     f"{'yes' if g['restarted'] else 'no'} |")
    d = result["e2e_p95_drift"]
    lines += ["", "e2e p95 drift (goal < 10%): " + (
        f"{d['early_p95_ms']} ms (median of the first {d['minutes_each']} minutes after warm-up) -> "
        f"{d['late_p95_ms']} ms (the last {d['minutes_each']}): {d['drift_pct']:+.1f}%" if d else "n/a"), "",
        "| minute | full frames | e2e p50 (ms) | e2e p95 (ms) | e2e max (ms) | lane outputs | lane p95 (ms) |",
        "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['minute']} | {r['frames']} | {r['e2e_p50_ms']} | {r['e2e_p95_ms']} | {r['e2e_max_ms']} | "
              f"{r['lane_outputs']} | {r['lane_p95_ms']} |" for r in rows]
    lines += ["", "Inputs over time (per service: received / skipped by freshest-wins / decode errors; counters of "
              "the process running then):", "", "| t (s) | " + " | ".join(sorted(box["handle"].stall_watch.subs)) + " |",
              "|---|" + "---|" * len(box["handle"].stall_watch.subs)]
    step = max(1, len(sampler.samples) // 12)
    for s in sampler.samples[::step] + sampler.samples[-1:]:
        cells = [(lambda v: f"{v['received']}/{v['skipped']}/{v['decode_errors']}" if v else "-")(s["inputs"].get(n))
                 for n in sorted(box["handle"].stall_watch.subs)]
        lines.append(f"| {s['t_s']:g} | " + " | ".join(cells) + " |")
    lines += ["", "![soak](soak.png)"]
    text = "\n".join(lines) + "\n"
    (out / "soak.md").write_text(text)
    (out / "soak.json").write_text(json.dumps({"summary": summary, "samples": sampler.samples, "minutes": rows,
                                               "result": result}, indent=2, default=str))
    print(text)
    print(f"wrote {out}/soak.md, soak.json, soak.png")
    return 0
