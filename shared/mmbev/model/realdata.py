"""Run the sim-trained detector on a real nuScenes keyframe (images + LiDAR through the real calibration path).

    python -m mmbev.model.realdata ../shared/data/nuscenes-mini-1

A real keyframe becomes a model sample (the data.build_sample layout) like this:
- LiDAR: the LIDAR_TOP keyframe sweep (x, y, z, intensity, ring; sensor frame), its self-returns (within 1 m of
  the sensor: the ego's roof) dropped as the sync stage does, -> ego frame with the real lidar calibration; the ring column is replaced by dt = 0 (one sweep: a dataset without sweeps/ has no history).
  Real intensity is 0..255 like the sim's, though the distributions differ (reported by `describe`).
- Cameras: each 1600x900 JPEG is area-resized to the network size (RGB); its image transform maps the real
  pixels to the network's (pixel-centre convention of the intrinsic, as data.build_sample does for the sim's
  2x render), with the real intrinsic. Each camera's cam_to_ego is taken at the LIDAR_TOP stamp:
  ego(lidar) <- global <- ego(camera) <- camera, since the cameras fire up to ~50 ms away from the LiDAR.
- Ground truth: the sample's annotations moved into the LIDAR_TOP ego frame, boxes with >= 1 LiDAR point.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from mmbev.core.classes import CLASSES
from mmbev.core.geometry import transform_points
from mmbev.core.sensors import LIDAR
from mmbev.model.bevfusion import ModelConfig
from mmbev.model.data import boxes_to_ego
from mmbev.stages.sync.bundle import drop_self_returns


def area_resize_transform(src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> np.ndarray:
    """The 3x3 pixel map of an area resize (pixel centres at integer coordinates in both images)."""
    sx, sy = dst_wh[0] / src_wh[0], dst_wh[1] / src_wh[1]
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def sample_from_nuscenes(reader, sample_token: str, cfg: ModelConfig) -> tuple[dict, object]:
    """(model sample, the LIDAR_TOP ego pose) of one keyframe of a NuScenesReader dataset."""
    lidar_sweep, cams, truth = None, {}, None
    for msg in reader.stream(cameras=True):
        name = type(msg).__name__
        if getattr(msg, "sample_index", None) is None and name != "GroundTruth":
            continue
        if name == "LidarSweep" and msg.channel == LIDAR and msg.is_key_frame:
            if reader._sample_index.get(sample_token) == msg.sample_index:
                lidar_sweep = msg
        elif name == "CameraFrame" and msg.is_key_frame:
            if reader._sample_index.get(sample_token) == msg.sample_index:
                cams[msg.channel] = msg
    if lidar_sweep is None:
        raise ValueError(f"sample {sample_token} has no LIDAR_TOP keyframe in {reader.dataroot}")
    rig = reader.rig
    truth = reader.ground_truth(sample_token)
    lidar_pose = lidar_sweep.ego_pose
    pts = drop_self_returns(np.asarray(lidar_sweep.points, dtype=np.float32)[:, :5]).copy()
    pts[:, :3] = transform_points(rig[LIDAR].sensor_to_ego, pts[:, :3]).astype(np.float32)
    pts[:, 4] = 0.0  # ring index -> dt: the one keyframe sweep is the current one
    boxes, labels, npts = boxes_to_ego(truth.boxes, lidar_pose)
    keep = npts > 0
    h, w = cfg.image_height, cfg.image_width
    images, cam_to_ego, intrinsic, transforms = [], [], [], []
    for ch in rig.cameras:
        if ch not in cams:
            raise ValueError(f"sample {sample_token} lacks a {ch} keyframe image")
        frame = cams[ch]
        img = frame.image
        images.append(cv2.cvtColor(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB))
        # The camera's extrinsic at the LiDAR stamp: its own ego pose to global, then into the LiDAR's ego frame.
        cam_at_lidar = lidar_pose.global_to_ego @ frame.ego_pose.ego_to_global @ rig[ch].sensor_to_ego
        cam_to_ego.append(cam_at_lidar)
        intrinsic.append(np.asarray(rig[ch].intrinsic, dtype=float))
        transforms.append(area_resize_transform((img.shape[1], img.shape[0]), (w, h)))
    sample = {"images": np.stack(images), "points": pts, "boxes": boxes[keep], "labels": labels[keep],
              "cam_to_ego": np.stack(cam_to_ego), "intrinsic": np.stack(intrinsic),
              "image_transform": np.stack(transforms), "stamp_ns": np.int64(lidar_sweep.stamp_ns),
              "source_image_wh": np.array([cams[rig.cameras[0]].image.shape[1], cams[rig.cameras[0]].image.shape[0]])}
    return sample, lidar_pose


def describe_points(points: np.ndarray) -> dict:
    i = points[:, 3]
    return {"points": int(len(points)), "intensity_min": float(i.min()), "intensity_max": float(i.max()),
            "intensity_p50_p90_p99": [float(v) for v in np.percentile(i, [50, 90, 99])],
            "z_p1_p50": [float(v) for v in np.percentile(points[:, 2], [1, 50])]}


def recall_report(sample: dict, detections: tuple, match_distance_m: float = 2.0,
                  max_range_m: float = 50.0) -> dict:
    """Recall (class + BEV centre distance) of the sample's GT within max_range_m, overall and per class, and the
    false positives: detections within max_range_m that match no GT box of their class (per class)."""
    from mmbev.evaluation.nuscenes import match_greedy_pairs

    boxes, scores, labels = detections
    gt, gl = np.asarray(sample["boxes"]).reshape(-1, 9), np.asarray(sample["labels"])
    near = np.hypot(gt[:, 0], gt[:, 1]) <= max_range_m
    gt, gl = gt[near], gl[near]
    names = [CLASSES[i] for i in gl]
    boxes, scores, labels = np.asarray(boxes).reshape(-1, 9), np.asarray(scores), np.asarray(labels)
    near_det = np.hypot(boxes[:, 0], boxes[:, 1]) <= max_range_m
    boxes, scores, labels = boxes[near_det], scores[near_det], labels[near_det]
    pred_names = [CLASSES[i] for i in labels]
    matched, used = match_greedy_pairs(gt[:, :2], names, boxes[:, :2], pred_names, scores, match_distance_m)
    per_class, fp = {}, {}
    for c in CLASSES:
        m = np.array([n == c for n in names], dtype=bool)
        if m.any():
            per_class[c] = {"matched": int(matched[m].sum()), "objects": int(m.sum())}
        k = int(sum(1 for n, u in zip(pred_names, used) if n == c and not u))
        if k:
            fp[c] = k
    return {"gt_objects": int(len(gl)), "matched": int(matched.sum()),
            "recall": float(matched.mean()) if len(gl) else None, "detections": int(len(scores)),
            "per_class": per_class, "false_positives": int((~used).sum()), "false_positives_per_class": fp}


def main(argv=None) -> int:
    import torch

    from mmbev.nuscenes_io.reader import NuScenesReader
    from mmbev.model.evaluate import detect
    from mmbev.model.weights import load_weights

    p = argparse.ArgumentParser(prog="python -m mmbev.model.realdata", description=__doc__.splitlines()[0])
    p.add_argument("dataroot", type=Path)
    p.add_argument("--score-threshold", type=float, default=0.1)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    reader = NuScenesReader(args.dataroot)
    for kind in ("fusion", "lidar"):
        model, cfg = load_weights(kind)
        for token in reader.sample_tokens():
            sample, _ = sample_from_nuscenes(reader, token, cfg)
            if kind == "fusion":
                print(f"sample {token}: images {sample['images'].shape} from {tuple(sample['source_image_wh'])}, "
                      f"LiDAR {describe_points(sample['points'])}, GT with points {len(sample['labels'])}")
            dets = detect(model, sample, args.score_threshold)
            rep = recall_report(sample, dets)
            found = {CLASSES[c]: int((dets[2] == c).sum()) for c in np.unique(dets[2])}
            print(f"{kind}: {rep['detections']} detections {found}; recall {rep['matched']}/{rep['gt_objects']} "
                  f"per class {rep['per_class']}; false positives {rep['false_positives']} "
                  f"{rep['false_positives_per_class']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
