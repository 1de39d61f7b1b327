"""Train the fusion or LiDAR-only detector on synthetic worlds (training seeds 1000+, never the evaluation seeds).

    python -m mmbev.training.train --model fusion --steps 2000 --out out/train-fusion     (later: mmbev train)
    mmbev train --dataset nuscenes:DIR [--version v1.0-trainval] [--split train] --out out/train-nuscenes

With --dataset, the samples are the split's real keyframes (realdata.sample_from_nuscenes: up to --sweeps LIDAR_TOP
sweeps ego-motion compensated into the keyframe's frame, the devkit's boxes and velocities, the keyframe's LiDAR
projected into the cameras as depth supervision), cached as npz like the sim's; the targets, augmentations,
checkpoints and provenance are the same.

Loss = heatmap focal loss + 0.25 x L1 box regression (+ 0.25 x L1 of the centre offsets from the cells around each
centre with --offset-radius; + depth cross-entropy for the fusion model). AdamW, gradient
clipping, a fixed seed. A checkpoint (model, optimizer, step, sample order, torch and numpy RNG states) is written
every --save-every steps and at the end, atomically; --resume continues from the newest one and reproduces the
uninterrupted run step for step. Uses CUDA when present (--device auto).

Where the time goes (2 CPU cores, defaults, measured by bench.py): rendering a sample (~0.3 s for six cameras at
512x288 and five sweeps) is paid once per sample thanks to the npz cache; a training step at batch 2 is
dominated by the BEV backbone + head at 128x128 and its backward, then the camera backbone on 12 images.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

from mmbev.core.classes import CLASSES
from mmbev.model.bevfusion import BEVFusion, NetworkConfig
from mmbev.training.data import SampleCache, augment_sample, collate, photometric_augment, training_specs
from mmbev.model.targets import depth_loss, detection_loss
from mmbev.model.weights import config_to_dict  # noqa: F401 - re-exported: train.config_to_dict

HELP = "train the fusion or LiDAR-only detector on synthetic worlds or a nuScenes dataset (resumable checkpoints)"
REGRESSION_WEIGHT = 0.25
DEPTH_WEIGHT = 1.0
CHECKPOINT_NAME = "checkpoint.pt"
PROVENANCE_NAME = "provenance.json"
MAX_ROTATION_RAD = np.pi / 8  # global-rotation augmentation range, +-22.5 degrees
WARMUP_STEPS = 50
FINAL_LR_FRACTION = 0.05  # the cosine schedule ends at this fraction of the peak learning rate


def model_config(kind: str, **overrides) -> NetworkConfig:
    if kind not in ("fusion", "lidar"):
        raise ValueError(f"model must be 'fusion' or 'lidar', got {kind!r}")
    return NetworkConfig(use_camera=(kind == "fusion"), **overrides)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class Trainer:
    """One model, one optimizer, a deterministic sample order; step() trains on the next batch."""

    def __init__(self, cfg: NetworkConfig, get_sample: Callable[[int], dict], num_samples: int, seed: int = 0,
                 batch_size: int = 2, lr: float = 2e-3, device: str | torch.device = "cpu", grad_clip: float = 35.0,
                 augment: bool = False, total_steps: int | None = None, camera_dropout: float = 0.0,
                 min_sweeps: int = 0, velocity_weight: float = 0.2, sample_weights=None, offset_radius: int = 0,
                 photometric: float = 0.0, peak_gap: int = 0, max_sweeps: int = 0):
        """augment: random y-mirror and global rotation (augment_sample) per sample. total_steps: when given, the
        learning rate warms up linearly over WARMUP_STEPS and then follows a cosine down to FINAL_LR_FRACTION at
        total_steps (constant after); None keeps it constant. camera_dropout: the probability that a sample's
        camera BEV is zeroed (fusion model), so the same weights decode LiDAR-only frames. min_sweeps: when > 0,
        each sample keeps only its newest k sweeps, k uniform in [min_sweeps, sweeps in the sample], so the model
        serves every sweep count the coordinator may choose. sample_weights: when given (one non-negative weight
        per sample, e.g. class_balanced_weights), each epoch draws num_samples indices with replacement in
        proportion to them instead of a permutation. offset_radius: also train the centre offset from the cells
        within this many cells of each centre (encode_targets), 0: the centre cell only. photometric: the
        probability that a sample's images get a random camera appearance (data.photometric_augment; with
        augment only, fusion model only). peak_gap: encode_targets' peak_gap (same-class peaks kept this many
        cells apart; 0: always the centre cell). max_sweeps: with min_sweeps, k is drawn from [min_sweeps,
        max_sweeps] (0: up to the sample's count): the mandatory lane's one-sweep regime from 10-sweep samples."""
        if num_samples < 1:
            raise ValueError("need at least one training sample")
        if batch_size < 1:
            raise ValueError("batch_size must be >= 1")
        self.cfg, self.get_sample, self.num_samples = cfg, get_sample, num_samples
        self.batch_size, self.grad_clip = batch_size, grad_clip
        self.device = torch.device(device)
        torch.manual_seed(seed)
        self.model = BEVFusion(cfg).to(self.device)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=lr, weight_decay=0.01)
        if total_steps is not None and total_steps < 1:
            raise ValueError("total_steps must be >= 1")
        self.augment, self.total_steps = augment, total_steps
        if not 0.0 <= camera_dropout < 1.0:
            raise ValueError(f"camera_dropout must be in [0, 1), got {camera_dropout}")
        self.camera_dropout = camera_dropout if cfg.use_camera else 0.0
        self.min_sweeps = int(min_sweeps)
        self.max_sweeps = int(max_sweeps)
        if self.max_sweeps and not 0 < self.min_sweeps <= self.max_sweeps:
            raise ValueError(f"max_sweeps {max_sweeps} needs 0 < min_sweeps <= max_sweeps (min_sweeps {min_sweeps})")
        if not 0.0 <= velocity_weight <= 10.0:
            raise ValueError(f"velocity_weight must be in [0, 10], got {velocity_weight}")
        self.velocity_weight = float(velocity_weight)
        if not 0 <= int(offset_radius) <= 4:
            raise ValueError(f"offset_radius must be in [0, 4] cells, got {offset_radius}")
        self.offset_radius = int(offset_radius)
        if not 0.0 <= photometric <= 1.0:
            raise ValueError(f"photometric must be in [0, 1], got {photometric}")
        self.photometric = float(photometric) if cfg.use_camera else 0.0
        if int(peak_gap) not in (0, 2, 3):
            raise ValueError(f"peak_gap must be 0, 2 or 3 cells, got {peak_gap}")
        self.peak_gap = int(peak_gap)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self._lr_factor)
        self.augment_rng = np.random.default_rng([seed, 1])  # its own stream: augmenting leaves the order alone
        self.rng = np.random.default_rng(seed)  # the sample order
        self.step_count = 0
        self.sample_p = None
        if sample_weights is not None:
            w = np.asarray(sample_weights, dtype=float).reshape(-1)
            if len(w) != num_samples or not np.isfinite(w).all() or (w < 0).any() or w.sum() <= 0:
                raise ValueError(f"sample_weights must be {num_samples} finite non-negative weights, not all 0")
            self.sample_p = w / w.sum()
        self.order = self._epoch_order()
        self.cursor = 0

    def _epoch_order(self) -> np.ndarray:
        if self.sample_p is None:
            return self.rng.permutation(self.num_samples)
        return self.rng.choice(self.num_samples, size=self.num_samples, replace=True, p=self.sample_p)

    def _lr_factor(self, step: int) -> float:
        if self.total_steps is None:
            return 1.0
        warm = min(WARMUP_STEPS, max(1, self.total_steps // 10))
        if step < warm:
            return (step + 1) / warm
        t = min(1.0, (step - warm) / max(1, self.total_steps - warm))
        return FINAL_LR_FRACTION + (1 - FINAL_LR_FRACTION) * 0.5 * (1 + np.cos(np.pi * t))

    def _sample(self, index: int) -> dict:
        sample = self.get_sample(index)
        if self.min_sweeps > 0:
            sample = keep_newest_sweeps(sample, self.augment_rng, self.min_sweeps, self.max_sweeps)
        if not self.augment:
            return sample
        flip = bool(self.augment_rng.random() < 0.5)
        angle = float(self.augment_rng.uniform(-MAX_ROTATION_RAD, MAX_ROTATION_RAD))
        out = augment_sample(sample, flip, angle)
        if self.photometric and "images" in out and self.augment_rng.random() < self.photometric:
            out["images"] = photometric_augment(out["images"], self.augment_rng)
        return out

    def _next_indices(self) -> list[int]:
        out = []
        while len(out) < self.batch_size:
            if self.cursor >= len(self.order):
                self.order, self.cursor = self._epoch_order(), 0
            out.append(int(self.order[self.cursor]))
            self.cursor += 1
        return out

    def losses(self, batch: dict, targets: dict) -> dict:
        out = self.model(batch)
        parts = detection_loss(out, targets, self.velocity_weight)
        total = parts["heatmap"] + REGRESSION_WEIGHT * parts["regression"]
        if "offset_aux" in parts:
            total = total + REGRESSION_WEIGHT * parts["offset_aux"]
        if out["depth_logits"] is not None and "depth_bins" in targets:
            parts["depth"] = depth_loss(out["depth_logits"], targets["depth_bins"])
            total = total + DEPTH_WEIGHT * parts["depth"]
        parts["total"] = total
        return parts

    def step(self) -> dict:
        self.model.train()
        batch, targets = collate([self._sample(i) for i in self._next_indices()], self.cfg, self.device,
                                 offset_radius=self.offset_radius, peak_gap=self.peak_gap)
        if self.camera_dropout:
            keep = self.augment_rng.random(len(batch["points"])) >= self.camera_dropout
            batch["camera_keep"] = torch.from_numpy(keep).to(self.device)
        parts = self.losses(batch, targets)
        self.optimizer.zero_grad(set_to_none=True)
        parts["total"].backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.step_count += 1
        out = {k: float(v.detach()) for k, v in parts.items()}
        out["lr"] = self.optimizer.param_groups[0]["lr"]
        return out

    def state(self) -> dict:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(), "step": self.step_count,
                "order": self.order.copy(), "cursor": self.cursor, "numpy_rng": self.rng.bit_generator.state,
                "scheduler": self.scheduler.state_dict(), "augment_rng": self.augment_rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(),
                "cuda_rng": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
                "config": config_to_dict(self.cfg)}

    def save(self, path: Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        torch.save(self.state(), tmp)
        tmp.replace(path)  # atomic: an interrupted save keeps the previous checkpoint intact

    def init_model(self, path: Path) -> None:
        """The model's weights from a shipped weights file or a training checkpoint (same model config); the
        optimizer, schedule and sample order stay fresh (fine-tuning)."""
        state = torch.load(Path(path), map_location=self.device, weights_only=False)  # checkpoints hold rng states
        tensors = state.get("state_dict", state.get("model"))
        if tensors is None or "config" not in state:
            raise ValueError(f"{path} is neither a weights file nor a training checkpoint")
        if state["config"] != config_to_dict(self.cfg):
            raise ValueError(f"{path} holds another model config: {state['config']}")
        self.model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in tensors.items()})

    def load(self, path: Path) -> None:
        state = torch.load(Path(path), map_location=self.device, weights_only=False)
        if state["config"] != config_to_dict(self.cfg):
            raise ValueError(f"checkpoint {path} was trained with another model config: {state['config']}")
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step_count, self.order, self.cursor = int(state["step"]), np.asarray(state["order"]), int(state["cursor"])
        self.rng.bit_generator.state = state["numpy_rng"]
        if "scheduler" in state:
            self.scheduler.load_state_dict(state["scheduler"])
        if "augment_rng" in state:
            self.augment_rng.bit_generator.state = state["augment_rng"]
        torch.set_rng_state(state["torch_rng"])
        if state.get("cuda_rng") is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["cuda_rng"])


def class_balanced_weights(labels_per_sample, num_classes: int) -> np.ndarray:
    """Sampling weights in the spirit of CBGS (Zhu et al. 2019, "Class-balanced grouping and sampling"): a
    sample's weight is the sum, over the classes it holds, of 1 / (the number of samples holding that class), so
    every class present in the data draws about the same share of the batches; a sample with no labelled object
    weighs as much as one holding only the most common class. Rare classes (trailers, buses, construction vehicles
    on a few highway worlds) are then seen as often as cars, instead of a few times an epoch."""
    present = [np.unique(np.asarray(lab, dtype=np.int64).reshape(-1)) for lab in labels_per_sample]
    for p in present:
        if len(p) and (p.min() < 0 or p.max() >= num_classes):
            raise ValueError(f"labels must index the {num_classes} classes, got {p.min()}..{p.max()}")
    counts = np.zeros(num_classes, dtype=float)
    for p in present:
        counts[p] += 1
    floor = 1.0 / counts.max() if counts.max() > 0 else 1.0
    return np.array([float(sum(1.0 / counts[c] for c in p)) if len(p) else floor for p in present])


def keep_newest_sweeps(sample: dict, rng: np.random.Generator, min_sweeps: int, max_sweeps: int = 0) -> dict:
    """A sample with only its newest k sweeps (k uniform in [min_sweeps, the sample's sweep count, or max_sweeps
    when that is lower and > 0]); a sweep is the set of points sharing one dt (0 for the newest, negative for older
    ones)."""
    pts = sample["points"]
    dts = np.unique(pts[:, 4])[::-1]  # newest (0) first
    if len(dts) <= min_sweeps:
        return sample
    top = min(len(dts), max_sweeps) if max_sweeps > 0 else len(dts)
    k = int(rng.integers(min_sweeps, max(min_sweeps, top) + 1))
    if k == len(dts):
        return sample
    return dict(sample, points=pts[pts[:, 4] >= dts[k - 1]])


def load_model(path: Path, device: str | torch.device = "cpu") -> BEVFusion:
    """A trained detector from a checkpoint, in eval mode."""
    from mmbev.core.geometry import BevGrid

    state = torch.load(Path(path), map_location=device, weights_only=False)
    cfg_dict = dict(state["config"])
    cfg_dict["grid"] = BevGrid(**cfg_dict["grid"])
    model = BEVFusion(NetworkConfig(**cfg_dict)).to(device)
    model.load_state_dict(state["model"])
    return model.eval()


def add_arguments(p: argparse.ArgumentParser) -> None:
    from mmbev.config.schema import schema_default
    p.add_argument("--model", choices=("fusion", "lidar"), default="fusion")
    p.add_argument("--dataset", default=None, metavar="nuscenes:DIR",
                   help="train on a real nuScenes-format dataset instead of synthetic worlds (--scenarios, --seeds, "
                        "--frames-per-scene and --sweep-step are then unused; --sweeps counts LIDAR_TOP sweeps)")
    p.add_argument("--version", default=None, help="with --dataset: v1.0-trainval | v1.0-mini | ... (default: the "
                                                   "one version folder in DIR)")
    p.add_argument("--split", default="train",
                   help="with --dataset: a nuScenes split (train, val, mini_train, mini_val, ...), 'all' (every "
                        "scene of the dataset) or a comma-separated scene list")
    p.add_argument("--scenarios", nargs="+", default=["urban", "highway", "intersection", "parking"])
    p.add_argument("--seeds", type=int, default=10, help="training worlds per scenario (seeds 1000, 1001, ...)")
    p.add_argument("--frames-per-scene", type=int, default=8, help="sweeps taken from each world")
    p.add_argument("--sweep-step", type=int, default=20, help="sweeps between two samples of a world (20 = 1 s)")
    p.add_argument("--sweeps", type=int, default=schema_default("pipeline.sweeps"),
                   help="LiDAR sweeps per sample (ego-motion compensated)")
    p.add_argument("--min-sweeps", type=int, default=2,
                   help="train on the newest k sweeps, k uniform in [min, --sweeps] (0: always all)")
    p.add_argument("--max-sweeps", type=int, default=0,
                   help="with --min-sweeps: k at most this (0: --sweeps); e.g. 1-2 for the mandatory lane's one sweep")
    p.add_argument("--steps", type=int, default=2000, help="total steps; also the length of the cosine schedule")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--lr", type=float, default=2e-3, help="peak learning rate")
    p.add_argument("--schedule", choices=("cosine", "constant"), default="cosine")
    p.add_argument("--no-augment", dest="augment", action="store_false",
                   help="turn off the random y-mirror and global rotation")
    p.add_argument("--camera-dropout", type=float, default=0.2,
                   help="fusion model: probability of zeroing a sample's camera BEV (trains the LiDAR-only decode)")
    p.add_argument("--photometric", type=float, default=0.8,
                   help="probability that a sample's images get a random camera appearance (exposure, white "
                        "balance, texture, blur, noise; fusion model only)")
    p.add_argument("--velocity-weight", type=float, default=0.2,
                   help="L1 weight of the velocity channels (CenterPoint's 0.2)")
    p.add_argument("--balance-classes", action="store_true",
                   help="draw samples in proportion to class_balanced_weights (CBGS-style) instead of uniformly")
    p.add_argument("--offset-radius", type=int, default=0,
                   help="also regress the centre offset from the cells within this many cells of each centre "
                        "(0: the centre cell only, CenterPoint's targets)")
    p.add_argument("--peak-gap", type=int, default=0, choices=(0, 2, 3),
                   help="keep same-class heatmap peaks this many cells apart, moving a crowded box's peak to the "
                        "nearest free cell with its offset pointing to the true centre (2: two pedestrians in "
                        "adjacent cells both decode; 0: CenterPoint's centre cell)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    p.add_argument("--out", type=Path, default=Path("out/train"))
    p.add_argument("--cache", type=Path, default=None, help="sample cache folder (default .cache/model-samples)")
    p.add_argument("--save-every", type=int, default=100)
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt when it exists")
    p.add_argument("--init-from", type=Path, default=None,
                   help="fine-tune: start the model from these weights (a shipped weights file or a training "
                        "checkpoint) with a fresh optimizer and schedule; ignored when --resume finds a checkpoint")
    p.add_argument("--max-minutes", type=float, default=0.0,
                   help="stop (with a checkpoint) after this much wall time; --resume continues later (0: no limit)")
    p.add_argument("--prepare-only", action="store_true", help="render the sample cache and exit")


def _append_log(path: Path, row: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(row) + "\n")


def _git_commit() -> Optional[str]:
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                             cwd=Path(__file__).resolve().parent)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def write_provenance(args, data_info: dict, trainer: "Trainer", log_path: Path, steps_this_run: int,
                     seconds_this_run: float, device) -> Path:
    """OUT/provenance.json: the command, commit, data, steps, time and the loss at the start and end of the log
    (what `python -m mmbev.model.weights --meta` writes beside exported weights). Rewritten at the end of every
    run; a resumed run keeps the earlier runs' wall time in "runs"."""
    path = Path(args.out) / PROVENANCE_NAME
    earlier = []
    if path.is_file():
        try:
            earlier = json.loads(path.read_text()).get("runs", [])
        except (ValueError, AttributeError):
            earlier = []
    rows = []
    if log_path.is_file():
        rows = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]

    def mean_total(part):
        return float(np.mean([r["total"] for r in part])) if part else None

    k = min(10, len(rows))
    doc = {"kind": args.model, "command": "mmbev train " + " ".join(sys.argv[2:] if sys.argv[1:2] == ["train"]
                                                                      else sys.argv[1:]),
           "commit": _git_commit(), "data": data_info, "steps": trainer.step_count, "total_steps": args.steps,
           "batch_size": args.batch_size, "lr": args.lr, "schedule": args.schedule, "augment": args.augment,
           "camera_dropout": args.camera_dropout, "min_sweeps": args.min_sweeps, "max_sweeps": args.max_sweeps,
           "peak_gap": args.peak_gap,
           "init_from": str(args.init_from) if args.init_from else None,
           "loss_first_10_mean": mean_total(rows[:k]), "loss_last_10_mean": mean_total(rows[-k:] if k else []),
           "runs": earlier + [{"steps": steps_this_run, "seconds": round(seconds_this_run, 1), "device": str(device),
                               "threads": torch.get_num_threads()}]}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def run(args) -> int:
    from mmbev.nuscenes_io.reader import DatasetError

    try:
        return _run(args)
    except DatasetError as e:  # a real dataset missing a file or inconsistent: say which, one line
        print(f"mmbev train: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    from mmbev.core.progress import Progress

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = model_config(args.model)
    data_info = {}
    if args.dataset is not None:
        from mmbev.training.realdata import NuScenesSampleCache, open_dataset, split_scenes, split_tokens

        reader = open_dataset(args.dataset, args.version)  # DatasetError: one line, exit 2 (run)
        scenes = split_scenes(reader, args.split)
        specs = split_tokens(reader, scenes)  # one sample per keyframe token
        cache = NuScenesSampleCache(reader, cfg, args.sweeps, args.cache)
        data_info = {"dataset": str(reader.dataroot), "version": reader.version, "split": args.split,
                     "scenes": len(scenes), "samples": len(specs), "sweeps": args.sweeps}
        print(f"nuScenes {reader.dataroot} ({reader.version}), split {args.split}: {len(scenes)} scenes, "
              f"{len(specs)} keyframes, up to {args.sweeps} LIDAR_TOP sweeps each")
    else:
        specs = training_specs(args.scenarios, range(1000, 1000 + args.seeds), args.frames_per_scene, args.sweeps,
                               sweep_step=args.sweep_step)
        cache = SampleCache(cfg, args.cache, max_worlds=1)
        data_info = {"scenarios": args.scenarios, "seeds": [1000, 1000 + args.seeds - 1],
                     "frames_per_scene": args.frames_per_scene, "sweep_step": args.sweep_step,
                     "samples": len(specs), "sweeps": args.sweeps}
    if args.prepare_only:
        t0 = time.perf_counter()
        with Progress("render samples", total=len(specs), unit="samples") as bar:
            for spec in specs:
                cache.get(spec)
                bar.update()
        print(f"{len(specs)} samples cached under {cache.root} in {time.perf_counter() - t0:.1f} s")
        return 0
    device = pick_device(args.device)
    weights = None
    if args.balance_classes:
        weights = class_balanced_weights([cache.labels(sp) for sp in specs], len(CLASSES))
        print(f"class-balanced sampling: weights {weights.min():.3g}..{weights.max():.3g} over {len(specs)} samples")
    trainer = Trainer(cfg, lambda i: cache.get(specs[i]), len(specs), seed=args.seed, batch_size=args.batch_size,
                      lr=args.lr, device=device, augment=args.augment,
                      total_steps=args.steps if args.schedule == "cosine" else None,
                      camera_dropout=args.camera_dropout, min_sweeps=args.min_sweeps, max_sweeps=args.max_sweeps,
                      velocity_weight=args.velocity_weight, sample_weights=weights,
                      offset_radius=args.offset_radius, photometric=args.photometric, peak_gap=args.peak_gap)
    ckpt = args.out / CHECKPOINT_NAME
    log_path = args.out / "losses.jsonl"
    args.out.mkdir(parents=True, exist_ok=True)
    if args.resume and ckpt.exists():
        trainer.load(ckpt)
        print(f"resumed from {ckpt} at step {trainer.step_count}")
    elif args.init_from is not None:
        trainer.init_model(args.init_from)
        print(f"fine-tuning from {args.init_from}")
    bar = Progress(f"train {args.model}", total=args.steps, unit="steps")
    bar.update_to(trainer.step_count)
    t0 = time.perf_counter()
    start = trainer.step_count
    stopped_early = False
    while trainer.step_count < args.steps:
        t_step = time.perf_counter()
        parts = trainer.step()
        parts["step"], parts["seconds"] = trainer.step_count, time.perf_counter() - t_step
        _append_log(log_path, parts)
        bar.update(1)
        bar.set_postfix({k: f"{v:.3g}" for k, v in parts.items() if k not in ("step", "seconds")})
        if trainer.step_count % args.save_every == 0 or trainer.step_count == args.steps:
            trainer.save(ckpt)
        if args.max_minutes and time.perf_counter() - t0 > 60 * args.max_minutes:
            trainer.save(ckpt)
            stopped_early = trainer.step_count < args.steps
            break
    bar.close()
    done = trainer.step_count - start
    took = time.perf_counter() - t0
    write_provenance(args, data_info, trainer, log_path, done, took, device)
    if done:
        print(f"{done} steps in {took:.1f} s ({took / done:.2f} s/step on {device}); checkpoint {ckpt}")
    if stopped_early:
        print(f"stopped at step {trainer.step_count} of {args.steps} (--max-minutes); --resume continues")
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m mmbev.training.train", description=HELP)
    add_arguments(parser)
    raise SystemExit(run(parser.parse_args()))
