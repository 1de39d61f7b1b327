"""lidar_encoder: BEV features of each bundle's points. With the learned detector (default): the model's LiDAR
branch — dynamic pillars of the multi-sweep cloud (x, y, z, intensity, dt) scattered to BEV and the 2D LiDAR
backbone — published as float16 (C, nx, ny). With the classical one (configured, or weights missing): an occupancy
grid and the fast voxel proposer's boxes from the newest sweep.

ROI-aware voxelization (the bundle's plan, mmbev.coordination.lidar_keep_mask): on an ROI frame the points inside
the LiDAR ROIs are kept (the mandatory ones among them always), the others with probability rho_out, before
pillarisation; a keyframe or full-frame plan keeps every point. The draw is seeded by the frame number."""
from __future__ import annotations

import logging
import time

import numpy as np

from mmbev import servicekit
from mmbev.health import InputHealth
from mmbev.coordination import lidar_keep_mask
from mmbev.proposer import propose
from mmbev.transport import messages, topics

log = logging.getLogger("mmbev.lidar_encoder")
NEWEST_SWEEP_DT_S = -0.025  # points of the current sweep have dt = 0; older sweeps are 50 ms apart


def add_arguments(p) -> None:
    servicekit.add_service_arguments(p)


def occupancy(points_ego: np.ndarray, range_m: float, cell_m: float) -> np.ndarray:
    n = int(round(2 * range_m / cell_m))
    ij = np.floor((points_ego[:, :2] + range_m) / cell_m).astype(np.int64)
    ok = (ij >= 0).all(axis=1) & (ij < n).all(axis=1) & (points_ego[:, 2] > 0.25)
    grid = np.zeros((n, n), dtype=np.uint16)
    np.add.at(grid, (ij[ok, 0], ij[ok, 1]), 1)
    return np.minimum(grid, 255).astype(np.uint8)


def main(args) -> int:
    with servicekit.pipeline_stage("lidar_encoder", args, model=True) as st:
        cfg, counter, detector, node, live, status, rig = st
        if rig is None:
            return 0
        pc = cfg.pipeline
        to_ego = rig["LIDAR_TOP"].sensor_to_ego
        queue = {"queue": "fifo", "depth": 64} if pc.mode == "sync" else {}
        bundles = node.subscriber(topics.topic("bundle"), decoder=messages.decode_bundle, **queue)
        out = node.publisher(topics.topic("feature/lidar"))
        node.announce()  # alive once subscribed: ingest starts streaming when every stage is alive
        while node.ok():
            status.maybe_publish(counter.counts, [bundles])
            b = bundles.recv(timeout=0.5)
            if b is None:
                continue
            walls = servicekit.stage_walls(bundles, time.time_ns())
            live.poll()
            t0 = time.perf_counter()
            health = InputHealth("lidar_encoder")
            health.upstream(b.valid, b.meta, "the bundle")
            pts = b.arrays["points"]
            xyz = pts[:, :3] @ to_ego[:3, :3].T.astype(np.float32) + to_ego[:3, 3].astype(np.float32)
            try:
                keep, roi_fraction = lidar_keep_mask(xyz, b.meta.get("plan"),
                                                     np.random.default_rng(int(b.meta["frame"])))
            except (ValueError, TypeError) as err:  # a malformed plan: counted once-logged, the frame runs dense
                counter.count("bad_plan", f"frame {b.meta['frame']}: {err}")
                health.require(False, f"malformed plan ({err}): dense pass")
                keep, roi_fraction = np.ones(len(pts), dtype=bool), None
            if not keep.all():
                xyz, pts = xyz[keep], pts[keep]
            if detector is not None:
                arrays, strings = {"bev": detector.lidar_features(np.hstack([xyz, pts[:, 3:5]]))}, {}
            else:
                newest = xyz[pts[:, 4] > NEWEST_SWEEP_DT_S]
                arrays, strings = messages.boxes_to_arrays(propose(newest, cfg.detector.proposer, pc.bev_range_m))
                arrays["occupancy"] = occupancy(xyz, pc.bev_range_m, pc.bev_cell_m)
            meta = servicekit.frame_meta(b.meta, stage_s={"lidar_encoder": time.perf_counter() - t0},
                                         lidar_points=int(len(keep)), lidar_points_kept=int(len(pts)),
                                         roi_point_fraction=roi_fraction,
                                         detector="classical" if detector is None else detector.kind)
            meta.update(strings)
            walls[2] = time.time_ns()
            meta["walls"]["lidar_encoder"] = walls
            if not health.valid:
                counter.count("invalid_input", f"frame {b.meta.get('frame')}: {health.summary()}")
            out.put(messages.Message("lidar_features", b.stamp_ns, "ego", arrays, health.stamp(meta),
                                     valid=health.valid))
            counter.count("frames")
    return 0
