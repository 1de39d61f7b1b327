"""`mmbev bench --out DIR`: all nine configurations side by side on the same held-out synthetic scenes, one run.

(a) Offline (commands/bench_offline.py): every configuration through the in-process chain (mesh.chain: the
    services' own stage steps, every message through the wire codec) on the same held-out scenes (evaluation seeds
    0..99 only), one frame after another with no time pressure: per-frame inference latency from the stages' own
    seconds (lidar + camera + decode on one thread; the encoders run in parallel in the mesh, both sums are
    reported), split keyframe vs ROI frame, per stage; recall per criticality bucket on every processed frame.
(b) The end-to-end mesh (mmbev.mesh.run.run_up): dense sync vs scheduler-only vs mmbev on one short scene: frames per
    scene, e2e mean / p95, the mandatory-set latency.
Writes report.md, bench.json (headline keys at the top level) and PNG figures. Speed only as ratios of runs made
side by side in this one invocation.
"""
from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Optional

import numpy as np
from mmbev.commands.bench_offline import BUCKETS, FIRST_SWEEP, aggregate, bench_config, load_scene, run_offline

HELP = "all nine configurations side by side: per-frame latency and recall by criticality, e2e mesh table"
log = logging.getLogger("mmbev.bench")
PROFILES = ("dense", "scheduler-only", "roi", "roi-lowres", "roi-adapt-lowres", "mmbev", "mmbev-lowres", "lidar",
            "lidar-mmbev")
ROI_FUSION = ("roi", "roi-lowres", "roi-adapt-lowres", "mmbev", "mmbev-lowres")
MESH_PROFILES = ("dense", "scheduler-only", "mmbev", "lidar-mmbev")
# The four scenes from their start, plus two windows of the crossing scene where pedestrians step out and a car
# cuts in: the only place safety-critical objects are frequent enough to compare configurations on them.
BREAKDOWN_SEGMENTS = ("ingest.late",) + tuple(f"{s}.{p}" for s in ("sync", "lidar_encoder", "fusion_head")
                                               for p in ("transport", "queue", "compute"))
DEFAULT_SCENES = "urban:3,intersection:5,highway:7,parking:9,crossing:1@20,crossing:2@130"


def parse_scenes(text: str) -> list:
    """'urban:3,crossing:2@130' -> [("urban", 3, 9), ("crossing", 2, 130)]."""
    out = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        head, _, first = item.partition("@")
        scenario, _, seed = head.partition(":")
        try:
            seed_i, first_i = int(seed), int(first) if first else FIRST_SWEEP
        except ValueError:
            raise ValueError(f"scene {item!r}: expected scenario:seed[@first_sweep] with integers") from None
        if not scenario or first_i < FIRST_SWEEP:
            raise ValueError(f"scene {item!r}: needs a scenario name and first_sweep >= {FIRST_SWEEP}")
        out.append((scenario, seed_i, first_i))
    if not out:
        raise ValueError("no scenes given")
    return out


def add_arguments(p) -> None:
    p.add_argument("--out", required=True, help="output folder (report.md, bench.json, *.png)")
    p.add_argument("--quick", action="store_true", help="one scene, a few frames, no mesh run (tests)")
    p.add_argument("--scenes", default=DEFAULT_SCENES,
                   help="scenario:seed[@first_sweep] list (evaluation seeds 0..99); first_sweep (default 9, the "
                        "first with 10 sweeps of history) picks the window, e.g. where a scene's conflicts happen")
    p.add_argument("--frames", type=int, default=16, help="frames per scene (offline part)")
    p.add_argument("--step", type=int, default=2, help="LiDAR sweeps between processed frames (2: 10 Hz)")
    p.add_argument("--mesh", choices=("on", "off"), default=None, help="run the e2e mesh table (default: on, off "
                                                                       "with --quick)")
    p.add_argument("--mesh-scenes", default=DEFAULT_MESH_SCENES,
                   help="live mesh scenes, scenario:seed[:duration_s] (rendered once into the cache)")
    p.add_argument("--mesh-duration", type=float, default=20.0, help="duration of a mesh scene that gives none (s)")
    p.add_argument("--mesh-only", action="store_true", help="only the live mesh part (no offline configurations)")
    p.add_argument("--mesh-profiles", default=None, help=f"mesh configurations (default {','.join(MESH_PROFILES)})")
    p.add_argument("--mesh-repeats", type=int, default=3,
                   help="runs of each mesh configuration, interleaved; the table shows their medians")
    p.add_argument("--profiles", default=",".join(PROFILES))


