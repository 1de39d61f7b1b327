"""The per-frame record each stage carries forward to the next (frame id, stamps, ego pose, stage timings and
wall stamps), in every message's meta; its fields are transport.records.FrameRecord's."""
from __future__ import annotations

from mmbev.transport.records import FrameRecord

CARRIED = FrameRecord.carried()  # what a stage copies forward from its input's record


def frame_meta(src: dict, **extra) -> dict:
    """Copy the per-frame fields a downstream stage must keep (frame id, stamps, keyframe, sample token, ego pose,
    stage timings so far) and add `extra`; stage timings merge instead of replacing."""
    out = {k: src[k] for k in CARRIED if k in src}
    stage = dict(out.get("stage_s", {}))
    stage.update(extra.pop("stage_s", {}))
    out["stage_s"] = stage
    walls = dict(out.get("walls", {}))  # stage -> [arrival, pickup, publish] wall ns (timing.breakdown)
    walls.update(extra.pop("walls", {}))
    out["walls"] = walls
    out.update(extra)
    return out
