"""`mmbev sim`: describe a scenario's scene, benchmark the world's sensor generation, or write preview images."""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

HELP = "synthetic world: scene summary, --bench (sensor sets per second), --preview DIR (contact sheets)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from mmbev.config.schema import schema_default
    parser.add_argument("--scenario", default="urban", help="scenario name (configs/scenarios) or a YAML path")
    parser.add_argument("--seed", type=int, default=schema_default("sim.seed"))
    parser.add_argument("--duration", type=float, default=None, help="seconds of scenario (default: its own)")
    parser.add_argument("--bench", action="store_true",
                        help="render the scenario as the live source does (JPEG images, keyframe truth) as fast as it "
                             "can and report its real-time factor")
    parser.add_argument("--size", choices=("live", "export"), default="live",
                        help="--bench: the live source's image size (sim.live_image_*) or the export's (1600x900)")
    parser.add_argument("--workers", type=int, default=1,
                        help="--bench: render processes (1 = in this process, on one core; N > 1 = N workers)")
    parser.add_argument("--preview", metavar="DIR", default=None, help="write camera + BEV preview PNGs here")


def _set_threads(n: int) -> None:
    # numpy is already imported by the time a subcommand runs, so cap its pools through threadpoolctl; OpenCV's
    # own pool through cv2.setNumThreads. Parallel rendering is processes (the live source's render workers).
    import cv2
    cv2.setNumThreads(n)
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(n)
    except ImportError:
        os.environ["OMP_NUM_THREADS"] = str(n)


def run(args) -> int:
    if args.workers < 1:
        raise SystemExit("--workers must be at least 1")
    _set_threads(1)
    from mmbev.sim.world import World
    world = World(args.scenario, args.seed)
    duration = args.duration if args.duration is not None else world.duration_s
    if args.bench:
        return _bench(args.scenario, args.seed, duration, args.size, args.workers)
    if args.preview:
        return _preview(world, duration, Path(args.preview))
    return _summary(world, duration)


