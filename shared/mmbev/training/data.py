"""Training samples from the synthetic world, their npz cache, and the seed split.

Seed split: evaluation uses seeds 0..99 (EVAL_SEEDS); training uses seeds from TRAIN_SEED_START = 1000 up, and
every training entry point refuses an evaluation seed, so a score is never measured on a scene the model saw.

A sample is one LiDAR sweep stamp of one world (scenario, seed), as numpy arrays:
    images           (N, H, W, 3) uint8 RGB at the network input size (N = the rig's six cameras)
    depth            (N, H, W) float16 metres along the optical axis, 0 = none (supervises the depth bins)
    points           (P, 5) float32 ego frame: x, y, z, intensity (0..255), dt (s, <= 0), n_sweeps compensated
    boxes, labels    (M, 9) ego-frame rows (x, y, z, w, l, h, yaw, vx, vy; velocity in ego axes), (M,) class ids
    cam_to_ego       (N, 4, 4); intrinsic (N, 3, 3) of the rendered image; image_transform (N, 3, 3) rendered ->
                     network pixels
The cameras are rendered AT the sweep stamp (the world is time-continuous), so the camera and LiDAR geometry of a
training sample agree exactly; they are rendered at twice the network size and area-downsampled, as a real camera
image would be. Boxes with no LiDAR point are dropped (nuScenes' training filter).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
import torch

from mmbev.core.classes import CLASS_INDEX
from mmbev.config.schema import SimConfig
from mmbev.core.geometry import global_to_ego_motion, quat_to_yaw, transform_points
from mmbev.core.sensors import LIDAR
from mmbev.stages.sync.bundle import compensate_sweeps
from mmbev.model.bevfusion import NetworkConfig
from mmbev.model.targets import depth_bin_targets, encode_targets

TRAIN_SEED_START = 1000
EVAL_SEEDS = range(0, 100)
DEFAULT_CACHE = Path(".cache") / "model-samples"  # beside the scene cache (sim.cache_dir), under the working folder
RENDER_FACTOR = 2  # render at twice the network size, then area-downsample


def check_training_seed(seed: int) -> int:
    if int(seed) in EVAL_SEEDS or int(seed) < TRAIN_SEED_START:
        raise ValueError(f"seed {seed} is reserved for evaluation (0..99) or below the training range; "
                         f"training seeds start at {TRAIN_SEED_START}")
    return int(seed)


@dataclass(frozen=True)
class SampleSpec:
    scenario: str
    seed: int
    sweep_index: int  # index of the LiDAR sweep in the world's schedule
    n_sweeps: int = 5

    def __post_init__(self):
        if self.n_sweeps < 1:
            raise ValueError("n_sweeps must be >= 1")
        if self.sweep_index < self.n_sweeps - 1:
            raise ValueError(f"sweep_index {self.sweep_index} has fewer than {self.n_sweeps - 1} sweeps before it")


def training_specs(scenarios: Sequence[str], seeds: Sequence[int], frames_per_scene: int, n_sweeps: int = 5,
                   sweep_step: int = 10) -> list[SampleSpec]:
    """Every `sweep_step`-th sweep (10 = 0.5 s at 20 Hz) of each training world, `frames_per_scene` of them."""
    specs = []
    for scenario in scenarios:
        for seed in seeds:
            check_training_seed(seed)
            for k in range(frames_per_scene):
                specs.append(SampleSpec(scenario, int(seed), n_sweeps - 1 + k * sweep_step + sweep_step, n_sweeps))
    return specs


def _area_downsample_depth(depth: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """The nearest valid depth in each output pixel's block (0 = none), so edges keep the foreground's depth."""
    h, w = out_hw
    fy, fx = depth.shape[0] // h, depth.shape[1] // w
    d = np.where(depth > 0, depth, np.inf).reshape(h, fy, w, fx)
    near = d.min(axis=(1, 3))
    return np.where(np.isfinite(near), near, 0.0).astype(np.float16)


def boxes_to_ego(boxes, ego_pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Global-frame Box3D list -> ego-frame (M, 9) rows, (M,) labels and (M,) num_lidar_pts."""
    ego_yaw = quat_to_yaw(ego_pose.rotation)
    rows, labels, npts = [], [], []
    for b in boxes:
        if b.class_name not in CLASS_INDEX:
            continue
        c, v = global_to_ego_motion(np.asarray(b.center, float)[None], np.asarray(b.velocity, float)[:2][None],
                                    ego_pose.ego_to_global)
        center, vel = c[0], v[0]
        yaw = float(np.arctan2(np.sin(b.yaw - ego_yaw), np.cos(b.yaw - ego_yaw)))
        rows.append([*center, *b.size_wlh, yaw, *vel])
        labels.append(CLASS_INDEX[b.class_name])
        npts.append(b.num_lidar_pts)
    return (np.asarray(rows, float).reshape(-1, 9), np.asarray(labels, np.int64), np.asarray(npts, np.int64))


def lidar_stamps(world) -> list[int]:
    return [t for t, ch in world.schedule() if ch == LIDAR]