# ------------------------------------------------------------------------------------------------ mesh
MESH_KEYS = ("frames", "frames_live", "e2e_mean_s", "e2e_p95_s", "roi_frames", "lidar_only_frames", "mandatory_mean_s",
             "mandatory_p95_s", "restarts", "lane_frames", "lane_rate_hz", "lane_latency_mean_s",
             "lane_latency_p50_s", "lane_latency_p95_s", "full_rate_hz", "stalls", "cpu_cores_total",
             "cpu_full_frame_cores", "cpu_s_per_full_frame", "keyframes_before_output")
DEFAULT_MESH_SCENES = "urban:7:30,crossing:2:20,highway:7:20"


def parse_mesh_scenes(text: str, default_duration_s: float) -> list:
    """'urban:7:30,crossing:2' -> [("urban", 7, 30.0), ("crossing", 2, default_duration_s)]."""
    out = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        parts = item.split(":")
        try:
            scenario, seed = parts[0], int(parts[1])
            duration = float(parts[2]) if len(parts) > 2 else float(default_duration_s)
        except (IndexError, ValueError):
            raise ValueError(f"mesh scene {item!r}: expected scenario:seed[:duration_s]") from None
        if not scenario or duration <= 0 or len(parts) > 3:
            raise ValueError(f"mesh scene {item!r}: expected scenario:seed[:duration_s] with a positive duration")
        out.append((scenario, seed, duration))
    if not out:
        raise ValueError("no mesh scenes given")
    return out


def _live_recall(summary: dict, results_path: str) -> dict:
    """The live results (what the mesh had published at each keyframe instant) scored by bucket."""
    from mmbev.config.schema import load_config
    from mmbev.evaluation.dataset import EvaluationError
    from mmbev.evaluation.nuscenes import evaluate, recall_timeline
    try:
        metrics = evaluate(summary["dataset"], results_path, load_config())
    except (EvaluationError, ValueError, KeyError, OSError) as err:
        log.warning("live scoring of %s failed: %s", results_path, err)
        return {}
    buckets = metrics["criticality_recall"]["buckets"]
    out = {b: {"matched": buckets[b].get("matched"), "objects": buckets[b].get("objects")} for b in BUCKETS
           if b in buckets}
    out["mAP"], out["mAVE"] = metrics["nuscenes"].get("mAP"), metrics["nuscenes"]["tp_errors"].get("mAVE")
    try:  # the same, from the first keyframe with anything published on (start-up apart)
        out["from_first_output"] = recall_timeline(summary["dataset"], results_path, load_config())["from_first_output"]
    except (EvaluationError, ValueError, KeyError, OSError) as err:
        log.warning("the from-first-output scoring of %s failed: %s", results_path, err)
    return out


def _pooled(recalls: list, bucket: str) -> dict:
    """One bucket's recall pooled over runs ({bucket: {"matched", "objects"}} each, a missing one counting 0)."""
    m = sum((r.get(bucket) or {}).get("matched") or 0 for r in recalls)
    n = sum((r.get(bucket) or {}).get("objects") or 0 for r in recalls)
    return {"matched": m, "objects": n, "recall": m / n if n else None}


