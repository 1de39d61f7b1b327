"""`mmbev sim`: describe a scenario's scene, benchmark the world's sensor generation, or write preview images."""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

HELP = "synthetic world: scene summary, --bench (sensor sets per second), --preview DIR (contact sheets)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="urban", help="scenario name (configs/scenarios) or a YAML path")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--duration", type=float, default=None, help="seconds of scenario (default: its own)")
    parser.add_argument("--bench", action="store_true", help="time full sensor sets (1 sweep + 6 images)")
    parser.add_argument("--threads", type=int, default=1, help="threads for the benchmark / rendering")
    parser.add_argument("--preview", metavar="DIR", default=None, help="write camera + BEV preview PNGs here")


def _set_threads(n: int) -> None:
    # numpy is already imported by the time a subcommand runs, so cap its pools through threadpoolctl; OpenCV's
    # own pool through cv2.setNumThreads. The six cameras and the sweep are spread over n Python threads (numpy
    # and OpenCV release the GIL in their inner loops).
    import cv2
    cv2.setNumThreads(n)
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(n)
    except ImportError:
        os.environ["OMP_NUM_THREADS"] = str(n)


def run(args) -> int:
    if args.threads < 1:
        raise SystemExit("--threads must be at least 1")
    _set_threads(args.threads)
    from mmbev.sim.world import World
    world = World(args.scenario, args.seed)
    duration = args.duration if args.duration is not None else world.duration_s
    if args.bench:
        return _bench(world, duration, args.threads)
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


def _bench(world, duration: float, threads: int) -> int:
    from concurrent.futures import ThreadPoolExecutor
    from mmbev.core.sensors import LIDAR
    sched = world.schedule(duration)
    sweeps = [t for t, ch in sched if ch == LIDAR]
    cams = world.rig.cameras
    for cam in cams:  # per-camera precomputation is a one-off cost, not per frame
        world.camera_model(cam)
    world.lidar_sweep(sweeps[0])
    lidar_s, cam_s = [], []
    pool = ThreadPoolExecutor(threads) if threads > 1 else None

    def timed(fn, *a):
        t0 = time.perf_counter()
        fn(*a)
        return time.perf_counter() - t0

    t_start = time.perf_counter()
    n_sets = max(1, min(len(sweeps), int(round(duration * 2))))  # two sets per scenario second keeps it short
    picks = [sweeps[int(i * len(sweeps) / n_sets)] for i in range(n_sets)]
    for t in picks:
        if pool is None:
            lidar_s.append(timed(world.lidar_sweep, t))
            cam_s.extend(timed(world.camera_frame, c, t) for c in cams)
        else:
            fl = pool.submit(timed, world.lidar_sweep, t)
            fc = [pool.submit(timed, world.camera_frame, c, t) for c in cams]
            lidar_s.append(fl.result())
            cam_s.extend(f.result() for f in fc)
    wall = time.perf_counter() - t_start
    sets_per_s = n_sets / wall
    # Split the wall time between LiDAR and cameras in proportion to their measured call times, then ask what a
    # real-time scenario second costs: lidar_hz sweeps + camera_hz x 6 images (20 + 72 with the defaults).
    share_lidar = sum(lidar_s) / (sum(lidar_s) + sum(cam_s))
    wall_per_sweep = wall / n_sets * share_lidar
    wall_per_image = wall / n_sets * (1 - share_lidar) / len(cams)
    lidar_hz, images_hz = world.sim.lidar_hz, world.sim.camera_hz * len(cams)
    rtf = 1.0 / (lidar_hz * wall_per_sweep + images_hz * wall_per_image)
    print(f"scene {world.scene}: {n_sets} sensor sets at {world.sim.image_width}x{world.sim.image_height}, "
          f"threads {threads}, wall {wall:.2f} s")
    print(f"  sensor sets/s (1 sweep + {len(cams)} images): {sets_per_s:.2f}")
    print(f"  lidar  ms/sweep: {1e3 * wall_per_sweep:.1f} wall share, {1e3 * sum(lidar_s) / len(lidar_s):.1f} per call")
    print(f"  camera ms/image: {1e3 * wall_per_image:.1f} wall share, {1e3 * sum(cam_s) / len(cam_s):.1f} per call")
    print(f"  real-time factor: {rtf:.3f} (real time = {lidar_hz:.0f} sweeps + {images_hz:.0f} images per second)")
    if pool:
        pool.shutdown()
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
