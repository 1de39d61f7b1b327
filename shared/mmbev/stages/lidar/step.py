"""The LiDAR encoder's work on one bundle (services/lidar_encoder runs it per frame).

With the learned detector (default): the model's LiDAR branch — dynamic pillars of the multi-sweep cloud
(x, y, z, intensity, dt) scattered to BEV and the 2D LiDAR backbone — published as float16 (C, nx, ny). With the
classical one (configured, or weights missing): an occupancy grid and the fast voxel proposer's boxes from the
newest sweep.

ROI-aware voxelization (the bundle's plan, mmbev.coordinator.coordination.lidar_keep_mask): on an ROI frame the
points inside the LiDAR ROIs are kept (the mandatory ones among them always), the others with probability rho_out,
before pillarisation; a keyframe or full-frame plan keeps every point. The draw is seeded by the frame number.
An ROI frame that the fusion head decodes on windows (pipeline.sparse_decode) runs the branch on those windows'
spans only (coordinator.coordination.plan_spans, Detector.lidar_features_spans): the points in them are pillarised, the
LiDAR block runs per span and the map is zero elsewhere, so the encoder's cost follows the decoded area
(lidar_cell_fraction in the frame record).
"""
from __future__ import annotations

import time

import numpy as np

from typing import Optional

from mmbev.coordinator.coordination import lidar_keep_mask, mandatory_first_decode, plan_spans, span_point_mask
from mmbev.core.health import InputHealth
from mmbev.transport.records import frame_meta
from mmbev.stages.lidar.proposer import propose
from mmbev.transport import messages

NEWEST_SWEEP_DT_S = -0.025  # points of the current sweep have dt = 0; older sweeps are 50 ms apart


def occupancy(points_ego: np.ndarray, range_m: float, cell_m: float) -> np.ndarray:
    n = int(round(2 * range_m / cell_m))
    ij = np.floor((points_ego[:, :2] + range_m) / cell_m).astype(np.int64)
    ok = (ij >= 0).all(axis=1) & (ij < n).all(axis=1) & (points_ego[:, 2] > 0.25)
    grid = np.zeros((n, n), dtype=np.uint16)
    np.add.at(grid, (ij[ok, 0], ij[ok, 1]), 1)
    return np.minimum(grid, 255).astype(np.uint8)


class LidarEncoder:
    """bundle (a decoded sync bundle) -> the feature/lidar message, with its health."""

    def __init__(self, rig, detector, counter):
        self.to_ego = rig["LIDAR_TOP"].sensor_to_ego.astype(np.float32)
        self.detector = detector
        self.counter = counter

    def encode(self, b: messages.Message, cfg, walls: list) -> messages.Message:
        pc = cfg.pipeline
        t0 = time.perf_counter()
        health = InputHealth("lidar_encoder")
        health.upstream(b.valid, b.meta, "the bundle")
        pts = b.arrays["points"]
        xyz = pts[:, :3] @ self.to_ego[:3, :3].T + self.to_ego[:3, 3]
        spans = self.spans(b.meta.get("plan"), cfg, b.meta.get("frame"), health)
        if spans is not None:  # an ROI frame decoded on windows: the branch runs on their spans only
            keep = span_point_mask(xyz, spans, self.detector.cfg.grid)
            bev = self.detector.lidar_features_spans(np.hstack([xyz, pts[:, 3:5]]), spans, keep).astype(np.float16)
            cells = sum((x1 - x0) * (y1 - y0) for x0, x1, y0, y1 in spans)
            meta = frame_meta(b.meta, stage_s={"lidar_encoder": time.perf_counter() - t0},
                              lidar_points=int(len(keep)), lidar_points_kept=int(keep.sum()),
                              roi_point_fraction=float(keep.mean()) if len(keep) else 0.0,
                              lidar_cell_fraction=min(1.0, cells / float(self.detector.cfg.grid.size ** 2)),
                              detector=self.detector.kind)
            return self._message(b, {"bev": bev}, meta, health, walls)
        try:
            keep, roi_fraction = lidar_keep_mask(xyz, b.meta.get("plan"), np.random.default_rng(int(b.meta["frame"])))
        except (ValueError, TypeError) as err:  # a malformed plan: counted once-logged, the frame runs dense
            self.counter.count("bad_plan", f"frame {b.meta['frame']}: {err}")
            health.require(False, f"malformed plan ({err}): dense pass")
            keep, roi_fraction = np.ones(len(pts), dtype=bool), None
        if not keep.all():
            xyz, pts = xyz[keep], pts[keep]
        if self.detector is not None:
            arrays, strings = {"bev": self.detector.lidar_features(np.hstack([xyz, pts[:, 3:5]]))}, {}
        else:
            newest = xyz[pts[:, 4] > NEWEST_SWEEP_DT_S]
            arrays, strings = messages.boxes_to_arrays(propose(newest, cfg.detector.proposer, pc.bev_range_m))
            arrays["occupancy"] = occupancy(xyz, pc.bev_range_m, pc.bev_cell_m)
        meta = frame_meta(b.meta, stage_s={"lidar_encoder": time.perf_counter() - t0}, lidar_points=int(len(keep)),
                          lidar_points_kept=int(len(pts)), roi_point_fraction=roi_fraction,
                          detector="classical" if self.detector is None else self.detector.kind, **strings)
        return self._message(b, arrays, meta, health, walls)

    def spans(self, plan, cfg, frame, health) -> Optional[list]:
        """The BEV cell spans the fusion head's sparse decode will read on this frame (coordinator.coordination.plan_spans),
        or None: a dense pass (keyframe, full frame, classical detector, sparse decode off)."""
        pc = cfg.pipeline
        if self.detector is None or not (pc.roi and pc.sparse_decode) or not plan:
            return None
        try:
            return plan_spans(plan, self.detector.cfg.grid, pc.decode_context_cells, mandatory_first_decode(cfg))
        except (ValueError, TypeError) as err:  # a malformed plan: counted once-logged, the frame runs dense
            self.counter.count("bad_plan", f"frame {frame}: {err}")
            health.require(False, f"malformed plan ({err}): dense pass")
            return None

    def _message(self, b, arrays: dict, meta: dict, health, walls: list) -> messages.Message:
        walls[2] = time.time_ns()
        meta["walls"]["lidar_encoder"] = walls
        if not health.valid:
            self.counter.count("invalid_input", f"frame {b.meta.get('frame')}: {health.summary()}")
        return messages.Message("lidar_features", b.stamp_ns, "ego", arrays, health.stamp(meta), valid=health.valid)
