"""Where a frame's time goes (DESIGN 5, 'Latency'): its end-to-end latency split into transport, queueing and compute
per stage, from the wall-clock stamps each stage adds to the frame record (meta "walls": stage -> [arrival on that
process, pickup by its loop, publish]), starting at the sensor's exposure instant on the live timeline.

    sensor exposure -> [late] ingest publish -> [transport] sync [queue, compute] -> [transport] lidar_encoder [queue, compute]
                    -> [transport] fusion_head [queue, compute] -> published

The segments of the critical path add up to the frame's e2e latency. The camera branch runs beside the LiDAR one; the
fusion head's compute includes its wait for the camera features (stage_s.camera_wait). Pure; no transport import."""
from __future__ import annotations

from typing import Mapping, Optional, Sequence

import numpy as np

CRITICAL_PATH = ("sync", "lidar_encoder", "fusion_head")


def frame_breakdown(exposure_wall_ns: int, walls: Mapping) -> Optional[dict]:
    """{segment: seconds} along the critical path, segments named '<stage>.transport|queue|compute' in order; None
    when a stage's stamps are missing (e.g. an older peer)."""
    out: dict = {}
    prev = int(exposure_wall_ns)
    ing = (walls or {}).get("ingest")
    if ing and isinstance(ing[-1], int) and ing[-1] >= prev:  # the source's own lateness (a busy ingest)
        out["ingest.late"] = (int(ing[-1]) - prev) * 1e-9
        prev = int(ing[-1])
    for stage in CRITICAL_PATH:
        w = walls.get(stage) if walls else None
        if not w or len(w) != 3 or not all(isinstance(v, int) and v > 0 for v in w):
            return None
        arrival, pickup, publish = (int(v) for v in w)
        out[f"{stage}.transport"] = (arrival - prev) * 1e-9
        out[f"{stage}.queue"] = (pickup - arrival) * 1e-9
        out[f"{stage}.compute"] = (publish - pickup) * 1e-9
        prev = publish
    return out


def camera_branch(walls: Mapping) -> Optional[dict]:
    """The camera encoder's own transport (from sync's publish), queueing and compute, when the frame fused it."""
    s, c = (walls or {}).get("sync"), (walls or {}).get("camera_encoder")
    if not s or not c or len(c) != 3 or not all(isinstance(v, int) and v > 0 for v in (*s, *c)):
        return None
    return {"camera_encoder.transport": (c[0] - s[2]) * 1e-9, "camera_encoder.queue": (c[1] - c[0]) * 1e-9,
            "camera_encoder.compute": (c[2] - c[1]) * 1e-9}


def summarize_breakdown(frames: Sequence[Mapping]) -> dict:
    """Mean / p50 / p95 of every segment over the frames that carry the stamps: {segment: {mean_s, p50_s, p95_s}},
    critical-path segments first, in order, then the camera branch."""
    rows: dict = {}
    for f in frames:
        walls = f.get("walls") or {}
        for part in (frame_breakdown(f.get("exposure_wall_ns") or 0, walls), camera_branch(walls)):
            for k, v in (part or {}).items():
                rows.setdefault(k, []).append(v)
    order = ["ingest.late"] + [f"{s}.{p}" for s in (*CRITICAL_PATH, "camera_encoder")
                               for p in ("transport", "queue", "compute")]
    return {k: {"mean_s": float(np.mean(rows[k])), "p50_s": float(np.percentile(rows[k], 50)),
                "p95_s": float(np.percentile(rows[k], 95)), "frames": len(rows[k])} for k in order if k in rows}
