"""Run the sim-trained detector on a real nuScenes keyframe (images + LiDAR through the real calibration path).

    python -m mmbev.training.realdata ../shared/data/nuscenes-mini-1

A real keyframe becomes a model sample (the data.build_sample layout) like this:
- LiDAR: the LIDAR_TOP keyframe sweep (x, y, z, intensity, ring; sensor frame) and, with n_sweeps > 1, the sweeps
  before it (sweeps/LIDAR_TOP; a dataset without sweeps/ has the keyframe alone), ego-motion compensated into the
  keyframe's LiDAR frame as the sim path does (compensate_sweeps, which also drops each sweep's self-returns:
  within 1 m of the sensor, the ego's roof), then -> ego frame with the real lidar calibration; the ring column is
  replaced by dt (s, 0 for the keyframe, negative for older sweeps).
  Real intensity is 0..255 like the sim's, though the distributions differ (reported by `describe`).
- Cameras: each 1600x900 JPEG is area-resized to the network size (RGB); its image transform maps the real
  pixels to the network's (pixel-centre convention of the intrinsic, as data.build_sample does for the sim's
  2x render), with the real intrinsic. Each camera's cam_to_ego is taken at the LIDAR_TOP stamp:
  ego(lidar) <- global <- ego(camera) <- camera, since the cameras fire up to ~50 ms away from the LiDAR.
- Ground truth: the sample's annotations moved into the LIDAR_TOP ego frame, boxes with >= 1 LiDAR point.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from mmbev.core.classes import CLASSES
from mmbev.core.geometry import transform_points
from mmbev.core.sensors import LIDAR
from mmbev.model.bevfusion import NetworkConfig
from mmbev.training.data import boxes_to_ego
from mmbev.nuscenes_io.reader import DatasetError
from mmbev.stages.sync.bundle import compensate_sweeps


def area_resize_transform(src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> np.ndarray:
    """The 3x3 pixel map of an area resize (pixel centres at integer coordinates in both images)."""
    sx, sy = dst_wh[0] / src_wh[0], dst_wh[1] / src_wh[1]
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def sample_from_nuscenes(reader, sample_token: str, cfg: NetworkConfig, n_sweeps: int = 1,
                         depth: bool = False) -> tuple[dict, object]:
    """(model sample, the LIDAR_TOP ego pose) of one keyframe of a NuScenesReader dataset.

    n_sweeps: the keyframe sweep and up to n_sweeps - 1 LIDAR_TOP sweeps before it (reader.lidar_history; a
    dataset without sweeps/ has the keyframe alone), each moved into the keyframe's LiDAR frame with the ego poses
    and stamped with dt = its time offset (s, <= 0) by the sim path's compensate_sweeps, then into the ego frame:
    the channel layout of data.build_sample. depth: add "depth" (N, H, W) float16, the keyframe sweep's points
    projected into each network image (nearest return per pixel, 0 = none): the camera branch's depth supervision
    on real data, where no rendered depth exists (BEVDepth-style). A LiDAR-only cfg (use_camera False) reads no
    images: the sample then has no camera keys."""
    rig = reader.rig
    lidar = rig[LIDAR]
    sweeps = reader.lidar_history(sample_token, n_sweeps, LIDAR)
    lidar_sweep = sweeps[-1]
    truth = reader.ground_truth(sample_token)
    lidar_pose = lidar_sweep.ego_pose
    pts = compensate_sweeps(sweeps, lidar)  # x, y, z, intensity, dt: the ring column is dropped
    pts[:, :3] = transform_points(lidar.sensor_to_ego, pts[:, :3]).astype(np.float32)
    boxes, labels, npts = boxes_to_ego(truth.boxes, lidar_pose)
    keep = npts > 0
    h, w = cfg.image_height, cfg.image_width
    rows = reader.keyframe_rows(sample_token)
    images, cam_to_ego, intrinsic, transforms, depths = [], [], [], [], []
    source_wh = None
    for ch in (rig.cameras if cfg.use_camera else ()):
        if ch not in rows:
            raise DatasetError(f"sample {sample_token} lacks a {ch} keyframe image")
        frame = reader.read_sample_data(rows[ch])
        if frame is None:
            raise DatasetError(f"sample {sample_token}: the {ch} keyframe image file is missing")
        img = frame.image
        source_wh = source_wh or (img.shape[1], img.shape[0])
        images.append(cv2.cvtColor(cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB))
        # The camera's extrinsic at the LiDAR stamp: its own ego pose to global, then into the LiDAR's ego frame.
        cam_at_lidar = lidar_pose.global_to_ego @ frame.ego_pose.ego_to_global @ rig[ch].sensor_to_ego
        cam_to_ego.append(cam_at_lidar)
        intrinsic.append(np.asarray(rig[ch].intrinsic, dtype=float))
        transforms.append(area_resize_transform((img.shape[1], img.shape[0]), (w, h)))
        if depth:
            depths.append(lidar_depth_image(pts[pts[:, 4] == 0, :3], cam_at_lidar, intrinsic[-1], transforms[-1],
                                            (h, w)))
    sample = {"points": pts.astype(np.float32), "boxes": boxes[keep], "labels": labels[keep],
              "stamp_ns": np.int64(lidar_sweep.stamp_ns)}
    if cfg.use_camera:
        sample.update(images=np.stack(images), cam_to_ego=np.stack(cam_to_ego), intrinsic=np.stack(intrinsic),
                      image_transform=np.stack(transforms), source_image_wh=np.array(source_wh))
    if depth and cfg.use_camera:
        sample["depth"] = np.stack(depths)
    return sample, lidar_pose


def lidar_depth_image(points_ego: np.ndarray, cam_to_ego: np.ndarray, intrinsic: np.ndarray,
                      image_transform: np.ndarray, hw: tuple[int, int], min_depth_m: float = 0.5) -> np.ndarray:
    """Ego-frame points -> (H, W) float16 depth along the optical axis of one network image (the nearest point per
    pixel, 0 = none)."""
    h, w = hw
    ego_to_cam = np.linalg.inv(cam_to_ego)
    p = points_ego.astype(np.float64) @ ego_to_cam[:3, :3].T + ego_to_cam[:3, 3]
    p = p[p[:, 2] > min_depth_m]
    uv = (image_transform @ intrinsic @ p.T).T
    u, v = np.rint(uv[:, 0] / uv[:, 2]).astype(np.int64), np.rint(uv[:, 1] / uv[:, 2]).astype(np.int64)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    out = np.full(h * w, np.inf)
    np.minimum.at(out, v[inside] * w + u[inside], p[inside, 2])
    return np.where(np.isfinite(out), out, 0.0).reshape(h, w).astype(np.float16)


# ------------------------------------------------------------------------------------ datasets and splits
DATASET_PREFIX = "nuscenes:"
SPLIT_ALL = "all"


def parse_dataset(arg: str) -> Path:
    """"nuscenes:DIR" -> DIR (a DatasetError, one line, for anything else)."""
    if not str(arg).startswith(DATASET_PREFIX) or len(str(arg)) == len(DATASET_PREFIX):
        raise DatasetError(f"--dataset must be {DATASET_PREFIX}DIR (a nuScenes-format dataroot), got {arg!r}")
    return Path(str(arg)[len(DATASET_PREFIX):]).expanduser()


def open_dataset(arg: str, version: Optional[str] = None):
    """A NuScenesReader on --dataset nuscenes:DIR [--version]; DatasetError (one line) when DIR holds no tables."""
    from mmbev.nuscenes_io.reader import NuScenesReader

    return NuScenesReader(parse_dataset(arg), version=version)


def split_scenes(reader, split: str) -> list[str]:
    """The dataset's scenes in a split: "all" (every scene of the dataset), a nuscenes-devkit split
    (nuscenes.utils.splits: train, val, mini_train, mini_val, ...; the scenes of it the dataset holds, in the
    split's order) or a comma-separated list of scene names. DatasetError when that leaves no scene (the message
    lists the dataset's scenes)."""
    have = reader.scenes
    if split == SPLIT_ALL:
        scenes = list(have)
    else:
        from nuscenes.utils.splits import create_splits_scenes

        official = create_splits_scenes()
        if split in official:
            present = set(have)
            scenes = [s for s in official[split] if s in present]
        else:
            names = [n.strip() for n in split.split(",") if n.strip()]
            unknown = [n for n in names if n not in have]
            if unknown:
                raise DatasetError(f"split {split!r} is neither 'all', a nuScenes split ({', '.join(official)}) "
                                   f"nor scenes of the dataset: {', '.join(unknown)} not in {reader.table_dir} "
                                   f"(scenes: {_scene_list(have)})")
            scenes = names
    if not scenes:
        raise DatasetError(f"split {split!r} holds none of the scenes of {reader.table_dir} "
                           f"(scenes: {_scene_list(have)}); pass --split all or a scene list")
    return scenes


def _scene_list(names: list, limit: int = 20) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "")