def _summary(world, duration: float) -> int:
    from collections import Counter
    boxes = world.boxes_at(world.start_ns)
    ego = world.ego_state(world.start_ns)
    counts = Counter(b.class_name for b in boxes)
    sched = world.schedule(duration)
    rates = Counter(ch for _, ch in sched)
    print(f"scene {world.scene}: {len(boxes)} objects, ego {ego.speed:.1f} m/s, duration {duration:.1f} s")
    print("  objects: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    print("  events:  " + ", ".join(f"{k} {v / duration:.1f} Hz" for k, v in sorted(rates.items())))
    return 0


def _bench(scenario: str, seed: int, duration: float, size: str, workers: int) -> int:
    """Render `duration` s of the scenario through the live source's own path (mmbev.stages.ingest.live_world:
    worker processes, JPEG encoding, keyframe truth, stamp order) with nothing waiting on the clock."""
    from mmbev.config.schema import load_config
    from mmbev.core.sensors import CameraFrame, LidarSweep
    from mmbev.stages.ingest.live_world import LiveWorld
    sim = load_config().sim
    sim = sim.live() if size == "live" else sim
    lw = LiveWorld(scenario, seed, duration, sim, workers=0 if workers == 1 else workers, ahead_s=duration + 1)
    lw.start()
    # warm-up outside the timing: the workers' start and the first frames (the kernels load, the cameras build)
    gen = lw.stream(write_cache=False)
    sweeps = images = 0
    first = last = None
    started = None
    for msg, _ in gen:
        if started is None and isinstance(msg, LidarSweep):
            started, first = time.perf_counter(), msg.stamp_ns
            continue
        if started is None:
            continue
        sweeps += isinstance(msg, LidarSweep)
        images += isinstance(msg, CameraFrame)
        last = msg.stamp_ns
    wall = time.perf_counter() - started
    lw.close()
    span = (last - first) / 1e9
    rtf = span / wall
    print(f"sim {scenario} seed {seed}: {span:.2f} s of sensor data at {sim.image_width}x{sim.image_height} "
          f"({sweeps} sweeps, {images} images) in {wall:.2f} s on {workers} "
          f"{'core' if workers == 1 else 'worker processes'}")
    print(f"  sensor sets/s (1 sweep + 6 images): {sweeps / wall:.2f}")
    print(f"  real-time factor: {rtf:.2f} (1.0 = {sim.lidar_hz:.0f} sweeps + {sim.camera_hz * 6:.0f} images a second)")
    return 0


def _preview(world, duration: float, out: Path) -> int:
    import cv2
    import numpy as np
    from mmbev.core.geometry import box_corners, project_to_image, transform_points
    from mmbev.core.sensors import LIDAR
    out.mkdir(parents=True, exist_ok=True)
    sweeps = [t for t, ch in world.schedule(duration) if ch == LIDAR]
    picks = [sweeps[0], sweeps[len(sweeps) // 2], sweeps[-1]]
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    for t in picks:
        sweep, gt = world.lidar_sweep(t)
        tiles = []
        for cam in world.rig.cameras:
            frame = world.camera_frame(cam, t)
            img = frame.image.copy()
            k = world.camera_intrinsic(cam)
            g2c = world.rig[cam].ego_to_sensor @ frame.ego_pose.global_to_ego
            for b in gt.boxes:
                c = transform_points(g2c, box_corners(b.center, b.size_wlh, b.yaw))
                if (c[:, 2] < 0.5).any() or np.linalg.norm(c.mean(0)) > 80:
                    continue
                uv, _ = project_to_image(c, k)
                color = (0, 255, 0) if b.visibility > 0.3 else (0, 160, 255)
                for a, bb in edges:
                    cv2.line(img, tuple(np.round(uv[a]).astype(int)), tuple(np.round(uv[bb]).astype(int)), color, 2)
            cv2.putText(img, cam, (20, 50), cv2.FONT_HERSHEY_SIMPLEX, 1.5, (255, 255, 255), 3)
            tiles.append(cv2.resize(img, (800, 450)))
        sheet = np.vstack([np.hstack(tiles[0:3]), np.hstack(tiles[3:6])]) if len(tiles) == 6 else np.hstack(tiles)
        rel = (t - world.start_ns) / 1e9
        cv2.imwrite(str(out / f"{world.scene}_cams_{rel:05.2f}s.png"), sheet)
        cv2.imwrite(str(out / f"{world.scene}_bev_{rel:05.2f}s.png"), _bev(world, sweep, gt))
    print(f"wrote previews of {world.scene} at {len(picks)} timestamps to {out}")
    return 0


def _bev(world, sweep, gt, half_range: float = 60.0, px_per_m: float = 8.0):
    """BEV image in the ego frame (x up, y left) of the sweep's points and the GT boxes."""
    import cv2
    import numpy as np
    from mmbev.core.geometry import box_corners, transform_points
    from mmbev.core.sensors import LIDAR
    size = int(2 * half_range * px_per_m)
    img = np.zeros((size, size, 3), np.uint8)
    p = transform_points(world.rig[LIDAR].sensor_to_ego, sweep.points[:, :3])

    def to_px(xy):
        return np.stack([size / 2 - xy[:, 1] * px_per_m, size / 2 - xy[:, 0] * px_per_m], 1)

    uv = to_px(p).astype(int)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < size) & (uv[:, 1] >= 0) & (uv[:, 1] < size)
    hgt = np.clip((p[:, 2] + 0.5) / 3.0, 0, 1)
    col = (np.stack([255 * (1 - hgt), 160 + 95 * hgt, 255 * hgt], 1)).astype(np.uint8)
    img[uv[ok, 1], uv[ok, 0]] = col[ok]
    g2e = sweep.ego_pose.global_to_ego
    for b in gt.boxes:
        c = transform_points(g2e, box_corners(b.center, b.size_wlh, b.yaw))[[0, 1, 5, 4], :2]
        q = np.round(to_px(c)).astype(np.int32)
        cv2.polylines(img, [q], True, (0, 255, 0) if b.num_lidar_pts > 0 else (0, 0, 255), 1)
        front = np.round(to_px(c[:2].mean(0, keepdims=True))).astype(int)[0]
        cv2.circle(img, tuple(front), 2, (255, 255, 255), -1)
    cv2.putText(img, f"{world.scene} {len(sweep.points)} pts", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8,
                (255, 255, 255), 2)
    return img
