"""`mmbev demo`: a 30 s synthetic scene through the whole mesh, then a summary — frames processed, end-to-end
latency, per-stage latency, recall by criticality bucket, memory — printed and written as Markdown + PNG + JSON."""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np

HELP = "run a 30 s synthetic scene through the whole mesh and summarise latency, recall and memory"


def add_arguments(p) -> None:
    p.add_argument("--scenario", default="urban")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--mode", choices=("sync", "async"), default="async")
    p.add_argument("--profile", default=None)
    p.add_argument("--out", default="out/demo", help="folder for summary.md, summary.json and the plots")
    p.add_argument("--port", type=int, default=None)


def _plots(frames: list, out: Path) -> list:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    files = []
    if not frames:
        return files
    t0 = min(f["exposure_wall_ns"] for f in frames)
    t = np.array([(f["exposure_wall_ns"] - t0) * 1e-9 for f in frames])
    lat = np.array([f["e2e_latency_s"] * 1e3 for f in frames])
    lidar_only = np.array([f["lidar_only"] for f in frames])
    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.plot(t, lat, ".-", lw=0.8, ms=3, label="fused")
    if lidar_only.any():
        ax.plot(t[lidar_only], lat[lidar_only], "rx", label="LiDAR-only")
    ax.set_xlabel("sensor time (s)")
    ax.set_ylabel("end-to-end latency (ms)")
    ax.set_title(f"{len(frames)} frames processed")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "latency.png", dpi=110)
    plt.close(fig)
    files.append("latency.png")
    stages = sorted({k for f in frames for k in f["stage_s"]})
    med = [np.median([f["stage_s"][k] for f in frames if k in f["stage_s"]]) * 1e3 for k in stages]
    p95 = [np.percentile([f["stage_s"][k] for f in frames if k in f["stage_s"]], 95) * 1e3 for k in stages]
    fig, ax = plt.subplots(figsize=(7, 3.5))
    y = np.arange(len(stages))
    ax.barh(y - 0.2, med, 0.4, label="median")
    ax.barh(y + 0.2, p95, 0.4, label="p95")
    ax.set_yticks(y, stages)
    ax.set_xlabel("ms")
    ax.set_title("per-stage latency")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "stages.png", dpi=110)
    plt.close(fig)
    files.append("stages.png")
    return files


def _ms(v):
    return "n/a" if v is None else f"{v * 1e3:.1f}"


def run(args) -> int:
    from .config import ConfigError, load_config
    from .evaluation import EvaluationError, evaluate
    from .mesh import run_up
    logging.basicConfig(level=logging.INFO, format="%(asctime)s demo %(levelname)s: %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        summary = run_up(f"sim:{args.scenario}", args.seed, args.mode, args.profile, args.duration, 1.0,
                         str(out / "results.json"), str(out / "frames.jsonl"), args.port, str(out / "logs"))
        cfg = load_config(profile=args.profile)
        metrics = evaluate(summary["dataset"], out / "results.json", cfg)
    except (ConfigError, EvaluationError, ValueError) as e:
        print(f"mmbev demo: {e}", file=sys.stderr)
        return 2
    frames = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines() if line.strip()]
    plots = _plots(frames, out)
    recall = metrics["criticality_recall"]["buckets"]
    lines = [
        f"# mm-bev demo: {args.scenario} seed {args.seed}, {args.duration:g} s, mode {summary['mode']}",
        "",
        "| measure | value |", "|---|---|",
        f"| frames processed | {summary['frames']} of {int(round(args.duration * 20))} sweeps |",
        f"| frames out while the scene played | {summary.get('frames_live')} |",
        f"| LiDAR-only frames | {summary['lidar_only_frames']} |",
        f"| keyframes processed | {summary['keyframes_processed']} of {summary['keyframes']} |",
        f"| keyframes scored from their own frame / carried from an earlier one (v*dt, <= {cfg.eval.carry_max_age_s:g}"
        f" s) / empty | {summary['keyframe_coverage']['own']} / {summary['keyframe_coverage']['carried']} / "
        f"{summary['keyframe_coverage']['none']} |",
        f"| end-to-end latency mean / p50 / p95 (ms) | {_ms(summary['e2e_mean_s'])} / {_ms(summary['e2e_p50_s'])} / "
        f"{_ms(summary['e2e_p95_s'])} |",
        f"| mandatory-set latency mean / p95 (ms) | {_ms(summary.get('mandatory_mean_s'))} / "
        f"{_ms(summary.get('mandatory_p95_s'))} |",
        f"| nuScenes mAP / NDS | {metrics['nuscenes']['mAP']:.3f} / {metrics['nuscenes']['NDS']:.3f} |",
        f"| peak memory of the whole mesh, sum of PSS (MB) | {summary['peak_pss_total_mb']} |",
        "", "| stage | median (ms) | p95 (ms) |", "|---|---|---|",
    ]
    for k, v in summary["stage_median_s"].items():
        lines.append(f"| {k} | {v * 1e3:.1f} | {summary['stage_p95_s'][k] * 1e3:.1f} |")
    lines += ["", "| recall bucket | recall | matched / total |", "|---|---|---|"]
    for bucket, r in recall.items():
        val = "n/a" if r.get("recall") is None else f"{r['recall']:.3f}"
        lines.append(f"| {bucket} | {val} | {r.get('matched')} / {r.get('objects')} |")
    lines += ["", "| service | peak RSS (MB) | peak PSS (MB) |", "|---|---|---|"]
    lines += [f"| {n} | {v} | {summary['peak_pss_mb'].get(n, 0)} |" for n, v in summary["peak_rss_mb"].items()]
    lines += ["", "RSS counts shared pages (Zenoh shared-memory pools, libraries) in every process that maps them; "
              "PSS divides them among their users, so PSS adds up to what the mesh holds."]
    lines += [""] + [f"![{p}]({p})" for p in plots]
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    (out / "summary.json").write_text(json.dumps({"run": summary, "metrics": metrics}, indent=2, default=str))
    print(text)
    print(f"wrote {out}/summary.md, summary.json, {', '.join(plots)}")
    return 0
