"""The threat census of a scene: which of its keyframe instances are safety-critical (TTC under the class's
threshold) or geometry-critical, by the criticality model itself (mmbev.coordinator.criticality.classify) on the
world's ground truth -- so a scenario written to hold threats is checked to hold them, with the same scored set the
live recall counts (the ten classes within eval.max_range_m of the ego, at least one LiDAR point).

Pure: the world and the criticality model; `mmbev threats` prints it, the threat suite's test asserts it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mmbev.config.schema import Config
from mmbev.coordinator.criticality import classify
from mmbev.core.geometry import quat_to_rotmat
from mmbev.core.sensors import LIDAR

# The threat suite (configs/scenarios/threat-*.yaml) and the seeds its bench plays: none of them is in training.
THREAT_SCENARIOS: tuple[str, ...] = ("threat-stepout", "threat-cutin", "threat-leftturn", "threat-highway")


@dataclass
class Census:
    scene: str
    keyframes: int = 0
    scored: int = 0
    safety: dict = field(default_factory=dict)  # class -> safety-critical keyframe instances
    geometry: dict = field(default_factory=dict)  # class -> geometry-critical keyframe instances
    instances: list = field(default_factory=list)  # (t_s, class, x, y, ttc_s, bucket) of each mandatory one
    threats: int = 0  # distinct objects safety-critical at some keyframe

    @property
    def safety_total(self) -> int:
        return int(sum(self.safety.values()))

    @property
    def geometry_total(self) -> int:
        return int(sum(self.geometry.values()))

    def as_dict(self) -> dict:
        return {"scene": self.scene, "keyframes": self.keyframes, "scored": self.scored,
                "safety_critical": self.safety_total, "geometry_critical": self.geometry_total,
                "safety_by_class": dict(self.safety), "geometry_by_class": dict(self.geometry),
                "threat_objects": self.threats}


def census(world, cfg: Config) -> Census:
    """Every keyframe of the world's scene scored like the live recall scores it: which true objects are
    safety-/geometry-critical from their true velocities relative to the ego."""
    out = Census(world.scene)
    seen_threats = set()
    keys = [s for s, ch in world.schedule() if ch == LIDAR and world._key_lookup.get((LIDAR, s)) is not None]
    for stamp in keys:
        sweep, truth = world.lidar_sweep(stamp)
        ego = world.ego_state(stamp)
        out.keyframes += 1
        boxes = [b for b in truth.boxes if b.num_lidar_pts > 0]
        if not boxes:
            continue
        r = quat_to_rotmat(ego.pose.rotation)
        centers = np.array([b.center for b in boxes], float)
        pos = ((centers - ego.pose.translation) @ r)[:, :2]
        keep = np.hypot(pos[:, 0], pos[:, 1]) <= cfg.eval.max_range_m
        boxes, pos = [b for b, k in zip(boxes, keep) if k], pos[keep]
        if not boxes:
            continue
        v_rel = (np.column_stack([np.array([b.velocity[:2] for b in boxes]) - ego.velocity[:2],
                                  np.zeros(len(boxes))]) @ r)[:, :2]
        crit = classify(pos, v_rel, [b.class_name for b in boxes], ego.speed, cfg.criticality)
        out.scored += len(boxes)
        t_s = (stamp - world.start_ns) * 1e-9
        for i, b in enumerate(boxes):
            if crit.safety_critical[i]:
                out.safety[b.class_name] = out.safety.get(b.class_name, 0) + 1
                seen_threats.add(b.instance_id)
            if crit.geometry_critical[i]:
                out.geometry[b.class_name] = out.geometry.get(b.class_name, 0) + 1
            if crit.mandatory[i]:
                bucket = "safety" if crit.safety_critical[i] else "geometry"
                out.instances.append((round(t_s, 2), b.class_name, round(float(pos[i, 0]), 1),
                                      round(float(pos[i, 1]), 1), round(float(crit.ttc_s[i]), 2), bucket))
    out.threats = len(seen_threats)
    return out
