"""Synchronization core: a LiDAR sweep buffer, ego-motion compensation of past sweeps into the current frame, and
bundles of the current sweep with the nearest frame of each camera inside a slop window.

ApproximateTime-style matching, but it never blocks: a bundle is formed when its sweep arrives, from the camera
frames already buffered; a camera with nothing inside the slop window is reported missing instead of waited for.
Pure numpy; the sync service wires it to Zenoh.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Iterable, Optional

import numpy as np

from mmbev.core.geometry import beyond_range
from mmbev.core.sensors import CameraFrame, LidarSweep, SensorCalib


class SweepBuffer:
    """The last `capacity` LiDAR sweeps, oldest first. Out-of-order or duplicate stamps are refused."""

    def __init__(self, capacity: int = 10):
        if capacity < 1:
            raise ValueError("sweep buffer capacity must be >= 1")
        self._sweeps: deque[LidarSweep] = deque(maxlen=capacity)

    def push(self, sweep: LidarSweep) -> bool:
        if self._sweeps and sweep.stamp_ns <= self._sweeps[-1].stamp_ns:
            return False
        self._sweeps.append(sweep)
        return True

    def latest(self, n: int) -> list[LidarSweep]:
        """Up to n sweeps, newest last."""
        return list(self._sweeps)[-max(1, n):]

    def __len__(self) -> int:
        return len(self._sweeps)


# A real roof-mounted LiDAR sees its own vehicle: nuScenes' LIDAR_TOP sweeps hold ~8000 returns (23%) within 1 m
# of the sensor, mostly from the lower beams hitting the roof. They are no scene; like the devkit's
# remove_close(1.0) they are dropped before anything else sees the sweep (the simulator casts none that close).
SELF_RETURN_RADIUS_M = 1.0


def drop_self_returns(points: np.ndarray, radius_m: float = SELF_RETURN_RADIUS_M) -> np.ndarray:
    """The points (N, >= 3, sensor frame) farther than radius_m from the sensor."""
    pts = np.asarray(points)
    if not len(pts):
        return pts
    keep = np.einsum("ij,ij->i", pts[:, :3], pts[:, :3]) > radius_m * radius_m
    return pts if keep.all() else pts[keep]


def compensate_sweeps(sweeps: list[LidarSweep], lidar: SensorCalib, near_sweeps: Optional[int] = None,
                      far_range_m: float = 0.0) -> np.ndarray:
    """All points of `sweeps` (newest last) in the newest sweep's LiDAR frame: p' = R p + T from the ego poses;
    each sweep's self-returns (drop_self_returns) left out. near_sweeps with far_range_m > 0 (range-split sweeps):
    the sweeps older than the newest near_sweeps keep only their points beyond far_range_m, measured in their own
    LiDAR frame before the transform (so only those are moved; coordination.select_sweeps is the same cut on an
    already compensated cloud).

    Returns (M, 5) float32: x, y, z, intensity, dt where dt = sweep stamp - newest stamp in seconds (<= 0), the
    channel multi-sweep detectors use to tell old points from new.
    """
    if not sweeps:
        raise ValueError("need at least one sweep")
    target = sweeps[-1]
    lidar_from_ego = lidar.ego_to_sensor
    ego_to_lidar_now = lidar_from_ego @ target.ego_pose.global_to_ego
    out = []
    far_only = len(sweeps) - max(1, int(near_sweeps)) if near_sweeps is not None and far_range_m > 0 else 0
    for i, s in enumerate(sweeps):
        pts = drop_self_returns(np.asarray(s.points, dtype=np.float32))
        if i < far_only:
            pts = pts[beyond_range(pts, far_range_m)]
        if s is target:
            xyz = pts[:, :3]
        else:
            t = ego_to_lidar_now @ s.ego_pose.ego_to_global @ lidar.sensor_to_ego
            xyz = (pts[:, :3].astype(np.float64) @ t[:3, :3].T + t[:3, 3]).astype(np.float32)
        dt = np.full((len(pts), 1), (s.stamp_ns - target.stamp_ns) * 1e-9, dtype=np.float32)
        out.append(np.hstack([xyz, pts[:, 3:4], dt]))
    return np.vstack(out)


class CameraBuffer:
    """The last few frames of each camera, for nearest-stamp matching."""

    def __init__(self, depth: int = 4):
        self._frames: dict[str, deque[CameraFrame]] = {}
        self._depth = depth

    def push(self, frame: CameraFrame) -> bool:
        q = self._frames.setdefault(frame.channel, deque(maxlen=self._depth))
        if q and frame.stamp_ns <= q[-1].stamp_ns:
            return False
        q.append(frame)
        return True

    def nearest(self, channel: str, stamp_ns: int, slop_ns: int) -> Optional[CameraFrame]:
        best = None
        for f in self._frames.get(channel, ()):
            d = abs(f.stamp_ns - stamp_ns)
            if d <= slop_ns and (best is None or d < abs(best.stamp_ns - stamp_ns)):
                best = f
        return best


@dataclass
class Bundle:
    frame_id: int
    stamp_ns: int  # the LiDAR sweep's stamp: the frame's sensor time
    points: np.ndarray  # (M, 5) compensated multi-sweep points, LiDAR frame
    sweeps: int  # all points of the newest `sweeps` sweeps ...
    cameras: dict = field(default_factory=dict)  # channel -> CameraFrame
    missing_cameras: tuple = ()
    is_key_frame: bool = False
    sample_index: Optional[int] = None
    ego_pose: object = None
    far_sweeps: int = 0  # ... and the far points (beyond far_range_m) of the newest far_sweeps (>= sweeps)


def assemble_bundle(frame_id: int, sweeps: SweepBuffer, cameras: CameraBuffer, lidar: SensorCalib,
                    n_sweeps: int, wanted_cameras: Iterable[str], slop_s: float, far_sweeps: int = 0,
                    far_range_m: float = 0.0) -> Bundle:
    """Bundle the newest sweep (plus n_sweeps - 1 compensated past sweeps) with the nearest frame of each wanted
    camera within +-slop_s. Never waits: missing cameras are listed, not awaited. far_sweeps > n_sweeps with
    far_range_m > 0: the older sweeps up to far_sweeps add their points beyond far_range_m (range-split sweeps,
    compensate_sweeps)."""
    if len(sweeps) == 0:
        raise ValueError("no sweep buffered")
    far = far_range_m > 0 and far_sweeps > n_sweeps
    used = sweeps.latest(far_sweeps if far else n_sweeps)
    target = used[-1]
    slop_ns = int(slop_s * 1e9)
    matched, missing = {}, []
    for ch in wanted_cameras:
        f = cameras.nearest(ch, target.stamp_ns, slop_ns)
        if f is None:
            missing.append(ch)
        else:
            matched[ch] = f
    near = min(len(used), n_sweeps)
    points = compensate_sweeps(used, lidar, near if far else None, far_range_m if far else 0.0)
    return Bundle(frame_id=frame_id, stamp_ns=target.stamp_ns, points=points, sweeps=near, cameras=matched,
                  missing_cameras=tuple(missing), is_key_frame=target.is_key_frame, sample_index=target.sample_index,
                  ego_pose=target.ego_pose, far_sweeps=len(used))
