"""`mmbev demo`: a 30 s synthetic scene through the whole mesh, then a summary — frames processed, end-to-end
latency, per-stage latency, recall by criticality bucket, memory — printed and written as Markdown + PNG + JSON."""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger("mmbev.demo")

HELP = "run a 30 s synthetic scene through the whole mesh and summarise latency, recall and memory"


def add_arguments(p) -> None:
    from mmbev.config.schema import schema_default
    p.add_argument("--scenario", default="urban")
    p.add_argument("--seed", type=int, default=schema_default("sim.seed"))
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--mode", choices=("sync", "lockstep", "async"), default=None,
                   help="override the profile's scheduler (default: the config's, lockstep)")
    p.add_argument("--profile", default=None)
    p.add_argument("--out", default="out/demo", help="folder for summary.md, summary.json and the plots")
    p.add_argument("--port", type=int, default=None)
    p.add_argument("--status-every", type=float, default=5.0,
                   help="print a one-line live status this often while the mesh runs (s; 0 = never)")
    p.add_argument("--min-frame-rate", type=float, default=0.5,
                   help="exit non-zero when fewer full frames per second of scene came out while it played (an idle "
                        "2-core CPU gives 2-4)")
    p.add_argument("--baselines", default="",
                   help="also run these profiles on the same scene afterwards (e.g. dense,scheduler-only) and add a "
                        "side-by-side table of the live figures (summary.md, baselines/)")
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


def _plots(frames: list, out: Path, lane: list = ()) -> list:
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
    lane = [r for r in lane if isinstance(r.get("exposure_wall_ns"), int) and r.get("mandatory_latency_s") is not None]
    if lane:  # the mandatory lane's outputs: the braking cone and the mandatory objects at sensor rate
        tl = np.array([(r["exposure_wall_ns"] - t0) * 1e-9 for r in lane])
        ax.plot(tl, [r["mandatory_latency_s"] * 1e3 for r in lane], ".", ms=2, color="tab:green", alpha=0.7,
                label=f"mandatory lane ({len(lane)} outputs)")
    ax.plot(t, lat, ".-", lw=0.8, ms=3, label="full frame, fused")
    if lidar_only.any():
        ax.plot(t[lidar_only], lat[lidar_only], "rx", label="full frame, LiDAR-only")
    ax.set_xlabel("sensor time (s)")
    ax.set_ylabel("sensor exposure -> published (ms)")
    ax.set_title(f"{len(frames)} full frames, {len(lane)} mandatory-lane outputs")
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