def run_mesh(out: Path, scene: str, duration_s: float, repeats: int = 1, profiles=MESH_PROFILES) -> dict:
    """Each profile's mesh run on each scene `repeats` times, the profiles interleaved (dense, scheduler-only,
    mmbev, lidar-mmbev, dense, ...) so a slow spell of the machine hits them alike. Every run is scored live (the
    newest publications at each keyframe instant, evaluation.publications.live_detections). Per profile: the median of each
    figure over its runs, recall pooled over them by bucket, and the runs themselves under "runs"."""
    from mmbev.config.schema import load_config
    from mmbev.mesh.processes import free_port
    from mmbev.mesh.run import run_up, UpOptions
    from mmbev.stages.ingest.sources import open_source
    scenes = parse_mesh_scenes(scene, duration_s)
    sim = load_config().sim
    for scenario, seed, dur in scenes:  # every profile replays the same cached scene: none pays for its rendering
        open_source(f"sim:{scenario}", int(seed), dur, sim.cache_dir, sim=sim, stream=False).close()
    census = {}  # what each scene holds, by the criticality model on its ground truth
    try:
        from mmbev.sim.threats import census as threat_census
        from mmbev.sim.world import World
        for scenario, seed, dur in scenes:
            census[f"{scenario}:{seed}"] = threat_census(World(scenario, int(seed), sim=sim), load_config()).as_dict()
    except (ValueError, OSError) as err:  # a recorded source, not a sim scene
        log.info("no threat census: %s", err)
    runs = {prof: [] for prof in profiles}
    total, done = len(scenes) * int(repeats) * len(profiles), 0
    for scenario, seed, dur in scenes:
        for r in range(int(repeats)):
            for prof in profiles:
                done += 1
                log.info("mesh run %d of %d: %s seed %d (%g s), profile %s, repeat %d", done, total, scenario, seed,
                         dur, prof, r + 1)
                stem = out / f"mesh-{scenario}-{seed}-{prof}-{r}"
                frames_path = Path(f"{stem}-frames.jsonl")
                summary = run_up(UpOptions(source=f"sim:{scenario}", seed=int(seed), profile=prof, duration_s=dur,
                                           results_path=f"{stem}.json", frames_path=str(frames_path),
                                           port=free_port(), log_dir=f"{stem}-logs", status_every_s=10.0))
                frames = [json.loads(line) for line in open(frames_path) if line.strip()]
                mand = [f["mandatory_latency_s"] for f in frames if f.get("mandatory_latency_s") is not None]
                run = {k: summary.get(k) for k in MESH_KEYS}
                run.update(scene=f"{scenario}:{seed}:{dur:g}", repeat=r,
                           # run_up counts restarts per service; the table wants how many happened
                           restarts=int(sum(dict(summary.get("restarts", {})).values())),
                           stalls=len(summary.get("stalls", [])),
                           full_rate_hz=(summary.get("frames_live") or 0) / dur,
                           # keyframe instants with nothing published yet (start-up): the strict recall counts them
                           keyframes_before_output=(summary.get("live_coverage") or {}).get("without_any"),
                           cpu_cores=summary.get("cpu_cores") or {},
                           breakdown={k: v["mean_s"] for k, v in (summary.get("breakdown") or {}).items()},
                           live_recall=_live_recall(summary, f"{stem}.json") if "dataset" in summary else {},
                           live_misses=summary.get("live_misses"))
                if summary.get("lane_frames"):  # the lane is the mandatory set's publisher
                    run["mandatory_mean_s"] = summary.get("lane_latency_mean_s")
                    run["mandatory_p95_s"] = summary.get("lane_latency_p95_s")
                else:  # mandatory-first out of each full frame
                    run["mandatory_mean_s"] = float(np.mean(mand)) if mand else None
                    run["mandatory_p95_s"] = float(np.percentile(mand, 95)) if mand else None
                runs[prof].append(run)
                log.info("mesh %s %s:%s run %d/%d: %s", prof, scenario, seed, r + 1, repeats,
                         {k: run[k] for k in ("frames_live", "e2e_mean_s", "e2e_p95_s", "lane_rate_hz")})
    table = {}
    for prof, rs in runs.items():
        strict = [x.get("live_recall") or {} for x in rs]
        recall = {b: {**_pooled(strict, b), "from_first_output": _pooled(
            [r.get("from_first_output") or {} for r in strict], b)} for b in BUCKETS}
        segs = sorted({k for x in rs for k in x.get("breakdown", {})})
        procs = sorted({k for x in rs for k in x.get("cpu_cores", {}) if not k.endswith(".standby")})
        misses = [dict(m, scene=x["scene"], repeat=x["repeat"]) for x in rs
                  for m in ((x.get("live_misses") or {}).get("misses") or [])]
        tls = [((x.get("live_misses") or {}).get("threat_latency_s") or {}) for x in rs]
        delays = [d for t in tls for d in (t.get("delays_s") or [])]
        leads = [d for t in tls for d in (t.get("leads_s") or [])]
        table[prof] = {**{k: _median(x.get(k) for x in rs) for k in MESH_KEYS}, "scene_s": duration_s,
                       "misses": misses,
                       "threat_latency_s": {"threats_published": len(delays),
                                            "median_s": float(np.median(delays)) if delays else None,
                                            "max_s": float(np.max(delays)) if delays else None,
                                            "threats": sum(int((x.get("live_misses") or {}).get("threats") or 0)
                                                           for x in rs),
                                            "late": sum(int(t.get("not_published_by_first_critical_keyframe")
                                                            or 0) for t in tls),
                                            "lead_median_s": float(np.median(leads)) if leads else None},
                       "scenes": [f"{a}:{b}:{c:g}" for a, b, c in scenes], "repeats": int(repeats),
                       "census": census,
                       "live_recall": recall,
                       "breakdown": {k: _median(x.get("breakdown", {}).get(k) for x in rs) for k in segs},
                       "cpu_cores": {k: _median(x.get("cpu_cores", {}).get(k) for x in rs) for k in procs},
                       "runs": rs}
    return table


def paired_ratio(mesh: dict, base: str, other: str, key: str) -> Optional[float]:
    """Median over the side-by-side runs (same scene, same repeat) of base[key] / other[key]."""
    b = {(x.get("scene"), x.get("repeat")): x.get(key) for x in mesh.get(base, {}).get("runs", [])}
    ratios = [b[(x.get("scene"), x.get("repeat"))] / x[key] for x in mesh.get(other, {}).get("runs", [])
              if x.get(key) and b.get((x.get("scene"), x.get("repeat")))]
    return float(np.median(ratios)) if ratios else None


