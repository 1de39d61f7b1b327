"""Regenerate the replay tests' inputs and references when a change is intended (`make replay-refs`):

    python -m tests.replay.regen                       # every service's references, from the committed inputs
    python -m tests.replay.regen --service coordinator # one service's references
    python -m tests.replay.regen --inputs [--from RUN.mcap]
        # new inputs: sensors.mcap cut from RUN.mcap (default: a fresh `mmbev up --source sim:urban --seed 11
        # --duration 2 --mode lockstep --record`), then the chain sync -> encoders -> fusion head re-run to make
        # bundles/features/detections.mcap, then every reference

Run it from the repository root with the venv's python (OMP_NUM_THREADS=1 MMBEV_DETECTOR__THREADS=1 are set for
the services). Review `git diff --stat tests/replay` before committing: a reference change is a behaviour change.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent / "service")]  # harness, chain, service_procs

import numpy as np  # noqa: E402

import chain  # noqa: E402
from harness import DATA, read_mcap, save_refs, write_mcap  # noqa: E402
from mmbev.transport import messages  # noqa: E402

SOURCE = ("sim:urban", 11, 2.0)


def record_run(out: Path) -> Path:
    scene, seed, duration = SOURCE
    subprocess.run([sys.executable, "-m", "mmbev.cli", "up", "--source", scene, "--seed", str(seed), "--duration",
                    str(duration), "--mode", "lockstep", "--record", str(out), "--status-every", "0",
                    "--log-dir", str(out.parent / "logs")], check=True, stdout=subprocess.DEVNULL)
    return out


def thin_sweep(header: bytes, payload: bytes) -> messages.Encoded:
    """Every POINT_STRIDE-th point (and its firing time) of a sweep, its metadata as recorded."""
    msg = messages.decode_message(header, payload)
    arrays = {k: np.ascontiguousarray(v[::chain.POINT_STRIDE]) for k, v in msg.arrays.items()}
    msg.arrays = arrays
    return messages.encode_message(msg)


def cut_sensors(recording: Path) -> list:
    """calibration + the first N_SWEEPS sweeps and the images, ego states and truth of their span (images up to
    the slop window after the last sweep)."""
    msgs = read_mcap(recording, ("calibration", chain.LIDAR, *chain.CAMS, "sensor/ego", "truth"))
    sweeps = sorted(chain.stamp(h) for t, h, _ in msgs if t == chain.LIDAR)[:chain.N_SWEEPS]
    first, last = sweeps[0], sweeps[-1]
    out, calib = [], None
    for t, h, p in sorted(msgs, key=lambda m: chain.stamp(m[1])):
        s = chain.stamp(h)
        if t == "calibration":
            calib = calib or (t, h, p)
        elif t == chain.LIDAR and first <= s <= last:
            out.append((t, *thin_sweep(h, p)))
        elif t in chain.CAMS and first - 100_000_000 <= s <= last + chain.SLOP_NS:
            out.append((t, h, p))
        elif t in ("sensor/ego", "truth") and s <= last:
            out.append((t, h, p))
    return [calib, *out]


def raw(outputs: list, name: str) -> list:
    return [(name, e.header, e.payload) for e in chain.frames_of(outputs, name)]


STEPS = ("sync", "encoders", "fusion_head", "coordinator", "mandatory_lane")  # in chain order
CHAINED = ("sync", "encoders", "fusion_head")  # their outputs are the next step's committed input


def steps_for(services) -> list:
    """The steps to re-run: a chained service's outputs are the next one's input, so regenerating it regenerates
    everything after it (both encoders together: features.mcap holds both)."""
    wanted = {"encoders" if s in ("camera_encoder", "lidar_encoder") else s for s in services}
    first = min((STEPS.index(s) for s in wanted if s in CHAINED), default=None)
    return [s for i, s in enumerate(STEPS) if s in wanted or (first is not None and i >= first)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--service", choices=chain.SERVICES, action="append",
                    help="only this one and what takes its outputs as input (repeatable; default: all)")
    ap.add_argument("--inputs", action="store_true", help="recut sensors.mcap from a recording, then everything")
    ap.add_argument("--from", dest="source", default=None, help="the recording to cut (default: record one)")
    args = ap.parse_args(argv)
    steps = steps_for(args.service or chain.SERVICES)
    if args.inputs:
        steps = list(STEPS)
        with tempfile.TemporaryDirectory() as tmp:
            rec = Path(args.source) if args.source else record_run(Path(tmp) / "run.mcap")
            write_mcap(DATA / "sensors.mcap", cut_sensors(rec))
    sensors = chain.load("sensors.mcap")
    if "sync" in steps:
        out = chain.run_sync(sensors)
        write_mcap(DATA / "bundles.mcap", raw(out, "bundle"))
        save_refs("sync", out, arrays_in="bundles.mcap")
    if "encoders" in steps:
        bundles = chain.load("bundles.mcap")
        feats = {s: chain.run_encoder(s, bundles, sensors) for s in ("camera_encoder", "lidar_encoder")}
        write_mcap(DATA / "features.mcap", [r for k in range(chain.N_FRAMES) for r in (
            *raw(feats["camera_encoder"][k:k + 1], "feature/camera"),
            *raw(feats["lidar_encoder"][k:k + 1], "feature/lidar"))])
        for s, out in feats.items():
            save_refs(s, out, arrays_in="features.mcap")
    if "fusion_head" in steps:
        out = chain.run_fusion(chain.load("features.mcap"), sensors)
        write_mcap(DATA / "detections.mcap", raw(out, "detections"))
        save_refs("fusion_head", out, arrays_in="detections.mcap")
    if "coordinator" in steps:
        save_refs("coordinator", chain.run_coordinator(chain.load("detections.mcap"), sensors))
    if "mandatory_lane" in steps:
        save_refs("mandatory_lane", chain.run_lane(sensors, chain.load("detections.mcap")))
    total = 0
    for p in sorted(DATA.glob("*")) + sorted((HERE / "refs").glob("*")):
        total += p.stat().st_size
        print(f"{p.relative_to(HERE.parent.parent)}: {p.stat().st_size / 1024:.0f} KiB")
    print(f"total: {total / 1024:.0f} KiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