def make_world(scenario: str, seed: int, cfg: NetworkConfig):
    from mmbev.sim import World  # the world is heavy; import it only when samples are built

    sim = SimConfig(image_width=cfg.image_width * RENDER_FACTOR, image_height=cfg.image_height * RENDER_FACTOR)
    return World(scenario, seed, sim=sim)


def build_sample(world, spec: SampleSpec, cfg: NetworkConfig) -> dict:
    """Render one training sample (see the module docstring). `world` must render at RENDER_FACTOR x the network
    size (make_world)."""
    stamps = lidar_stamps(world)
    if spec.sweep_index >= len(stamps):
        raise ValueError(f"sweep {spec.sweep_index} is past the world's {len(stamps)} sweeps")
    h, w = cfg.image_height, cfg.image_width
    if (world.sim.image_width, world.sim.image_height) != (w * RENDER_FACTOR, h * RENDER_FACTOR):
        raise ValueError("the world renders at the wrong size; build it with make_world(scenario, seed, cfg)")
    used = stamps[spec.sweep_index - spec.n_sweeps + 1:spec.sweep_index + 1]
    sweeps, gt = [], None
    for t in used:
        sweep, gt = world.lidar_sweep(t)
        sweeps.append(sweep)
    lidar = world.rig[LIDAR]
    pts = compensate_sweeps(sweeps, lidar)
    pts[:, :3] = transform_points(lidar.sensor_to_ego, pts[:, :3]).astype(np.float32)
    boxes, labels, npts = boxes_to_ego(gt.boxes, sweeps[-1].ego_pose)
    keep = npts > 0
    t_ns = used[-1]
    images, depths, cam_to_ego, intrinsic = [], [], [], []
    for ch in world.rig.cameras:
        frame = world.camera_frame(ch, t_ns, depth=True)
        images.append(cv2.cvtColor(cv2.resize(frame.image, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB))
        depths.append(_area_downsample_depth(frame.depth, (h, w)))
        cam_to_ego.append(world.rig[ch].sensor_to_ego)
        intrinsic.append(world.camera_intrinsic(ch))
    s = 1.0 / RENDER_FACTOR
    down = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]])  # area resize of pixel centres
    n = len(images)
    return {"images": np.stack(images), "depth": np.stack(depths), "points": pts.astype(np.float32),
            "boxes": boxes[keep], "labels": labels[keep], "cam_to_ego": np.stack(cam_to_ego),
            "intrinsic": np.stack(intrinsic), "image_transform": np.repeat(down[None], n, axis=0),
            "stamp_ns": np.int64(t_ns)}


@functools.lru_cache(maxsize=None)
def _world_version(scenario: str) -> str:
    from mmbev.nuscenes_io.cache import code_version
    return code_version(scenario)


class SampleCache:
    """npz files under root/<scenario>-<seed>-<world code version>/, keyed by the sweep's index in the world's schedule (the file holds
    its stamp), the sweep count and the network size, so epochs do not re-render and a cached sample needs no
    world. Worlds are built lazily, at most `max_worlds` kept."""

    def __init__(self, cfg: NetworkConfig, root: Optional[Path] = None, max_worlds: int = 4):
        self.cfg = cfg
        self.root = Path(root) if root is not None else DEFAULT_CACHE
        self.max_worlds = max_worlds
        self._worlds: dict[tuple[str, int], object] = {}

    def _get_world(self, scenario: str, seed: int):
        key = (scenario, seed)
        if key not in self._worlds:
            if len(self._worlds) >= self.max_worlds:
                self._worlds.pop(next(iter(self._worlds)))
            self._worlds[key] = make_world(scenario, seed, self.cfg)
        return self._worlds[key]

    def path(self, spec: SampleSpec) -> Path:
        name = f"sweep{spec.sweep_index:05d}-s{spec.n_sweeps}-{self.cfg.image_width}x{self.cfg.image_height}.npz"
        # the world's code version in the folder: a sample rendered by an older simulator is never reused
        return self.root / f"{spec.scenario}-{spec.seed}-{_world_version(spec.scenario)}" / name

    def labels(self, spec: SampleSpec) -> np.ndarray:
        """A sample's class labels, read alone from its cached file (no points or images decompressed)."""
        check_training_seed(spec.seed)
        p = self.path(spec)
        if p.exists():
            with np.load(p) as z:
                return z["labels"]
        return self.get(spec)["labels"]

    def get(self, spec: SampleSpec) -> dict:
        check_training_seed(spec.seed)
        p = self.path(spec)
        if p.exists():
            with np.load(p) as z:
                return {k: z[k] for k in z.files}
        sample = build_sample(self._get_world(spec.scenario, spec.seed), spec, self.cfg)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, **sample)
        tmp.replace(p)  # a crash mid-write never leaves a half file under the real name
        return sample