def _median(values):
    vals = [v for v in values if v is not None]
    if not vals:
        return None
    m = float(np.median(vals))
    return int(round(m)) if all(isinstance(v, int) for v in vals) else m


# ------------------------------------------------------------------------------------------------ report
def headlines(agg: dict, mesh: dict) -> dict:
    h = {}
    dense = agg.get("dense")
    mm = agg.get("mmbev")
    if dense and mm and "roi" in mm["by_kind"]:
        h["roi_frame_speedup"] = dense["total_ms_mean"] / mm["by_kind"]["roi"]["total_ms_mean"]
    geo = [agg[p]["recall"]["geometry_critical"]["recall"] for p in ROI_FUSION + ("lidar-mmbev",)
           if p in agg and agg[p]["recall"]["geometry_critical"]["recall"] is not None]
    h["geom_recall_min"] = min(geo) if geo else None
    if dense and dense["recall"]["safety_critical"]["recall"] is not None:
        base = dense["recall"]["safety_critical"]["recall"]
        drops = [(base - agg[p]["recall"]["safety_critical"]["recall"]) * 100 for p in ROI_FUSION if p in agg]
        h["safety_drop_pp"] = max(drops) if drops else None
    # the same two with class-agnostic matching, and the selector's coverage of the mandatory objects
    geo_any = [agg[p]["recall"]["geometry_critical"]["recall_any_class"] for p in ROI_FUSION + ("lidar-mmbev",)
               if p in agg and agg[p]["recall"]["geometry_critical"]["recall_any_class"] is not None]
    h["geom_recall_min_any_class"] = min(geo_any) if geo_any else None
    if dense and dense["recall"]["safety_critical"]["recall_any_class"] is not None:
        base = dense["recall"]["safety_critical"]["recall_any_class"]
        drops = [(base - agg[p]["recall"]["safety_critical"]["recall_any_class"]) * 100 for p in ROI_FUSION
                 if p in agg]
        h["safety_drop_pp_any_class"] = max(drops) if drops else None
    cov = [agg[p]["recall"][b]["roi_coverage"] for p in ROI_FUSION + ("lidar-mmbev",) if p in agg
           for b in ("geometry_critical", "safety_critical") if agg[p]["recall"][b]["roi_coverage"] is not None]
    h["mandatory_roi_coverage_min"] = min(cov) if cov else None
    if mesh.get("dense") and mesh.get("mmbev") and mesh["mmbev"]["e2e_mean_s"]:
        d, m = mesh["dense"], mesh["mmbev"]
        h["e2e_mean_speedup"] = d["e2e_mean_s"] / m["e2e_mean_s"]
        h["e2e_p95_speedup"] = d["e2e_p95_s"] / m["e2e_p95_s"]
        # frames out while the scene plays (the paper's frames per scene: a late frame is no use to a planner);
        # frames_ratio_all counts every frame eventually out, which the lockstep baseline wins by queueing
        if m.get("frames_live") is not None and d.get("frames_live"):
            h["frames_ratio"] = m["frames_live"] / d["frames_live"]
        h["frames_ratio_all"] = m["frames"] / max(d["frames"], 1)
        if m["mandatory_mean_s"]:
            h["mandatory_latency_fraction"] = m["mandatory_mean_s"] / m["e2e_mean_s"]
        d_all = ((d.get("live_recall") or {}).get("all") or {}).get("recall")
        m_all = ((m.get("live_recall") or {}).get("all") or {}).get("recall")
        h["live_recall_all_drop_pp_vs_dense"] = 100 * (d_all - m_all) if d_all is not None and m_all is not None \
            else None
        so = mesh.get("scheduler-only")
        if so and so["e2e_mean_s"]:  # the ROI mechanisms alone, both sides freshest-wins
            h["e2e_mean_speedup_vs_scheduler_only"] = so["e2e_mean_s"] / m["e2e_mean_s"]
            h["e2e_p95_speedup_vs_scheduler_only"] = so["e2e_p95_s"] / m["e2e_p95_s"]
            # the same as medians of the per-run ratios (same scene, same repeat: measured side by side)
            h["e2e_mean_speedup_vs_scheduler_only_paired"] = paired_ratio(mesh, "scheduler-only", "mmbev",
                                                                          "e2e_mean_s")
            h["e2e_p95_speedup_vs_scheduler_only_paired"] = paired_ratio(mesh, "scheduler-only", "mmbev",
                                                                         "e2e_p95_s")
            h["frames_live_ratio_vs_scheduler_only"] = paired_ratio(mesh, "mmbev", "scheduler-only", "frames_live")
        h["lane_rate_hz"], h["lane_latency_p95_s"] = m.get("lane_rate_hz"), m.get("lane_latency_p95_s")
        for bucket in ("all", "geometry_critical", "safety_critical"):
            h[f"live_recall_{bucket}_mmbev"] = (m.get("live_recall") or {}).get(bucket, {}).get("recall")
        if so and (so.get("live_recall") or {}).get("all", {}).get("recall") is not None and \
                h["live_recall_all_mmbev"] is not None:
            h["live_recall_all_drop_pp_vs_scheduler_only"] = 100 * (so["live_recall"]["all"]["recall"]
                                                                    - h["live_recall_all_mmbev"])
    for k in ("roi_frame_speedup", "e2e_mean_speedup", "e2e_p95_speedup", "frames_ratio", "geom_recall_min",
              "safety_drop_pp", "mandatory_latency_fraction", "geom_recall_min_any_class", "safety_drop_pp_any_class",
              "mandatory_roi_coverage_min", "frames_ratio_all", "e2e_mean_speedup_vs_scheduler_only",
              "e2e_p95_speedup_vs_scheduler_only", "e2e_mean_speedup_vs_scheduler_only_paired",
              "e2e_p95_speedup_vs_scheduler_only_paired", "frames_live_ratio_vs_scheduler_only", "lane_rate_hz",
              "lane_latency_p95_s", "live_recall_all_mmbev", "live_recall_geometry_critical_mmbev",
              "live_recall_safety_critical_mmbev", "live_recall_all_drop_pp_vs_scheduler_only",
              "live_recall_all_drop_pp_vs_dense"):
        h.setdefault(k, None)
    return h


