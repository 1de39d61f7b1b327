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


def compensate_sweeps(sweeps: list[LidarSweep], lidar: SensorCalib) -> np.ndarray:
    """All points of `sweeps` (newest last) in the newest sweep's LiDAR frame: p' = R p + T from the ego poses;
    each sweep's self-returns (drop_self_returns) left out.

    Returns (M, 5) float32: x, y, z, intensity, dt where dt = sweep stamp - newest stamp in seconds (<= 0), the
    channel multi-sweep detectors use to tell old points from new.
    """
    if not sweeps:
        raise ValueError("need at least one sweep")
    target = sweeps[-1]
    lidar_from_ego = lidar.ego_to_sensor
    ego_to_lidar_now = lidar_from_ego @ target.ego_pose.global_to_ego
    out = []
    for s in sweeps:
        pts = drop_self_returns(np.asarray(s.points, dtype=np.float32))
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
    sweeps: int
    cameras: dict = field(default_factory=dict)  # channel -> CameraFrame
    missing_cameras: tuple = ()
    is_key_frame: bool = False
    sample_index: Optional[int] = None
    ego_pose: object = None


def assemble_bundle(frame_id: int, sweeps: SweepBuffer, cameras: CameraBuffer, lidar: SensorCalib,
                    n_sweeps: int, wanted_cameras: Iterable[str], slop_s: float) -> Bundle:
    """Bundle the newest sweep (plus n_sweeps - 1 compensated past sweeps) with the nearest frame of each wanted
    camera within +-slop_s. Never waits: missing cameras are listed, not awaited."""
    if len(sweeps) == 0:
        raise ValueError("no sweep buffered")
    used = sweeps.latest(n_sweeps)
    target = used[-1]
    slop_ns = int(slop_s * 1e9)
    matched, missing = {}, []
    for ch in wanted_cameras:
        f = cameras.nearest(ch, target.stamp_ns, slop_ns)
        if f is None:
            missing.append(ch)
        else:
            matched[ch] = f
    return Bundle(frame_id=frame_id, stamp_ns=target.stamp_ns, points=compensate_sweeps(used, lidar),
                  sweeps=len(used), cameras=matched, missing_cameras=tuple(missing),
                  is_key_frame=target.is_key_frame, sample_index=target.sample_index, ego_pose=target.ego_pose)