def collate(samples: Sequence[dict], cfg: NetworkConfig, device: torch.device | str = "cpu",
            offset_radius: int = 0, peak_gap: int = 0) -> tuple[dict, dict]:
    """Samples -> (model batch, targets), tensors on device. offset_radius: encode_targets' centre-offset
    targets around each centre (0: none); peak_gap: encode_targets' peak_gap (0: peaks at the centre cells)."""
    dev = torch.device(device)
    batch = {"points": [torch.from_numpy(s["points"]).float().to(dev) for s in samples]}
    if cfg.use_camera:
        batch["images"] = torch.from_numpy(np.stack([s["images"] for s in samples])).permute(0, 1, 4, 2, 3).to(dev)
        for k in ("cam_to_ego", "intrinsic", "image_transform"):
            batch[k] = torch.from_numpy(np.stack([s[k] for s in samples])).float().to(dev)
    enc = [encode_targets(s["boxes"], s["labels"], cfg.grid, offset_radius=offset_radius, peak_gap=peak_gap)
           for s in samples]
    targets = {k: torch.from_numpy(np.stack([e[k] for e in enc])).to(dev) for k in enc[0]}
    if cfg.use_camera and all("depth" in s for s in samples):  # inference samples (real data) have no depth
        depth = torch.from_numpy(np.stack([s["depth"] for s in samples]).astype(np.float32)).to(dev)
        targets["depth_bins"] = depth_bin_targets(depth, cfg.feature_stride, cfg.depth_min_m, cfg.depth_step_m,
                                                  cfg.depth_bins)
    return batch, targets


def augment_sample(sample: dict, flip_y: bool, rotation_rad: float) -> dict:
    """A global BEV augmentation of one sample: optionally mirror y -> -y, then rotate by rotation_rad about the
    ego z axis. Points, boxes (centre, yaw, velocity) and the cameras' cam_to_ego move together, so the lifted
    camera geometry stays consistent with the LiDAR and the targets; images and depth are unchanged (they live in
    the camera frame). Returns a new dict; the input is not modified."""
    c, s = np.cos(rotation_rad), np.sin(rotation_rad)
    mirror = np.diag([1.0, -1.0 if flip_y else 1.0, 1.0])
    a = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ mirror
    out = dict(sample)
    pts = sample["points"].copy()
    pts[:, :3] = (pts[:, :3].astype(np.float64) @ a.T).astype(np.float32)
    out["points"] = pts
    boxes = np.asarray(sample["boxes"], dtype=np.float64).reshape(-1, 9).copy()
    if len(boxes):
        boxes[:, :3] = boxes[:, :3] @ a.T
        yaw = -boxes[:, 6] if flip_y else boxes[:, 6]
        yaw = yaw + rotation_rad
        boxes[:, 6] = np.arctan2(np.sin(yaw), np.cos(yaw))
        boxes[:, 7:9] = boxes[:, 7:9] @ a[:2, :2].T  # NaN (unknown) velocities stay NaN
    out["boxes"] = boxes
    if "cam_to_ego" in sample:
        lift = np.eye(4)
        lift[:3, :3] = a
        out["cam_to_ego"] = lift @ np.asarray(sample["cam_to_ego"], dtype=np.float64)
    return out


def photometric_augment(images: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Camera appearance randomised, so the camera branch does not learn the renderer: per sample an exposure
    (gain 0.5..1.6 and a gamma 0.7..1.4), per camera a white balance (channel gains 0.85..1.15) and its own
    exposure offset (auto-exposure differs between cameras), a smooth multiplicative texture field (0.8..1.2 over
    a coarse grid: shading and surface texture the renderer lacks), a blur (Gaussian sigma up to 1.2 px, half the
    samples) and sensor noise (std up to 6 levels). images: (N, H, W, 3) uint8; returns a new uint8 array."""
    n, h, w, _ = images.shape
    x = images.astype(np.float32) / 255.0
    gain, gamma = rng.uniform(0.5, 1.6), rng.uniform(0.7, 1.4)
    blur = rng.uniform(0.3, 1.2) if rng.random() < 0.5 else 0.0
    noise = rng.uniform(0.0, 6.0 / 255.0)
    out = np.empty_like(images)
    for i in range(n):
        img = np.power(x[i], gamma) * gain * rng.uniform(0.85, 1.15)
        img *= rng.uniform(0.85, 1.15, 3)[None, None, :]
        field = rng.uniform(0.8, 1.2, (rng.integers(3, 7), rng.integers(4, 10))).astype(np.float32)
        img *= cv2.resize(field, (w, h), interpolation=cv2.INTER_CUBIC)[:, :, None]
        if blur:
            img = cv2.GaussianBlur(img, (0, 0), blur)
        if noise:
            img = img + rng.normal(0.0, noise, img.shape).astype(np.float32)
        out[i] = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return out


@torch.no_grad()
def detect(model, sample: dict, score_threshold: float = 0.1, top_k: int = 200,
           device: str | torch.device = "cpu") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One sample (build_sample layout) through a BEVFusion model -> ego-frame (boxes (M, 9), scores (M,),
    labels (M,)), best first (at most top_k before NMS)."""
    from mmbev.model.targets import decode
    batch, _ = collate([dict(sample, boxes=np.zeros((0, 9)), labels=np.zeros(0, np.int64))], model.cfg, device)
    out = model(batch)
    return decode(out, model.cfg.grid, top_k=top_k, score_threshold=score_threshold)[0]