def _f(v, fmt="{:.1f}"):
    return "–" if v is None else fmt.format(v)


def markdown(h: dict, agg: dict, mesh: dict, args_desc: str) -> str:
    lines = ["# mmbev bench", "", args_desc, "", "## Headline (ratios from this one run)", ""]
    for k, v in h.items():
        lines.append(f"- `{k}`: {_f(v, '{:.3f}')}")
    lines += ["", "## 1. Accuracy vs per-frame inference latency", "",
              "| config | frames | mean ms | p95 ms | crit. path ms | recall all | geometry | safety | optional |"
              " LiDAR-only | sweeps |", "|" + "---|" * 11]
    for p, a in agg.items():
        r = a["recall"]
        lines.append(f"| {p} | {a['frames']} | {a['total_ms_mean']:.0f} | {a['total_ms_p95']:.0f} | "
                     f"{a['critical_path_ms_mean']:.0f} | " + " | ".join(_f(r[b]["recall"] and 100 * r[b]["recall"])
                                                                          + f" ({r[b]['matched']}/{r[b]['objects']})"
                                                                          for b in BUCKETS)
                     + f" | {a['lidar_only_frames']} | {a['sweeps_mean']:.1f} |")
    lines += ["", "Mandatory objects three ways: matched with the right class (the table above), matched as any "
              "object (an obstacle found under the wrong class is still found), and inside the frame's LiDAR ROIs "
              "(the selector's own guarantee, apart from the detector; full-frame passes cover everything).", "",
              "| config | geometry: class / any / in ROIs | safety: class / any / in ROIs |", "|---|---|---|"]
    for p, a in agg.items():
        cells = []
        for b in ("geometry_critical", "safety_critical"):
            r = a["recall"][b]
            cells.append(" / ".join(_f(v if v is None else 100 * v) for v in
                                    (r["recall"], r["recall_any_class"], r["roi_coverage"])) + f" (n={r['objects']})")
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    lines += ["", "## 2. Latency split: keyframe vs ROI frame, per stage (ms, mean)", "",
              "| config | kind | frames | total | LiDAR | camera | decode |", "|" + "---|" * 7]
    for p, a in agg.items():
        for kind, kd in a["by_kind"].items():
            lines.append(f"| {p} | {kind} | {kd['frames']} | {kd['total_ms_mean']:.0f} | {kd['lidar_ms_mean']:.0f} | "
                         f"{kd['camera_ms_mean']:.0f} | {kd['decode_ms_mean']:.0f} |")
    if mesh:
        first = next(iter(mesh.values()))
        reps = first.get("repeats", 1)
        lines += ["", "## 3. The live mesh (run_up, real Zenoh, every service its own process): what counts", "",
                  f"Scenes {', '.join(first.get('scenes', []))}; {reps} interleaved run{'s' if reps > 1 else ''} of "
                  "each configuration per scene; figures are medians over the runs, recall is pooled over them. "
                  "Recall is live: at every keyframe instant, the newest mandatory set and full frame published by "
                  "then, moved by v*dt. Every run is in bench.json under mesh.<config>.runs.", "",
                  "| config | full frames out while playing | full-frame rate Hz | e2e mean ms | e2e p95 ms | "
                  "mandatory out: rate Hz | mandatory mean ms | mandatory p95 ms | live recall all | geometry | "
                  "safety | geometry from the first output on | safety from the first output on | LiDAR-only | "
                  "stalls |", "|" + "---|" * 15]
        for p, m in mesh.items():
            rec = m.get("live_recall") or {}
            cells = [_f((rec.get(b) or {}).get("recall") and 100 * rec[b]["recall"])
                     + f" ({(rec.get(b) or {}).get('matched')}/{(rec.get(b) or {}).get('objects')})"
                     for b in ("all", "geometry_critical", "safety_critical")]
            cells += [f"{(rec.get(b) or {}).get('from_first_output', {}).get('matched')}/"
                      f"{(rec.get(b) or {}).get('from_first_output', {}).get('objects')}"
                      for b in ("geometry_critical", "safety_critical")]
            lines.append(f"| {p} | {_f(m.get('frames_live'), '{:d}')} | {_f(m.get('full_rate_hz'), '{:.2f}')} | "
                         f"{_f(m['e2e_mean_s'] and m['e2e_mean_s'] * 1e3, '{:.0f}')} | "
                         f"{_f(m['e2e_p95_s'] and m['e2e_p95_s'] * 1e3, '{:.0f}')} | "
                         f"{_f(m.get('lane_rate_hz'), '{:.1f}') if m.get('lane_frames') else 'per frame'} | "
                         f"{_f(m['mandatory_mean_s'] and m['mandatory_mean_s'] * 1e3, '{:.0f}')} | "
                         f"{_f(m.get('mandatory_p95_s') and m['mandatory_p95_s'] * 1e3, '{:.0f}')} | "
                         + " | ".join(cells) + f" | {m['lidar_only_frames']} | {m.get('stalls')} |")
        census = first.get("census") or {}
        if census:
            lines += ["", "What each scene holds, by the criticality model on its ground truth (mmbev.sim.threats: "
                      "keyframe instances scored as the live recall scores them):", "",
                      "| scene | keyframes | scored objects | safety-critical | geometry-critical | threat objects | "
                      "safety-critical by class |", "|---|---|---|---|---|---|---|"]
            for sc, c in census.items():
                lines.append(f"| {sc} | {c['keyframes']} | {c['scored']} | {c['safety_critical']} | "
                             f"{c['geometry_critical']} | {c['threat_objects']} | "
                             + ", ".join(f"{k} {v}" for k, v in sorted(c["safety_by_class"].items())) + " |")
        lines += ["", "Every mandatory instance missed live, named (evaluation.misses; position in the ego frame, "
                  "the nearest box of the lane's and of the full frame's newest output, its distance and age):", ""]
        for p, m in mesh.items():
            ms = m.get("misses") or []
            tl = m.get("threat_latency_s") or {}
            causes = {}
            for x in ms:
                causes[x["cause"]] = causes.get(x["cause"], 0) + 1
            lines.append(f"- **{p}**: {len(ms)} missed; by cause: "
                         + (", ".join(f"{k} {v}" for k, v in sorted(causes.items())) or "none")
                         + (f". Threats: {tl.get('threats')}; published by the lane as mandatory by their first "
                            f"safety-critical keyframe: {tl.get('threats', 0) - tl.get('late', 0)} (median lead "
                            f"{_f(tl.get('lead_median_s') and tl['lead_median_s'] * 1e3, '{:.0f}')} ms); from the "
                            f"lane's first observation to that publication: median "
                            f"{_f(tl.get('median_s') is not None and tl['median_s'] * 1e3, '{:.0f}')} ms, max "
                            f"{_f(tl.get('max_s') is not None and tl['max_s'] * 1e3, '{:.0f}')} ms"
                            if tl.get("threats_published") else ""))
            for x in ms:
                near = "; ".join(f"{k}: " + (f"{v['nearest'][0]} {v['nearest'][1]} m, {v['age_s']} s old"
                                             if v and v.get("nearest") else "nothing")
                                 for k, v in (("lane", x.get("lane")), ("full frame", x.get("full"))))
                lines.append(f"  - {x['scene']} run {x['repeat']}, t {x['t_s']} s: {x['class']} at "
                             f"({x['x_m']}, {x['y_m']}) m, TTC {x['ttc_s']} s, {x['bucket']}: **{x['cause']}** "
                             f"({near})")
        lines += ["", "CPU while the scene plays, from the first full frame out to the source's end (cores per process, "
                  "median over runs; the four full-frame stages' CPU per full frame out beside the same frame "
                  "offline in section 2):", ""]
        procs = sorted({k for m in mesh.values() for k in (m.get("cpu_cores") or {})})
        lines += ["| config | " + " | ".join(procs) + " | total | full frame cores | full frame CPU ms / frame | "
                  "keyframes before any output |", "|" + "---|" * (len(procs) + 5)]
        for p, m in mesh.items():
            cc = m.get("cpu_cores") or {}
            lines.append(f"| {p} | " + " | ".join(_f(cc.get(k), "{:.2f}") for k in procs)
                         + f" | {_f(m.get('cpu_cores_total'), '{:.2f}')} | {_f(m.get('cpu_full_frame_cores'), '{:.2f}')}"
                         f" | {_f(m.get('cpu_s_per_full_frame') and m['cpu_s_per_full_frame'] * 1e3, '{:.0f}')} | "
                         f"{_f(m.get('keyframes_before_output'), '{:d}')} |")
        lines += ["", "Where a full frame's time goes (mean ms per segment, median over runs; breakdown.png):", "",
                  "| config | " + " | ".join(BREAKDOWN_SEGMENTS) + " |", "|" + "---|" * (len(BREAKDOWN_SEGMENTS) + 1)]
        for p, m in mesh.items():
            bd = m.get("breakdown") or {}
            lines.append(f"| {p} | " + " | ".join(_f(bd.get(k) and bd[k] * 1e3, "{:.0f}") for k in
                                                   BREAKDOWN_SEGMENTS) + " |")
    lines += ["", "Figures: accuracy_vs_latency.png, latency_split.png, e2e_table.png, tradeoff.png, mandatory.png, "
              "breakdown.png", ""]
    return "\n".join(lines)