def split_tokens(reader, scenes: list) -> list[str]:
    """The keyframe (sample) tokens of the scenes, in scene then time order."""
    return [tok for scene in scenes for tok in reader.sample_tokens(scene)]


class NuScenesSampleCache:
    """Real keyframes as model samples (sample_from_nuscenes with depth), cached as npz like data.SampleCache:
    root/nuscenes-<version>-<hash of the dataroot>/<sample token>-s<sweeps>-<W>x<H>.npz (-s<sweeps>-lidar.npz for a
    LiDAR-only cfg, whose samples hold no images)."""

    def __init__(self, reader, cfg: NetworkConfig, n_sweeps: int, root: Optional[Path] = None):
        import hashlib

        from mmbev.training.data import DEFAULT_CACHE

        if n_sweeps < 1:
            raise ValueError("n_sweeps must be >= 1")
        self.reader, self.cfg, self.n_sweeps = reader, cfg, int(n_sweeps)
        key = hashlib.sha1(str(Path(reader.dataroot).resolve()).encode()).hexdigest()[:10]
        self.root = (Path(root) if root is not None else DEFAULT_CACHE) / f"nuscenes-{reader.version}-{key}"

    def path(self, token: str) -> Path:
        size = f"{self.cfg.image_width}x{self.cfg.image_height}" if self.cfg.use_camera else "lidar"
        return self.root / f"{token}-s{self.n_sweeps}-{size}.npz"

    def labels(self, token: str) -> np.ndarray:
        p = self.path(token)
        if p.exists():
            with np.load(p) as z:
                return z["labels"]
        return self.get(token)["labels"]

    def get(self, token: str) -> dict:
        p = self.path(token)
        if p.exists():
            with np.load(p) as z:
                return {k: z[k] for k in z.files}
        sample, _ = sample_from_nuscenes(self.reader, token, self.cfg, self.n_sweeps, depth=True)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **sample)
        tmp.replace(p)  # a crash mid-write never leaves a half file under the real name
        return sample