def side_by_side(args, out: Path, summary: dict, baselines: list) -> list:
    """The demo's run beside the baseline profiles, each run on the same cached scene right after it: the live
    figures (frames out while playing, e2e, the lane, live recall by bucket, CPU per full frame)."""
    from mmbev.commands.bench import _live_recall
    from mmbev.mesh.run import run_up, UpOptions
    rows = [(args.profile or "mmbev (default)", summary, _live_recall(summary, str(out / "results.json")))]
    for prof in baselines:
        d = out / "baselines" / prof
        d.mkdir(parents=True, exist_ok=True)
        s = run_up(UpOptions(source=f"sim:{args.scenario}", seed=args.seed, profile=prof, duration_s=args.duration,
                             results_path=str(d / "results.json"), frames_path=str(d / "frames.jsonl"),
                             log_dir=str(d / "logs"), status_every_s=0))
        rows.append((prof, s, _live_recall(s, str(d / "results.json"))))
    lines = ["", f"## Side by side: the same {args.duration:g} s scene, run one after another", "",
             "| config | full frames out while playing | e2e mean / p95 (ms) | mandatory set: rate, p95 (ms) | "
             "live recall all | geometry-critical | safety-critical | full-frame CPU per frame (ms) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, s, rec in rows:
        def cell(b):
            r = rec.get(b) or {}
            n = r.get("objects") or 0
            return f"{100 * r['matched'] / n:.1f}% ({r['matched']}/{n})" if n else "n/a"
        lane = (f"{_hz(s.get('lane_rate_hz'))}, {_ms(s.get('lane_latency_p95_s'))}" if s.get("lane_frames")
                else f"with each frame, {_ms(s.get('mandatory_p95_s'))}")
        lines.append(f"| {name} | {s.get('frames_live')} | {_ms(s.get('e2e_mean_s'))} / {_ms(s.get('e2e_p95_s'))} | "
                     f"{lane} | {cell('all')} | {cell('geometry_critical')} | {cell('safety_critical')} | "
                     f"{_ms(s.get('cpu_s_per_full_frame'))} |")
    return lines


def _recall_plot(timeline: dict, out: Path) -> str:
    """recall.png: live recall per bucket over the scene, keyframe by keyframe (cumulative), and each keyframe's own."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = timeline["keyframes"]
    t = np.array([r["t_s"] for r in rows])
    fig, ax = plt.subplots(figsize=(9, 3.5))
    for b, c in (("all", "tab:blue"), ("geometry_critical", "tab:red"), ("safety_critical", "tab:orange")):
        m = np.cumsum([r[b][0] for r in rows])
        n = np.cumsum([r[b][1] for r in rows])
        if n[-1] == 0:
            continue
        with np.errstate(invalid="ignore", divide="ignore"):
            ax.plot(t, 100 * m / n, "-", color=c, label=f"{b}, cumulative ({m[-1]}/{n[-1]})")
            own = np.array([100 * r[b][0] / r[b][1] if r[b][1] else np.nan for r in rows])
        ax.plot(t, own, ".", color=c, ms=4, alpha=0.5)
    none = [r["t_s"] for r in rows if not r["output"]]
    if none:
        ax.plot(none, [0] * len(none), "kx", label="keyframe with nothing published yet")
    ax.set_xlabel("scene time (s)")
    ax.set_ylabel("live recall (%)")
    ax.set_ylim(-3, 103)
    ax.set_title("live recall by criticality bucket (dots: each keyframe alone)")
    ax.legend(fontsize=7, loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "recall.png", dpi=110)
    plt.close(fig)
    return "recall.png"


def _ms(v):
    return "n/a" if v is None else f"{v * 1e3:.1f}"


def _hz(v):
    return "n/a" if v is None else f"{v:.1f} Hz"


def _num(v):
    return "n/a" if v is None else f"{v:.2f}"


def run(args) -> int:
    from mmbev.config.schema import ConfigError, load_config
    from mmbev.evaluation.dataset import EvaluationError
    from mmbev.evaluation.nuscenes import evaluate, recall_timeline
    from mmbev.mesh.run import run_up, UpOptions
    logging.basicConfig(level=logging.INFO, format="%(asctime)s demo %(levelname)s: %(message)s")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    baselines = [b for b in args.baselines.split(",") if b.strip()] if args.baselines else []
    try:
        cfg = load_config(profile=args.profile)
        if baselines:
            # A scene not cached yet renders as it plays, on the CPU the mesh runs on (on 2 cores its clock fell
            # 11.6 s behind over 30 s): only the first run would pay for it. Render it first, so MM-BEV and the
            # baselines all play the same cached scene at real time.
            from mmbev.stages.ingest.sources import open_source
            log.info("rendering the scene into the cache first, so every configuration plays it alike")
            open_source(f"sim:{args.scenario}", args.seed, args.duration, cfg.sim.cache_dir, sim=cfg.sim).close()
        summary = run_up(UpOptions(source=f"sim:{args.scenario}", seed=args.seed, mode=args.mode, profile=args.profile,
                                   duration_s=args.duration, results_path=str(out / "results.json"),
                                   frames_path=str(out / "frames.jsonl"), port=args.port, log_dir=str(out / "logs"),
                                   status_every_s=args.status_every))
        metrics = evaluate(summary["dataset"], out / "results.json", cfg)
    except (ConfigError, EvaluationError, ValueError) as e:
        print(f"mmbev demo: {e}", file=sys.stderr)
        return 2
    frames = [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines() if line.strip()]
    try:
        timeline = recall_timeline(summary["dataset"], out / "results.json", cfg)
    except (EvaluationError, ValueError) as e:
        print(f"mmbev demo: no recall timeline: {e}", file=sys.stderr)
        timeline = None
    lane_path = out / "frames.lane.jsonl"
    lane = [json.loads(line) for line in lane_path.read_text().splitlines() if line.strip()] \
        if lane_path.exists() else []
    plots = _plots(frames, out, lane)
    if timeline and timeline["keyframes"]:
        plots.append(_recall_plot(timeline, out))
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
    if timeline:
        lines += ["", f"From the first published output on ({timeline['keyframes_before_first_output']} keyframe(s) "
                  "before it, which the strict figures above count as missed):", "",
                  "| recall bucket | strict | from the first output on |", "|---|---|---|"]
        for b in ("all", "geometry_critical", "safety_critical", "mandatory", "optional"):
            a, f = timeline["strict"][b], timeline["from_first_output"][b]
            lines.append(f"| {b} | {a['matched']} / {a['objects']} | {f['matched']} / {f['objects']} |")
    lines += ["", "| service | peak RSS (MB) | peak PSS (MB) |", "|---|---|---|"]
    lines += [f"| {n} | {v} | {summary['peak_pss_mb'].get(n, 0)} |" for n, v in summary["peak_rss_mb"].items()]
    lines += ["", "RSS counts shared pages (Zenoh shared-memory pools, libraries) in every process that maps them; "
              "PSS divides them among their users, so PSS adds up to what the mesh holds."]
    lines += [""] + [f"![{p}]({p})" for p in plots]
    if baselines:
        lines += side_by_side(args, out, summary, baselines)
    if problems:
        lines += ["", "## Problems", ""] + [f"- {p}" for p in problems]
    text = "\n".join(lines) + "\n"
    (out / "summary.md").write_text(text)
    (out / "summary.json").write_text(json.dumps({"run": summary, "metrics": metrics, "problems": problems,
                                                  "recall_timeline": timeline},
                                                 indent=2, default=str))
    print(text)
    print(f"wrote {out}/summary.md, summary.json, {', '.join(plots)}")
    if problems:
        print("mmbev demo: this run is not what the machine gives: " + "; ".join(problems), file=sys.stderr)
        return 3
    return 0