def figures(out: Path, agg: dict, mesh: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(agg)
    lat = [agg[p]["total_ms_mean"] for p in names]
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for b, mk in zip(("all", "geometry_critical", "safety_critical"), "os^"):
        ax.scatter(lat, [100 * (agg[p]["recall"][b]["recall"] or 0) for p in names], marker=mk, label=b)
    for p, x in zip(names, lat):
        ax.annotate(p, (x, 100 * (agg[p]["recall"]["all"]["recall"] or 0)), fontsize=7)
    ax.set_xlabel("per-frame inference latency (ms, mean)"), ax.set_ylabel("recall (%)"), ax.legend()
    fig.tight_layout(), fig.savefig(out / "accuracy_vs_latency.png", dpi=110), plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 4.5))
    labels, i = [], 0
    for p in names:
        for kind, kd in agg[p]["by_kind"].items():
            b = 0.0
            for stage, c in (("lidar_ms_mean", "tab:blue"), ("camera_ms_mean", "tab:orange"),
                             ("decode_ms_mean", "tab:green")):
                ax.bar(i, kd[stage], bottom=b, color=c, label=stage if i == 0 else None)
                b += kd[stage]
            labels.append(f"{p}\n{kind}")
            i += 1
    ax.set_xticks(range(len(labels)), labels, rotation=70, fontsize=6), ax.set_ylabel("ms"), ax.legend()
    fig.tight_layout(), fig.savefig(out / "latency_split.png", dpi=110), plt.close(fig)

    _mesh_bars(plt, out / "e2e_table.png", mesh, ("e2e_mean_s", "e2e mean"), ("e2e_p95_s", "e2e p95"), "ms",
               frames=True)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for b, mk in (("all", "o"), ("optional", "v")):
        ax.plot(lat, [100 * (agg[p]["recall"][b]["recall"] or 0) for p in names], mk, label=b)
    for p, x in zip(names, lat):
        ax.annotate(p, (x, 100 * (agg[p]["recall"]["all"]["recall"] or 0)), fontsize=7)
    ax.set_xlabel("mean per-frame latency (ms)"), ax.set_ylabel("recall (%)"), ax.legend()
    fig.tight_layout(), fig.savefig(out / "tradeoff.png", dpi=110), plt.close(fig)

    _mesh_bars(plt, out / "mandatory.png", mesh, ("mandatory_mean_s", "mandatory set"),
               ("e2e_mean_s", "full frame"), "ms from exposure (mean)")
    breakdown_figure(plt, out / "breakdown.png", mesh)


