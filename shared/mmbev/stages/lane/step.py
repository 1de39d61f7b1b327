"""The mandatory lane's turn on one sweep (services/mandatory_lane runs it): the freshest-wins rate gate, the
decode of the braking cone and the objects mandatory now (stages.lane.mandatory.MandatoryLane), and the
detections/mandatory record with its latency split and health."""
from __future__ import annotations

import time
from typing import Optional

import numpy as np

from mmbev.core.health import InputHealth
from mmbev.stages.lane.mandatory import MandatoryLane, sweep_points_ego
from mmbev.transport.messages import Detections


class LaneStage:
    def __init__(self, detector, rig, counter):
        self.lane = MandatoryLane(detector)
        self.to_ego = rig["LIDAR_TOP"].sensor_to_ego
        self.counter = counter
        self.last_stamp: Optional[int] = None
        self.seq = 0

    def observe_full(self, full) -> None:
        """A full frame's detections: the objects the lane follows between full frames."""
        self.lane.observe(full.boxes, full.stamp_ns)

    def step(self, sweep, header_meta: dict, valid: bool, received_ns: int, arrival_ns: Optional[int], ego,
             cfg) -> Optional[Detections]:
        """The mandatory set of `sweep` (None when the rate gate or a bad input skips it; counted)."""
        c = self.counter
        if self.last_stamp is not None and sweep.stamp_ns <= self.last_stamp:
            c.count("out_of_order_sweep", f"sweep stamp {sweep.stamp_ns} not after {self.last_stamp}")
            return None
        if self.last_stamp is not None and (sweep.stamp_ns - self.last_stamp) * 1e-9 < 0.9 / cfg.lane.rate_hz:
            c.count("rate_skipped")
            return None
        exposure_ns = int(header_meta.get("exposure_wall_ns", sweep.stamp_ns))
        ingest_ns = header_meta.get("ingest_wall_ns")
        ingest_ns = int(ingest_ns) if isinstance(ingest_ns, int) and ingest_ns >= exposure_ns else exposure_ns
        v_ego = np.asarray(ego.velocity, float) if ego is not None else np.zeros(3)
        speed = float(ego.speed) if ego is not None else 0.0
        pose = sweep.ego_pose
        try:
            result = self.lane.step(sweep_points_ego(sweep.points, self.to_ego), sweep.stamp_ns, pose.translation,
                                    pose.rotation, v_ego, speed, cfg)
        except ValueError as err:  # a malformed cache or pose: counted, logged once, the lane goes on
            c.count("bad_input", f"sweep {sweep.stamp_ns}: {err}")
            return None
        self.last_stamp = sweep.stamp_ns
        now = time.time_ns()
        arrival = arrival_ns or received_ns
        stage = {"lane_ingest": (ingest_ns - exposure_ns) * 1e-9, "lane_transport": (arrival - ingest_ns) * 1e-9,
                 "lane_queue": (received_ns - arrival) * 1e-9, **result.stage_s}
        meta = {"frame": self.seq, "lane": "mandatory", "exposure_wall_ns": exposure_ns, "output_wall_ns": now,
                "mandatory_latency_s": (now - exposure_ns) * 1e-9, "stage_s": stage,
                "t": [float(v) for v in pose.translation], "q": [float(v) for v in pose.rotation],
                "windows": len(result.windows), "decode_fraction": result.fraction,
                "mandatory_objects_followed": result.mandatory_objects,
                "region": [[round(float(v), 2) for v in r] for r in result.rois],
                "corridor": [[round(float(v), 2) for v in r] for r in result.corridor],
                "first_seen_ns": result.first_seen_ns,
                "full_frame_stamp_ns": self.lane.cache.stamp_ns, "sample_token": header_meta.get("sample_token", "")}
        health = InputHealth("mandatory_lane")
        health.upstream(valid, header_meta, "the LiDAR sweep")
        health.require(ego is not None, "no ego state yet: the braking cone of a standing ego")
        if not health.valid:
            c.count("invalid_input", f"sweep {sweep.stamp_ns}: {health.summary()}")
        self.seq += 1
        return Detections(sweep.stamp_ns, result.boxes, "global", health.stamp(meta), valid=health.valid)
