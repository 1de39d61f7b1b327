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
    p.add_argument("--mode", choices=("sync", "lockstep", "async"), default=None,
                   help="override the profile's scheduler (default: the config's, async)")
    p.add_argument("--profile", default=None)
    p.add_argument("--out", default="out/demo", help="folder for summary.md, summary.json and the plots")
    p.add_argument("--port", type=int, default=None)
    p.add_argument("--status-every", type=float, default=5.0,
                   help="print a one-line live status this often while the mesh runs (s; 0 = never)")
    p.add_argument("--min-frame-rate", type=float, default=0.5,
                   help="exit non-zero when fewer full frames per second of scene came out while it played (an idle "
                        "2-core CPU gives 2-4)")
    p.add_argument("--min-lane-rate", type=float, default=5.0,
                   help="exit non-zero when the mandatory lane published at a lower rate (Hz; it runs at lane.rate_hz)")


def health_problems(summary: dict, duration_s: float, min_frame_rate: float, min_lane_rate: float) -> list:
    """Why a run is not what the machine gives (DESIGN: no silent stall): too few frames, a slow lane, a stall."""
    problems = []
    live = summary.get("frames_live")
    live = summary.get("frames", 0) if live is None else live
    if live < min_frame_rate * duration_s:
        problems.append(f"only {live} full frames came out while the {duration_s:g} s scene played "
                        f"(< {min_frame_rate:g}/s): the mesh stalled or the machine is overloaded")
    if summary.get("lane_enabled"):
        # a world rendered as it played ran slower than real time: judge the lane per second of sensor time
        slipped = summary.get("source_streamed") and (summary.get("source_clock_slip_s") or 0) > 0
        rate = (summary.get("lane_rate_sensor_hz") if slipped else summary.get("lane_rate_hz")) or 0.0
        if rate < min_lane_rate:
            problems.append(f"the mandatory lane published at {rate:.1f} Hz (< {min_lane_rate:g} Hz)"
                            + (" of sensor time" if slipped else ""))
    for st in summary.get("stalls", []):
        problems.append(f"{st['service']} stalled at +{st['at_s']} s ({st['reason']})"
                        + ("; restarted" if st.get("restarted") else "; not restarted"))
    return problems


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


def _hz(v):
    return "n/a" if v is None else f"{v:.1f} Hz"


def _num(v):
    return "n/a" if v is None else f"{v:.2f}"


