"""What recording costs the live mesh: `mmbev up` runs of one scene with and without `--record`, alternated
(plain, recorded, plain, recorded, ...) on the same warm machine, so both see the same load; the end-to-end latency
(sensor exposure -> detections published) and the output rate of every run, pooled per arm, and their ratio.

    python -m mmbev.mesh.record_bench --pairs 2 --duration 10 --out out/record-overhead

A benchmark, not a test: on a shared machine the absolute figures move from run to run; the ratio of the two arms
measured side by side is the figure to read.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def run_once(out: Path, name: str, args, record: bool) -> dict:
    frames = out / f"{name}.frames.jsonl"
    cmd = [sys.executable, "-m", "mmbev.cli", "up", "--source", args.source, "--seed", str(args.seed),
           "--duration", str(args.duration), "--frames", str(frames), "--summary", str(out / f"{name}.summary.json"),
           "--log-dir", str(out / f"{name}.logs")]
    mcap = out / f"{name}.mcap"
    if record:
        cmd += ["--record", str(mcap)]
    t0 = time.monotonic()
    code = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT).returncode
    wall = time.monotonic() - t0
    rows = [json.loads(line) for line in frames.read_text().splitlines() if line.strip()] if frames.exists() else []
    e2e = [r["e2e_latency_s"] for r in rows if r.get("e2e_latency_s") is not None]
    out_walls = sorted(r["arrival_wall_ns"] for r in rows if r.get("arrival_wall_ns"))
    span = (out_walls[-1] - out_walls[0]) / 1e9 if len(out_walls) > 1 else 0.0
    rec = {"run": name, "recorded": record, "exit": code, "wall_s": round(wall, 1), "frames": len(rows),
           "e2e_s": e2e, "rate_hz": (len(out_walls) - 1) / span if span > 0 else 0.0}
    if record and mcap.exists():
        rec["mcap_bytes"] = mcap.stat().st_size
        if not args.keep:
            mcap.unlink()
    return rec


def _stats(xs) -> dict:
    if not xs:
        return {"n": 0}
    a = np.asarray(xs) * 1000
    return {"n": len(xs), "p50_ms": round(float(np.median(a)), 1), "p95_ms": round(float(np.percentile(a, 95)), 1)}


def summarise(runs: list) -> dict:
    arms = {}
    for rec in (False, True):
        rs = [r for r in runs if r["recorded"] == rec]
        e2e = [x for r in rs for x in r["e2e_s"]]
        arms["recorded" if rec else "plain"] = {**_stats(e2e), "frames": sum(r["frames"] for r in rs),
                                                "rate_hz": round(float(np.median([r["rate_hz"] for r in rs])), 2)
                                                if rs else 0.0}
    p, r = arms["plain"], arms["recorded"]
    ratio = {k: round(r[k] / p[k], 3) for k in ("p50_ms", "p95_ms", "rate_hz") if p.get(k) and r.get(k)}
    return {"arms": arms, "recorded_over_plain": ratio,
            "runs": [{k: v for k, v in x.items() if k != "e2e_s"} | _stats(x["e2e_s"]) for x in runs]}


def main(argv=None) -> int:
    from mmbev.config.schema import schema_default
    p = argparse.ArgumentParser(prog="python -m mmbev.mesh.record_bench", description=__doc__.splitlines()[0])
    p.add_argument("--source", default="sim:urban")
    p.add_argument("--seed", type=int, default=schema_default("sim.seed"))
    p.add_argument("--duration", type=float, default=10.0, help="seconds of scene per run")
    p.add_argument("--pairs", type=int, default=2, help="plain + recorded runs, alternated")
    p.add_argument("--out", type=Path, default=Path("out/record-overhead"))
    p.add_argument("--keep", action="store_true", help="keep the recordings (they are ~24 MB/s of scene)")
    args = p.parse_args(argv)
    if args.pairs < 1 or args.duration <= 0:
        p.error("--pairs must be >= 1 and --duration > 0")
    args.out.mkdir(parents=True, exist_ok=True)
    from mmbev.config.schema import load_config
    from mmbev.stages.ingest.sources import open_source
    cfg = load_config(None)  # the scene rendered into the cache first: no run pays for rendering it
    open_source(args.source, args.seed, args.duration, cfg.sim.cache_dir, sim=cfg.sim, stream=False).close()
    runs = []
    for k in range(args.pairs):
        for record in (False, True):
            name = f"{k}-{'recorded' if record else 'plain'}"
            runs.append(run_once(args.out, name, args, record))
            last = runs[-1]
            print(f"{name}: exit {last['exit']}, {last['frames']} frames, e2e {_stats(last['e2e_s'])}, "
                  f"{last['rate_hz']:.2f} Hz" + (f", {last.get('mcap_bytes', 0) / 1e6:.0f} MB" if record else ""),
                  flush=True)
    summary = summarise(runs)
    (args.out / "overhead.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: summary[k] for k in ("arms", "recorded_over_plain")}, indent=2))
    return 0 if all(r["exit"] == 0 for r in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