def describe_points(points: np.ndarray) -> dict:
    i = points[:, 3]
    return {"points": int(len(points)), "intensity_min": float(i.min()), "intensity_max": float(i.max()),
            "intensity_p50_p90_p99": [float(v) for v in np.percentile(i, [50, 90, 99])],
            "z_p1_p50": [float(v) for v in np.percentile(points[:, 2], [1, 50])]}


def recall_report(sample: dict, detections: tuple, match_distance_m: float = 2.0,
                  max_range_m: float = 50.0) -> dict:
    """Recall (class + BEV centre distance) of the sample's GT within max_range_m, overall and per class, and the
    false positives: detections within max_range_m that match no GT box of their class (per class)."""
    from mmbev.evaluation.matching import match_greedy_pairs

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
    from mmbev.training.data import detect
    from mmbev.model.weights import load_weights

    p = argparse.ArgumentParser(prog="python -m mmbev.training.realdata", description=__doc__.splitlines()[0])
    p.add_argument("dataroot", type=Path)
    p.add_argument("--score-threshold", type=float, default=0.1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--weights-dir", type=Path, default=None, help="fusion.pt and lidar.pt (default: the shipped)")
    p.add_argument("--json", type=Path, default=None, help="also write the reports (per model) here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    reader = NuScenesReader(args.dataroot)
    reports = {}
    for kind in ("fusion", "lidar"):
        model, cfg = load_weights(kind, args.weights_dir / f"{kind}.pt" if args.weights_dir else None)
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
            reports.setdefault(kind, {})[token] = rep
    if args.json:
        args.json.write_text(json.dumps(reports, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