def run(args) -> int:
    from mmbev.config.schema import ConfigError, load_config
    from mmbev.evaluation.nuscenes import EvaluationError, evaluate
    from mmbev.mesh.processes import run_up
    logging.basicConfig(level=logging.INFO, format="%(asctime)s demo %(levelname)s: %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        summary = run_up(f"sim:{args.scenario}", args.seed, args.mode, args.profile, args.duration, 1.0,
                         str(out / "results.json"), str(out / "frames.jsonl"), args.port, str(out / "logs"),
                         status_every_s=args.status_every)
        cfg = load_config(profile=args.profile)
        metrics = evaluate(summary["dataset"], out / "results.json", cfg)
    except (ConfigError, EvaluationError, ValueError) as e:
        print(f"mmbev demo: {e}", file=sys.stderr)
        return 2
    frames = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines() if line.strip()]
    plots = _plots(frames, out)
    recall = metrics["criticality_recall"]["buckets"]
    lc = summary.get("live_coverage") or {}
    problems = health_problems(summary, args.duration, args.min_frame_rate, args.min_lane_rate)
    lines = [
        f"# mm-bev demo: {args.scenario} seed {args.seed}, {args.duration:g} s, profile {args.profile or 'default (mmbev)'}, "
        f"mode {summary['mode']}",
        "",
        "Recall is scored " + ("live: at every keyframe instant, the newest mandatory set and full frame the mesh had "
                               "published by then, moved by v*dt (what a planner has)." if summary.get("scoring") == "live"
                               else "per frame: each keyframe from its own frame (sync mode, no time pressure)."),
        "",
        "| measure | value |", "|---|---|",
        f"| mandatory lane: outputs / rate (wall clock; per second of sensor time) | {summary.get('lane_frames', 0)} / "
        f"{_hz(summary.get('lane_rate_hz'))}; {_hz(summary.get('lane_rate_sensor_hz'))} |",
        f"| mandatory lane: sensor exposure -> publish mean / p50 / p95 (ms) | "
        f"{_ms(summary.get('lane_latency_mean_s'))} / {_ms(summary.get('lane_latency_p50_s'))} / "
        f"{_ms(summary.get('lane_latency_p95_s'))} |",
        f"| mandatory lane: gap between outputs p95 / max (ms) | {_ms(summary.get('lane_gap_p95_s'))} / "
        f"{_ms(summary.get('lane_gap_max_s'))} |",
        f"| full frames processed | {summary['frames']} of {int(round(args.duration * 20))} sweeps |",
        f"| frames out while the scene played | {summary.get('frames_live')} |",
        "| world source | " + (f"rendered as it played (first run of this scene); its clock slipped "
                               f"{summary.get('source_clock_slip_s') or 0:.1f} s behind real time |"
                               if summary.get("source_streamed") else "replayed from the scene cache |"),
        f"| LiDAR-only frames | {summary['lidar_only_frames']} |",
        f"| keyframes processed | {summary['keyframes_processed']} of {summary['keyframes']} |",
        f"| keyframes scored from their own frame / carried from an earlier one (v*dt, <= {cfg.eval.carry_max_age_s:g}"
        f" s) / empty | {summary['keyframe_coverage']['own']} / {summary['keyframe_coverage']['carried']} / "
        f"{summary['keyframe_coverage']['none']} |",
        f"| end-to-end latency mean / p50 / p95 (ms) | {_ms(summary['e2e_mean_s'])} / {_ms(summary['e2e_p50_s'])} / "
        f"{_ms(summary['e2e_p95_s'])} |",
        f"| mandatory-set latency mean / p95 (ms) | {_ms(summary.get('mandatory_mean_s'))} / "
        f"{_ms(summary.get('mandatory_p95_s'))} |",
        f"| live scoring: keyframes without a full frame / without a mandatory set (<= "
        f"{cfg.eval.live_max_age_s:g} s old) | {lc.get('without_full')} / {lc.get('without_mandatory')} of "
        f"{lc.get('keyframes')} |",
        f"| live scoring: age of the full frame / mandatory set used, mean (ms) | "
        f"{_ms((lc.get('full_age') or {}).get('mean_s'))} / {_ms((lc.get('mandatory_age') or {}).get('mean_s'))} |",
        f"| nuScenes mAP / NDS / mAVE (m/s) | {metrics['nuscenes']['mAP']:.3f} / {metrics['nuscenes']['NDS']:.3f} / "
        f"{_num(metrics['nuscenes']['tp_errors'].get('mAVE'))} |",
        f"| stalls detected | {len(summary.get('stalls', []))} |",
        f"| peak memory of the whole mesh, sum of PSS (MB) | {summary['peak_pss_total_mb']} |",
        "", "| stage | median (ms) | p95 (ms) |", "|---|---|---|",
    ]
    for k, v in summary["stage_median_s"].items():
        lines.append(f"| {k} | {v * 1e3:.1f} | {summary['stage_p95_s'][k] * 1e3:.1f} |")
    if summary.get("breakdown"):
        lines += ["", "Where a full frame's time goes (sensor exposure -> published; the critical path adds up to "
                  "the e2e latency):", "", "| segment | mean (ms) | p95 (ms) |", "|---|---|---|"]
        lines += [f"| {k} | {v['mean_s'] * 1e3:.1f} | {v['p95_s'] * 1e3:.1f} |" for k, v in summary["breakdown"].items()]
    if summary.get("lane_stage_median_s"):
        lines += ["", "| mandatory lane stage | median (ms) | p95 (ms) |", "|---|---|---|"]
        lines += [f"| {k} | {v * 1e3:.1f} | {summary['lane_stage_p95_s'][k] * 1e3:.1f} |"
                  for k, v in summary["lane_stage_median_s"].items()]
    lines += ["", "| recall bucket | recall | matched / total |", "|---|---|---|"]
    for bucket, r in recall.items():
        val = "n/a" if r.get("recall") is None else f"{r['recall']:.3f}"
        lines.append(f"| {bucket} | {val} | {r.get('matched')} / {r.get('objects')} |")
    lines += ["", "| service | peak RSS (MB) | peak PSS (MB) |", "|---|---|---|"]
    lines += [f"| {n} | {v} | {summary['peak_pss_mb'].get(n, 0)} |" for n, v in summary["peak_rss_mb"].items()]
    lines += ["", "RSS counts shared pages (Zenoh shared-memory pools, libraries) in every process that maps them; "
              "PSS divides them among their users, so PSS adds up to what the mesh holds."]
    lines += [""] + [f"![{p}]({p})" for p in plots]
    if problems:
        lines += ["", "## Problems", ""] + [f"- {p}" for p in problems]
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    (out / "summary.json").write_text(json.dumps({"run": summary, "metrics": metrics, "problems": problems},
                                                 indent=2, default=str))
    print(text)
    print(f"wrote {out}/summary.md, summary.json, {', '.join(plots)}")
    if problems:
        print("mmbev demo: this run is not what the machine gives: " + "; ".join(problems), file=sys.stderr)
        return 3
    return 0
