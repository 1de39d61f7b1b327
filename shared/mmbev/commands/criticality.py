"""`mmbev criticality`: how much of a nuScenes-format dataset's ground truth is mandatory under the config's
criticality thresholds, overall and per class, with an overview figure."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mmbev.core.classes import CLASSES
from mmbev.config.schema import ConfigError, CriticalityConfig, load_config
from mmbev.coordinator.criticality import mandatory_fractions
from mmbev.evaluation.dataset import EgoPoseIndex, EvaluationError, load_nuscenes, load_velocity_sidecar, sample_objects

HELP = "mandatory (geometry- or safety-critical) fraction of a dataset's ground truth, overall and per class"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, type=Path, help="nuScenes-format dataroot")
    parser.add_argument("--out", type=Path, help="write the overview figure (PNG) here")
    parser.add_argument("--json", type=Path, help="write the fractions (JSON) here")
    parser.add_argument("--config", type=Path, help="config YAML (default configs/default.yaml + MMBEV_* env)")
    parser.add_argument("--nusc-version", help="version folder under the dataroot (auto-detected when omitted)")


def dataset_criticality(nusc, cfg: CriticalityConfig, velocity_sidecar=None) -> dict:
    """Per-object arrays over every sample: class, ego-frame xy, range, geometry/safety/mandatory flags."""
    ego_index = EgoPoseIndex(nusc)
    names, xy, geometry, safety, unknown_ego = [], [], [], [], 0
    for sample in nusc.sample:
        objs = sample_objects(nusc, sample["token"], ego_index, velocity_sidecar)
        unknown_ego += 0 if objs.ego.velocity_known else 1
        crit = objs.criticality(cfg)
        names.extend(objs.class_names)
        xy.append(objs.centers_ego[:, :2])
        geometry.append(crit.geometry_critical)
        safety.append(crit.safety_critical)
    xy_all = np.concatenate(xy) if xy else np.zeros((0, 2))
    geometry_all = np.concatenate(geometry) if geometry else np.zeros(0, dtype=bool)
    safety_all = np.concatenate(safety) if safety else np.zeros(0, dtype=bool)
    return {"class_names": names, "xy": xy_all, "range_m": np.hypot(xy_all[:, 0], xy_all[:, 1]),
            "geometry_critical": geometry_all, "safety_critical": safety_all,
            "mandatory": geometry_all | safety_all, "samples": len(nusc.sample),
            "samples_without_ego_velocity": unknown_ego}


def summary_of(objects: dict) -> dict:
    fractions = mandatory_fractions(objects["class_names"], objects["mandatory"])
    n = len(objects["class_names"])
    fractions["overall"]["geometry_critical"] = int(objects["geometry_critical"].sum())
    fractions["overall"]["safety_critical"] = int(objects["safety_critical"].sum())
    fractions["overall"]["geometry_fraction"] = objects["geometry_critical"].sum() / n if n else None
    fractions["overall"]["safety_fraction"] = objects["safety_critical"].sum() / n if n else None
    fractions["samples"] = objects["samples"]
    fractions["samples_without_ego_velocity"] = objects["samples_without_ego_velocity"]
    return fractions


def plot_overview(objects: dict, summary: dict, path: Path) -> None:
    """Per-class mandatory fractions, range histogram (mandatory vs optional), BEV scatter (ego frame)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mandatory = objects["mandatory"]
    fig, axes = plt.subplots(1, 3, figsize=(16, 5))
    per_class = summary["per_class"]
    present = [c for c in CLASSES if c in per_class]
    axes[0].bar(range(len(present)), [per_class[c]["fraction"] for c in present], color="tab:red")
    axes[0].set_xticks(range(len(present)), present, rotation=45, ha="right")
    axes[0].set_ylim(0, 1)
    axes[0].set_ylabel("mandatory fraction")
    overall = summary["overall"]
    axes[0].set_title(f"mandatory {overall['mandatory']}/{overall['objects']} objects"
                      + (f" ({100 * overall['fraction']:.1f}%)" if overall["fraction"] is not None else ""))

    ranges = objects["range_m"]
    bins = np.linspace(0, max(10.0, float(ranges.max()) if ranges.size else 10.0), 26)
    axes[1].hist([ranges[mandatory], ranges[~mandatory]], bins=bins, stacked=True,
                 color=["tab:red", "tab:gray"], label=["mandatory", "optional"])
    axes[1].set_xlabel("BEV range from ego (m)")
    axes[1].set_ylabel("objects")
    axes[1].legend()

    xy = objects["xy"]
    axes[2].scatter(xy[~mandatory, 1], xy[~mandatory, 0], s=8, c="tab:gray", label="optional")
    axes[2].scatter(xy[mandatory, 1], xy[mandatory, 0], s=12, c="tab:red", label="mandatory")
    axes[2].scatter([0], [0], marker="^", s=60, c="k", label="ego")
    axes[2].set_xlabel("y (m, left)")
    axes[2].set_ylabel("x (m, forward)")
    axes[2].invert_xaxis()  # left of the ego on the left of the plot
    axes[2].set_aspect("equal", adjustable="datalim")
    axes[2].legend(loc="upper right")
    axes[2].set_title("BEV, ego frame")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _print_summary(summary: dict) -> None:
    overall = summary["overall"]
    frac = overall["fraction"]
    print(f"samples: {summary['samples']}  objects: {overall['objects']}")
    print(f"mandatory: {overall['mandatory']} ({'n/a' if frac is None else f'{100 * frac:.1f}%'})  "
          f"geometry-critical: {overall['geometry_critical']}  safety-critical: {overall['safety_critical']}")
    if summary["samples_without_ego_velocity"]:
        print(f"note: {summary['samples_without_ego_velocity']} sample(s) had fewer than two ego poses within "
              "the fit window; their ego speed was taken as 0")
    for name, entry in summary["per_class"].items():
        print(f"  {name:22s} {entry['mandatory']:6d}/{entry['objects']:<6d} {100 * entry['fraction']:5.1f}%")


def run(args: argparse.Namespace) -> int:
    try:
        cfg = load_config(args.config)
        nusc = load_nuscenes(args.dataset, args.nusc_version)
        objects = dataset_criticality(nusc, cfg.criticality, load_velocity_sidecar(args.dataset))
    except (ConfigError, EvaluationError) as e:
        print(f"mmbev criticality: {e}", file=sys.stderr)
        return 2
    summary = summary_of(objects)
    summary["dataset"] = str(args.dataset)
    summary["criticality_config"] = cfg.criticality.model_dump()
    _print_summary(summary)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2, default=float))
        print(f"wrote {args.json}")
    if args.out:
        plot_overview(objects, summary, args.out)
        print(f"wrote {args.out}")
    return 0
