"""Per-stage CPU latency of the detector on one frame, dense vs ROI crop vs ROI crop at half resolution, measured
side by side in one run (same process, same sample, interleaved repeats, median of each).

    python -m mmbev.model.bench --threads 2 --repeats 5

The frame is a real world sample (urban, training seed 1000); the ROIs are the frame's ground-truth boxes within
`--roi-range` metres ahead (standing in for the previous frame's mandatory detections), projected into each camera.
A training step (forward + backward, batch 2) is timed too, to size a training run.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from .bevfusion import BEVFusion
from .data import SampleCache, collate, training_specs
from .sparse import plan_camera_crops, rois_from_boxes, roi_point_mask
from .targets import decode
from .train import Trainer, model_config


def _timed(fn, times: list):
    t0 = time.perf_counter()
    out = fn()
    times.append(time.perf_counter() - t0)
    return out


@torch.no_grad()
def stage_times(model: BEVFusion, batch: dict, plans: dict, repeats: int) -> dict:
    """{config: {stage: median seconds}} for config in ('dense', *plans)."""
    cfg = model.cfg
    configs = {"dense": None, **plans}
    times = {c: {s: [] for s in ("image_backbone", "view_transform", "voxel_encoder", "fuser_head", "decode")}
             for c in configs}
    geo = (batch["cam_to_ego"], batch["intrinsic"], batch["image_transform"])
    for r in range(repeats + 1):  # the first round warms up and is dropped
        for name, plan in configs.items():
            t = times[name]
            if plan is None:
                feats, mask = _timed(lambda: model.camera_dense(batch["images"]), t["image_backbone"])
            else:
                feats, mask = _timed(lambda: model.camera_sparse(batch["images"], plan), t["image_backbone"])
            cam, _ = _timed(lambda: model.view_transform(feats, *geo, mask), t["view_transform"])
            lidar = _timed(lambda: model.lidar_bev(model.pillars(batch["points"])), t["voxel_encoder"])
            out = _timed(lambda: model.head(model.bev_backbone(model.fuser([cam, lidar]))), t["fuser_head"])
            _timed(lambda: decode(out, cfg.grid), t["decode"])
            if r == 0:
                for v in t.values():
                    v.clear()
    return {c: {s: statistics.median(v) for s, v in st.items()} for c, st in times.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mmbev.model.bench", description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--roi-range", type=float, default=25.0)
    p.add_argument("--train-steps", type=int, default=3)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = model_config("fusion")
    spec = training_specs(["urban"], [1000], 1, 5)[0]
    sample = SampleCache(cfg).get(spec)
    batch, _ = collate([sample], cfg)
    model = BEVFusion(cfg).eval()

    boxes = sample["boxes"]
    # The mandatory set's shape: ahead, inside a 30-degree half-angle cone, within --roi-range metres.
    ahead = boxes[(boxes[:, 0] > 0) & (np.hypot(boxes[:, 0], boxes[:, 1]) < args.roi_range)
                  & (np.abs(np.arctan2(boxes[:, 1], boxes[:, 0])) < np.radians(30))]
    rois = rois_from_boxes(ahead, sample["cam_to_ego"], sample["intrinsic"], sample["image_transform"],
                           (cfg.image_height, cfg.image_width), margin_px=4)
    plans = {"roi_crop": plan_camera_crops(rois, (cfg.image_height, cfg.image_width), cfg.feature_stride, 1),
             "roi_crop_half": plan_camera_crops(rois, (cfg.image_height, cfg.image_width), cfg.feature_stride, 2)}
    print(f"frame: {len(sample['points'])} points (5 sweeps), {len(boxes)} boxes, {len(ahead)} ROI boxes, "
          f"cameras with ROI: {sum(r is not None for r in rois)}/6")
    for name, plan in plans.items():
        print(f"  {name}: crop {plan.shape_hw[1]}x{plan.shape_hw[0]} px of {cfg.image_width}x{cfg.image_height}, "
              f"backbone pixels {plan.area_fraction((cfg.image_height, cfg.image_width)):.2f} of dense")
    res = stage_times(model, batch, plans, args.repeats)
    stages = list(res["dense"])
    print(f"\nper-stage median ms over {args.repeats} interleaved repeats, {args.threads} threads")
    print(f"{'stage':<16}" + "".join(f"{c:>16}" for c in res) + "".join(f"{'ratio ' + c:>22}" for c in plans))
    for s in stages + ["total"]:
        vals = {c: (sum(res[c].values()) if s == "total" else res[c][s]) for c in res}
        print(f"{s:<16}" + "".join(f"{1000 * v:>16.1f}" for v in vals.values())
              + "".join(f"{vals[c] / vals['dense']:>22.2f}" for c in plans))

    # ROI-aware voxelization with the same ROI boxes, rho_out = 0.2
    keep = roi_point_mask(sample["points"], ahead, 0.2, np.random.default_rng(0), margin_m=1.0)
    sparse_points = [batch["points"][0][torch.from_numpy(keep)]]
    t_dense, t_sparse = [], []
    with torch.no_grad():
        for _ in range(args.repeats):
            _timed(lambda: model.lidar_bev(model.pillars(batch["points"])), t_dense)
            _timed(lambda: model.lidar_bev(model.pillars(sparse_points)), t_sparse)
    print(f"\nvoxel_encoder all points {len(keep)}: {1000 * statistics.median(t_dense):.1f} ms; "
          f"ROI rho_out=0.2 ({keep.sum()} points): {1000 * statistics.median(t_sparse):.1f} ms")

    if args.train_steps:
        samples = [sample, sample]
        for kind in ("fusion", "lidar"):
            trainer = Trainer(model_config(kind), lambda i: samples[i], 2, batch_size=2)
            step_times = []
            for _ in range(args.train_steps + 1):
                _timed(trainer.step, step_times)
            print(f"train step ({kind}, batch 2, cached samples): {statistics.median(step_times[1:]):.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