def breakdown_figure(plt, path: Path, mesh: dict) -> None:
    """Stacked bars, one per mesh configuration: a full frame's mean latency split into transport, queueing and
    compute per stage along the critical path (mmbev.evaluation.latency)."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    names = [p for p in mesh if mesh[p].get("breakdown")]
    colors = {"late": "tab:red", "transport": "tab:gray", "queue": "tab:orange", "compute": "tab:blue"}
    for i, p in enumerate(names):
        bottom = 0.0
        for k in BREAKDOWN_SEGMENTS:
            v = (mesh[p]["breakdown"].get(k) or 0.0) * 1e3
            ax.bar(i, v, bottom=bottom, color=colors[k.split(".")[1]], edgecolor="white", linewidth=0.5)
            if v > 40:
                ax.annotate(k.replace(".", "\n"), (i, bottom + v / 2), ha="center", va="center", fontsize=6)
            bottom += v
    for kind, c in colors.items():
        ax.bar(0, 0, color=c, label=kind)
    ax.set_xticks(range(len(names)), names), ax.set_ylabel("ms from sensor exposure (mean)"), ax.legend()
    ax.set_title("where a full frame's time goes")
    fig.tight_layout(), fig.savefig(path, dpi=110), plt.close(fig)


def _mesh_bars(plt, path: Path, mesh: dict, left: tuple, right: tuple, ylabel: str, frames: bool = False) -> None:
    """Two bars per mesh configuration (mesh-table keys in seconds, drawn in ms)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    if mesh:
        mp = list(mesh)
        x = np.arange(len(mp))
        for dx, (key, label) in ((-0.2, left), (0.2, right)):
            ax.bar(x + dx, [(mesh[p][key] or 0) * 1e3 for p in mp], 0.4, label=label)
        if frames:
            for xi, p in zip(x, mp):
                ax.annotate(f"{mesh[p]['frames']} frames", (xi, 0), fontsize=7, ha="center")
        ax.set_xticks(x, mp), ax.set_ylabel(ylabel), ax.legend()
    fig.tight_layout(), fig.savefig(path, dpi=110), plt.close(fig)


