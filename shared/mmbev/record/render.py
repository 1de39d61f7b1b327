"""A BEV picture of one recorded instant, drawn from the recording's own Foxglove channels (matplotlib):

    python -m mmbev.record.render run.mcap --out scene.png [--at SECONDS] [--range METRES]

The instant: the LiDAR PointCloud logged nearest --at seconds after the recording's first PointCloud (a live
recording starts before the source streams; default: the middle of the clouds). Its points go into the ego frame
through the /tf sensor frame (ego -> LIDAR_TOP); with them, each SceneUpdate topic's newest update for a sensor
instant at or before the cloud's: the detections' boxes filled in their criticality bucket's colour, the newer
mandatory set in its own buckets' colours and outlined, ground truth dotted grey, the plan's LiDAR ROI windows and
the braking cone. Ego frame of the cloud, x forward (up in the picture), y left: an update of another sensor instant
is moved into it through the recorded world -> ego poses (the title says how much older or newer each is).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from mmbev.record.foxglove import BUCKET_COLORS, CONE_COLOR, CORRIDOR_COLOR, ROI_COLORS, sensor_points_in_ego
from mmbev.record.mcap_writer import decode_foxglove
from mmbev.transport.mcap_raw import read_messages

SCENE_TOPICS = ("/detections", "/detections/mandatory", "/truth", "/plan")


def _meta(entity) -> dict:
    return {kv.key: kv.value for kv in entity.metadata}


def _yaw(q) -> float:
    return 2.0 * math.atan2(q.z, q.w)


def _transform(tf) -> np.ndarray:
    q, t = tf.rotation, tf.translation
    w, x, y, z = q.w, q.x, q.y, q.z
    m = np.eye(4)
    m[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    m[:3, 3] = [t.x, t.y, t.z]
    return m


def cube_outline(cube) -> np.ndarray:
    """(5, 2) closed BEV outline of a CubePrimitive (size.x along its heading)."""
    p, yaw = cube.pose.position, _yaw(cube.pose.orientation)
    hl, hw = cube.size.x / 2, cube.size.y / 2
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw], [hl, hw]])
    return corners @ np.array([[c, s], [-s, c]]) + np.array([p.x, p.y])


def pick_instant(path, at_s: Optional[float] = None) -> dict:
    """Which messages show the instant: {"cloud": (schema, channel, message), topic: (...) per SceneUpdate topic,
    "lidar_tf": the ego -> sensor FrameTransform of the cloud's frame, "t_s": the cloud's time after the first}."""
    clouds = [(m.log_time, m.publish_time) for _, ch, m in read_messages(path) if ch.topic.startswith("/lidar/")]
    if not clouds:
        raise ValueError(f"{path} holds no PointCloud (no /lidar/* channel)")
    logs = np.array([c[0] for c in clouds], dtype=np.int64)
    first = int(logs.min())
    target = (first + int(at_s * 1e9)) if at_s is not None else int((logs.min() + logs.max()) // 2)
    log_time, stamp = clouds[int(np.argmin(np.abs(logs - target)))]
    picked: dict = {"t_s": (log_time - first) * 1e-9, "stamp_ns": int(stamp)}
    tfs, ego_track = {}, []
    for schema, ch, m in read_messages(path):
        if ch.topic.startswith("/lidar/") and m.log_time == log_time and "cloud" not in picked:
            picked["cloud"] = decode_foxglove(schema, m.data)
        elif ch.topic == "/tf":
            tf = decode_foxglove(schema, m.data)
            if tf.parent_frame_id == "ego":
                tfs[tf.child_frame_id] = tf
            elif tf.parent_frame_id == "world" and tf.child_frame_id == "ego":
                ego_track.append((_stamp(tf.timestamp), _transform(tf)))
        elif ch.topic in SCENE_TOPICS and m.publish_time <= stamp:
            best = picked.get(ch.topic)
            if best is None or m.publish_time >= best[0]:
                picked[ch.topic] = (m.publish_time, schema, m.data)
    for topic in SCENE_TOPICS:
        if topic in picked:
            _, schema, data = picked[topic]
            picked[topic] = decode_foxglove(schema, data)
    frame = picked["cloud"].frame_id
    picked["lidar_tf"] = tfs.get(frame)
    ego_track.sort(key=lambda st: st[0])
    picked["ego_track"] = ego_track
    return picked


def _stamp(ts) -> int:
    return int(ts.seconds) * 1_000_000_000 + int(ts.nanos)


def ego_pose_at(track: list, stamp_ns: int) -> Optional[np.ndarray]:
    """The recorded world -> ego pose nearest `stamp_ns` (None without any)."""
    if not track:
        return None
    stamps = np.array([st for st, _ in track], dtype=np.int64)
    return track[int(np.argmin(np.abs(stamps - int(stamp_ns))))][1]


def mover(track: list, to_stamp_ns: int):
    """outline(xy, from_stamp_ns) -> the same ground outline moved from the ego frame at from_stamp_ns into the ego
    frame at to_stamp_ns (the cloud's), through the recorded ego poses: boxes of an older frame are drawn where
    they were, not where the ego was then."""
    target = ego_pose_at(track, to_stamp_ns)

    def move(xy: np.ndarray, from_stamp_ns: int) -> np.ndarray:
        source = ego_pose_at(track, from_stamp_ns)
        if target is None or source is None:
            return xy
        rel = np.linalg.inv(target) @ source
        return xy @ rel[:2, :2].T + rel[:2, 3]
    return move


def cloud_points_ego(cloud, sensor_tf) -> np.ndarray:
    """(N, 4) x, y, z, intensity of a PointCloud of this module's layout, in the ego frame."""
    fields = {f.name: f.offset for f in cloud.fields}
    raw = np.frombuffer(cloud.data, dtype=np.uint8).reshape(-1, cloud.point_stride)
    cols = [raw[:, fields[n]:fields[n] + 4].copy().view("<f4").reshape(-1) for n in ("x", "y", "z", "intensity")]
    pts = np.column_stack(cols).astype(float)
    if sensor_tf is not None and cloud.frame_id != "ego":
        pts[:, :3] = sensor_points_in_ego(pts[:, :3], _transform(sensor_tf))
    return pts


def render(path, out, at_s: Optional[float] = None, range_m: float = 50.0) -> dict:
    """Draw the instant into `out` (PNG); returns what was drawn (boxes per bucket, ROIs, points, the instant)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Polygon

    picked = pick_instant(path, at_s)
    pts = cloud_points_ego(picked["cloud"], picked["lidar_tf"])
    fig, ax = plt.subplots(figsize=(9, 9), dpi=100)
    ax.set_facecolor("#101418")
    near = (np.abs(pts[:, 0]) <= range_m) & (np.abs(pts[:, 1]) <= range_m)
    ax.scatter(-pts[near, 1], pts[near, 0], s=0.3, c=np.clip(pts[near, 2], -2, 3), cmap="viridis", linewidths=0)

    move = mover(picked["ego_track"], picked["stamp_ns"])

    def xy(outline, entity):  # its ego frame -> the cloud's; ego (x forward, y left) -> picture (right, up)
        outline = move(outline, _stamp(entity.timestamp))
        return np.column_stack([-outline[:, 1], outline[:, 0]])

    drawn = {"points": int(near.sum()), "t_s": round(picked["t_s"], 3), "stamp_ns": picked["stamp_ns"],
             "buckets": {}, "mandatory_buckets": {}, "mandatory_set": 0, "truth": 0, "rois": 0, "mandatory_rois": 0,
             "cone": False, "corridor": False,
             # how much older than the cloud each drawn update's sensor instant is (its boxes moved by the ego's
             # motion meanwhile, not their own)
             "age_ms": {t: round((picked["stamp_ns"] - _stamp(picked[t].entities[0].timestamp)) * 1e-6, 1)
                        for t in SCENE_TOPICS if picked.get(t) is not None and picked[t].entities}}
    plan = picked.get("/plan")
    if plan is not None:
        for e in plan.entities:
            line = np.array([[p.x, p.y] for p in e.lines[0].points]) if e.lines else np.zeros((0, 2))
            kind = _meta(e).get("kind")
            if kind == "braking_cone":
                ax.plot(*xy(line, e).T, color=CONE_COLOR[:3], lw=2.0)
                drawn["cone"] = True
            elif kind == "threat_corridor":
                ax.plot(*xy(line, e).T, color=CORRIDOR_COLOR[:3], lw=1.4, ls="-.")
                drawn["corridor"] = True
            elif kind == "lidar_roi":
                mand = _meta(e).get("mandatory") == "true"
                ax.plot(*xy(line, e).T, color=ROI_COLORS[mand][:3], lw=1.0, ls="--")
                drawn["rois"] += 1
                drawn["mandatory_rois"] += mand
    truth = picked.get("/truth")
    for e in truth.entities if truth is not None else ():
        ax.plot(*xy(cube_outline(e.cubes[0]), e).T, color="#9a9a9a", lw=1.0, ls=":")
        drawn["truth"] += 1
    det = picked.get("/detections")
    for e in det.entities if det is not None else ():
        bucket = _meta(e).get("bucket", "optional")
        ax.add_patch(Polygon(xy(cube_outline(e.cubes[0]), e), closed=True, fc=BUCKET_COLORS[bucket][:3], alpha=0.7,
                             ec="white", lw=0.6))
        drawn["buckets"][bucket] = drawn["buckets"].get(bucket, 0) + 1
    mand = picked.get("/detections/mandatory")
    for e in mand.entities if mand is not None else ():  # the newer mandatory set: its buckets, outlined
        bucket = _meta(e).get("bucket", "mandatory")
        ax.add_patch(Polygon(xy(cube_outline(e.cubes[0]), e), closed=True, fc=BUCKET_COLORS[bucket][:3], alpha=0.9,
                             ec="#ff3df2", lw=1.6))
        drawn["mandatory_set"] += 1
        drawn["mandatory_buckets"][bucket] = drawn["mandatory_buckets"].get(bucket, 0) + 1
    ax.plot([0], [0], marker="^", color="white", ms=9)
    ax.set_xlim(-range_m, range_m)
    ax.set_ylim(-range_m, range_m)
    ax.set_aspect("equal")
    ax.set_xlabel("-y (m, right)")
    ax.set_ylabel("x (m, forward)")
    handles = [Patch(color=BUCKET_COLORS[b][:3], label=f"{b.replace('_', ' ')} ({drawn['buckets'].get(b, 0)} + "
                                                       f"{drawn['mandatory_buckets'].get(b, 0)} in the mandatory set)")
               for b in BUCKET_COLORS]
    handles += [Line2D([], [], color="#ff3df2", label=f"mandatory set ({drawn['mandatory_set']})"),
                Line2D([], [], color="#9a9a9a", ls=":", label=f"ground truth ({drawn['truth']})"),
                Line2D([], [], color=ROI_COLORS[True][:3], ls="--", label=f"ROIs ({drawn['rois']}, "
                                                                       f"{drawn['mandatory_rois']} mandatory)"),
                Line2D([], [], color=CONE_COLOR[:3], label="braking cone"),
                Line2D([], [], color=CORRIDOR_COLOR[:3], ls="-.", label="threat corridor (the lane decodes it)")]
    ax.legend(handles=handles, loc="lower left", fontsize=8, framealpha=0.8)
    ages = ", ".join(f"{t.strip('/')} {-a:+.0f} ms" for t, a in drawn["age_ms"].items())
    ax.set_title(f"{Path(path).name} at {picked['t_s']:.2f} s ({drawn['points']} points)\n{ages}", fontsize=10)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return drawn


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mmbev.record.render", description=__doc__.splitlines()[0])
    p.add_argument("recording", help="an MCAP file from mmbev record / up --record / mcap")
    p.add_argument("--out", required=True, help="the PNG to write")
    p.add_argument("--at", type=float, default=None,
                   help="seconds after the recording's first point cloud (default: the middle of its clouds)")
    p.add_argument("--range", type=float, default=50.0, help="half-width of the picture (m)")
    args = p.parse_args(argv)
    try:
        drawn = render(args.recording, args.out, args.at, args.range)
    except (ValueError, OSError) as err:
        print(f"render: {err}", file=sys.stderr)
        return 2
    print(json.dumps(drawn))
    return 0


if __name__ == "__main__":
    sys.exit(main())
