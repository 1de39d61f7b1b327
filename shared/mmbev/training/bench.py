"""Per-stage CPU latency of the detector on one frame, dense vs ROI crop vs ROI crop at half resolution, measured
side by side in one run (same process, same sample, interleaved repeats, median of each).

    python -m mmbev.training.bench --threads 2 --repeats 5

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

from mmbev.model.bevfusion import BEVFusion
from mmbev.training.data import SampleCache, collate, training_specs
from mmbev.coordinator.crops import plan_camera_crops
from mmbev.model.sparse import rois_from_boxes, roi_point_mask
from mmbev.model.targets import decode
from mmbev.training.train import Trainer, model_config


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


@torch.no_grad()
def lidar_pillar_profile(model: BEVFusion, points: np.ndarray, roi_sets: dict, rho_outs, repeats: int,
                         seed: int = 0) -> list[dict]:
    """LiDAR-stage latency against pillar count: for every ROI set x rho_out, the points kept by
    sparse.roi_point_mask, their pillar count (the encoder's own voxelize), and the median seconds of the
    pillar encoder alone (voxelize + PFN + scatter) and of the whole LiDAR stage (+ the dense LiDAR BEV block)."""
    rows = []
    all_points = torch.from_numpy(points).float()
    for roi_name, boxes in roi_sets.items():
        for rho in rho_outs:
            keep = roi_point_mask(points, boxes, rho, np.random.default_rng(seed), margin_m=1.0)
            pts = [all_points[torch.from_numpy(keep)]]
            pillars = int(len(model.pillars.voxelize(pts)[2]))
            t_enc, t_stage = [], []
            for r in range(repeats + 1):
                a, b = [], []
                _timed(lambda: model.pillars(pts), a)
                _timed(lambda: model.lidar_bev(model.pillars(pts)), b)
                if r:  # the first round warms up
                    t_enc += a
                    t_stage += b
            rows.append({"roi": roi_name, "rho_out": rho, "points": int(keep.sum()), "pillars": pillars,
                         "pillar_encoder_s": statistics.median(t_enc), "lidar_stage_s": statistics.median(t_stage)})
    return rows


def linear_fit(x, y) -> tuple[float, float, float]:
    """Least-squares line y = a x + b and its R^2."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    a, b = np.polyfit(x, y, 1)
    ss_res = float(((y - (a * x + b)) ** 2).sum())
    ss_tot = float(((y - y.mean()) ** 2).sum())
    return float(a), float(b), (1.0 - ss_res / ss_tot) if ss_tot > 0 else float("nan")


def plot_pillar_profile(rows: list[dict], path) -> dict:
    """Scatter + fitted lines of both timings against the non-empty pillar count (left) and against the number of
    points voxelized (right; dynamic voxelization has no per-pillar point cap, so its work is per point), written to
    path (PNG). Returns the fits, keyed "<timing>_vs_<pillars|points>"."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fits = {}
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, xkey, xlabel, unit in ((axes[0], "pillars", "non-empty pillars", 1000),
                                   (axes[1], "points", "points voxelized (ROI-kept)", 100000)):
        x = np.array([r[xkey] for r in rows], float)
        for key, label, color in (("lidar_stage_s", "LiDAR stage (voxelize + PFN + scatter + BEV block)", "C0"),
                                  ("pillar_encoder_s", "pillar encoder only (voxelize + PFN + scatter)", "C1")):
            y = np.array([r[key] for r in rows], float) * 1000
            a, b, r2 = linear_fit(x, y)
            fits[f"{key}_vs_{xkey}"] = {f"ms_per_{unit}_{xkey}": unit * a, "intercept_ms": b, "r2": r2}
            ax.scatter(x, y, s=14, color=color, label=label)
            xs = np.linspace(0, x.max() * 1.02, 50)
            ax.plot(xs, a * xs + b, color=color, lw=1,
                    label=f"fit {unit * a:.2f} ms per {unit:g} {xkey} + {b:.1f} ms, R²={r2:.3f}")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("latency (ms, median)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle("LiDAR-stage latency (vary the ROI set and rho_out)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return fits


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mmbev.training.bench", description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--roi-range", type=float, default=25.0)
    p.add_argument("--train-steps", type=int, default=3)
    p.add_argument("--weights", choices=("shipped", "random"), default="shipped",
                   help="time the shipped fusion weights (decode sees real detections) or a fresh model")
    p.add_argument("--pillar-plot", default="", help="also profile LiDAR latency vs pillar count; PNG path")
    p.add_argument("--json", default="", help="write every measured number to this JSON file")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = model_config("fusion")
    spec = training_specs(["urban"], [1000], 1, 10)[0]
    sample = SampleCache(cfg).get(spec)
    batch, _ = collate([sample], cfg)
    if args.weights == "shipped":
        from mmbev.model.weights import load_weights

        model, cfg = load_weights("fusion")
    else:
        model = BEVFusion(cfg).eval()
    record = {"threads": args.threads, "repeats": args.repeats, "weights": args.weights}

    boxes = sample["boxes"]
    # The mandatory set's shape: ahead, inside a 30-degree half-angle cone, within --roi-range metres.
    ahead = boxes[(boxes[:, 0] > 0) & (np.hypot(boxes[:, 0], boxes[:, 1]) < args.roi_range)
                  & (np.abs(np.arctan2(boxes[:, 1], boxes[:, 0])) < np.radians(30))]
    rois = rois_from_boxes(ahead, sample["cam_to_ego"], sample["intrinsic"], sample["image_transform"],
                           (cfg.image_height, cfg.image_width), margin_px=4)
    plans = {"roi_crop": plan_camera_crops(rois, (cfg.image_height, cfg.image_width), cfg.feature_stride, 1),
             "roi_crop_half": plan_camera_crops(rois, (cfg.image_height, cfg.image_width), cfg.feature_stride, 2)}
    print(f"frame: {len(sample['points'])} points (10 sweeps), {len(boxes)} boxes, {len(ahead)} ROI boxes, "
          f"cameras with ROI: {sum(r is not None for r in rois)}/6")
    for name, plan in plans.items():
        print(f"  {name}: crop {plan.shape_hw[1]}x{plan.shape_hw[0]} px of {cfg.image_width}x{cfg.image_height}, "
              f"backbone pixels {plan.area_fraction((cfg.image_height, cfg.image_width)):.2f} of dense")
    res = stage_times(model, batch, plans, args.repeats)
    record["stage_s"] = res
    record["backbone_pixel_fraction"] = {n: pl.area_fraction((cfg.image_height, cfg.image_width))
                                         for n, pl in plans.items()}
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

    if args.pillar_plot:
        all_boxes = sample["boxes"]
        roi_sets = {"none": all_boxes[:0], "ahead<15m": ahead[np.hypot(ahead[:, 0], ahead[:, 1]) < 15],
                    f"ahead<{args.roi_range:g}m": ahead,
                    "all<30m": all_boxes[np.hypot(all_boxes[:, 0], all_boxes[:, 1]) < 30], "all": all_boxes}
        rows = lidar_pillar_profile(model, sample["points"], roi_sets, (0.0, 0.05, 0.1, 0.2, 0.4, 0.7, 1.0),
                                    max(3, args.repeats))
        fits = plot_pillar_profile(rows, args.pillar_plot)
        record["pillar_profile"] = rows
        record["pillar_fits"] = fits
        print(f"\nLiDAR latency vs pillars ({len(rows)} points, {min(r['pillars'] for r in rows)}..{max(r['pillars'] for r in rows)} pillars):")
        for r in rows:
            print(f"  {r['roi']:>12} rho_out={r['rho_out']:<4} points={r['points']:>7} pillars={r['pillars']:>6} "
                  f"encoder={1000 * r['pillar_encoder_s']:6.1f} ms  stage={1000 * r['lidar_stage_s']:6.1f} ms")
        for k, f in fits.items():
            slope = next((f"{v:.2f} {n.replace('_', ' ')}" for n, v in f.items() if n.startswith("ms_per")), "")
            print(f"  fit {k}: {slope} + {f['intercept_ms']:.1f} ms, R^2 = {f['r2']:.4f}  -> {args.pillar_plot}")

    if args.train_steps:
        samples = [sample, sample]
        for kind in ("fusion", "lidar"):
            trainer = Trainer(model_config(kind), lambda i: samples[i], 2, batch_size=2)
            step_times = []
            for _ in range(args.train_steps + 1):
                _timed(trainer.step, step_times)
            print(f"train step ({kind}, batch 2, cached samples): {statistics.median(step_times[1:]):.2f} s")
            record[f"train_step_s_{kind}"] = statistics.median(step_times[1:])
    if args.json:
        import json

        with open(args.json, "w") as f:
            json.dump(record, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