def run(args) -> int:
    import torch
    from mmbev.config.schema import load_config
    from mmbev.model.detector import Detector
    if args.mesh_repeats < 1:  # refused before minutes of offline work, not after
        raise SystemExit("--mesh-repeats must be at least 1")
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scenes = parse_scenes(args.scenes)
    n_frames = args.frames
    if args.quick:
        scenes, n_frames = scenes[:1], min(n_frames, 6)
    profiles = [p for p in args.profiles.split(",") if p]
    mesh_profiles = [p for p in (args.mesh_profiles or ",".join(MESH_PROFILES)).split(",") if p]
    parse_mesh_scenes(args.mesh_scenes, args.mesh_duration)  # refused before minutes of offline work, not after
    detectors = {} if args.mesh_only else {"fusion": Detector("fusion", threads=1),
                                           "lidar": Detector("lidar", threads=1)}
    records = []
    for p in profiles:
        bench_config(p)  # an unknown profile is refused before minutes of offline work, not after
    base = load_config()  # the cache folder and the sim's live size, as the mesh part renders them
    for scenario, seed, first in ([] if args.mesh_only else scenes):
        scene = load_scene(scenario, seed, n_frames, args.step, first, base)
        for d in detectors.values():
            d.warm_up(scene.rig)
        for p in profiles:
            t = time.time()
            records += run_offline(p, scene, detectors, args.step)
            log.info("%s %s: %d frames in %.1f s", scene.name, p, len(scene.frame_stamps), time.time() - t)
    agg = aggregate(records)

    def write_json(mesh: dict) -> dict:
        h = headlines(agg, mesh)
        (out / "bench.json").write_text(json.dumps({**h, "offline": agg, "mesh": mesh, "frames": records},
                                                   indent=1, default=float))
        return h
    mesh_on = args.mesh_only or args.mesh == "on" or (args.mesh is None and not args.quick)
    if mesh_on:  # the offline part took minutes: keep it even if a mesh run fails
        write_json({})
    mesh = run_mesh(out, args.mesh_scenes, args.mesh_duration, args.mesh_repeats, mesh_profiles) if mesh_on else {}
    h = write_json(mesh)
    mesh_desc = f"{args.mesh_scenes}, {args.mesh_repeats} run(s) each" if mesh_on else "not run"
    desc = (f"Scenes {args.scenes if not args.quick else '%s:%s@%s' % scenes[0]} (evaluation seeds), {n_frames} frames "
            f"each every {args.step} sweeps; mesh: {mesh_desc}. Latency: one torch "
            "thread, lidar + camera + decode in sequence (`crit. path` = max(lidar, camera) + decode, as in the mesh)."
            " Keyframe = a full pass the coordinator scheduled; full = a full pass with ROIs off.")
    (out / "report.md").write_text(markdown(h, agg, mesh, desc))
    figures(out, agg, mesh)
    print(json.dumps(h, indent=1))
    return 0
