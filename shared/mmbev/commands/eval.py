"""`mmbev eval`: nuScenes mAP / NDS (official devkit) and criticality-bucketed recall of a results file; with
--tracking, the devkit's tracking metrics (AMOTA, AMOTP, MOTA, ID switches, per class) of a tracking-results file."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from mmbev.config.schema import ConfigError, load_config
from mmbev.coordinator.criticality import BUCKETS
from mmbev.evaluation.dataset import EvaluationError
from mmbev.evaluation.nuscenes import evaluate

HELP = ("nuScenes mAP/NDS (devkit) and criticality-bucketed recall of a detection-results JSON; --tracking: the "
        "devkit's AMOTA/AMOTP/MOTA/ID switches of a tracking-results JSON")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, type=Path, help="nuScenes-format dataroot (ground truth)")
    parser.add_argument("--results", type=Path,
                        help="nuScenes detection-results JSON (with --tracking: tracking-results JSON)")
    parser.add_argument("--tracking", action="store_true",
                        help="score a nuScenes tracking-results JSON (mmbev up --tracking-results, python -m "
                             "mmbev.training.evaluate --tracking) with the devkit's tracking eval (tracking_nips_2019)")
    parser.add_argument("--write-gt-results", type=Path, metavar="FILE",
                        help="write the dataset's ground truth as a results file here and score that (self-check; "
                             "with --tracking: perfect tracks, tracking_id = instance token)")
    parser.add_argument("--out", type=Path, help="write the metrics (JSON) here")
    parser.add_argument("--eval-set", help="split: a nuScenes split (mini_train, mini_val, val, ...) or one from "
                                           "<version>/splits.json (default: mini_val / val / test by version)")
    parser.add_argument("--config", type=Path, help="config YAML (default configs/default.yaml + MMBEV_* env)")
    parser.add_argument("--nusc-version", help="version folder under the dataroot (auto-detected when omitted)")


def _fmt(value) -> str:
    return "n/a" if value is None else f"{value:.4f}"


def print_report(report: dict) -> None:
    nus = report["nuscenes"]
    print(f"dataset {report['dataset']} ({report['version']}), split {report['eval_set']}: "
          f"{report['samples']} samples")
    print(f"mAP: {_fmt(nus['mAP'])}  NDS: {_fmt(nus['NDS'])}")
    print("  " + "  ".join(f"{k}: {_fmt(v)}" for k, v in nus["tp_errors"].items()))
    print(f"  {'class':22s} {'AP':>6s} " + " ".join(f"{k[:3].upper():>6s}" for k in
                                                     ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err")))
    for name, ap in nus["per_class_ap"].items():
        tp = nus["per_class_tp_errors"][name]
        errs = " ".join(f"{'n/a' if tp[k] is None else f'{tp[k]:.3f}':>6s}"
                        for k in ("trans_err", "scale_err", "orient_err", "vel_err", "attr_err"))
        print(f"  {name:22s} {ap:6.3f} {errs}")
    recall = report["criticality_recall"]
    print(f"criticality-bucketed recall (same class, BEV centre <= {recall['match_distance_m']} m, "
          f"GT within {recall['max_range_m']} m):")
    for bucket in BUCKETS:
        entry = recall["buckets"][bucket]
        print(f"  {bucket:18s} {_fmt(entry['recall']):>7s}  ({entry['matched']}/{entry['objects']})")
    if report["results_samples_outside_split"]:
        print(f"note: {report['results_samples_outside_split']} results sample(s) outside the split were ignored")


def print_tracking_report(report: dict) -> None:
    trk = report["tracking"]
    o = trk["overall"]
    print(f"dataset {report['dataset']} ({report['version']}), split {report['eval_set']}: "
          f"{report['samples']} samples in {report['scenes']} scene(s), devkit {report['tracking_config']}")
    print(f"AMOTA: {_fmt(o['amota'])}  AMOTP: {_fmt(o['amotp'])} m  MOTA: {_fmt(o['mota'])}  MOTP: {_fmt(o['motp'])} m"
          f"  recall: {_fmt(o['recall'])}  ID switches: {_count(o['ids'])}  fragmentations: {_count(o['frag'])}")
    print(f"  {'class':12s} {'GT':>6s} {'AMOTA':>7s} {'AMOTP':>7s} {'MOTA':>7s} {'recall':>7s} {'IDS':>5s} {'TP':>6s} "
          f"{'FP':>6s} {'FN':>6s}")
    for name, m in trk["per_class"].items():
        if not m.get("gt"):
            continue  # a class without ground truth has no tracking metrics (the devkit's NaN)
        print(f"  {name:12s} {_count(m['gt']):>6s} {_fmt(m['amota']):>7s} {_fmt(m['amotp']):>7s} {_fmt(m['mota']):>7s} "
              f"{_fmt(m['recall']):>7s} {_count(m['ids']):>5s} {_count(m['tp']):>6s} {_count(m['fp']):>6s} "
              f"{_count(m['fn']):>6s}")
    if report["results_samples_outside_split"]:
        print(f"note: {report['results_samples_outside_split']} results sample(s) outside the split were ignored")


def _count(value) -> str:
    return "n/a" if value is None else f"{value:.0f}"


def run_tracking(args: argparse.Namespace) -> int:
    from mmbev.evaluation.tracking import evaluate_tracking, ground_truth_tracking_results
    try:
        if args.write_gt_results:
            _write_ground_truth(args, ground_truth_tracking_results, "tracking results")
        if args.results is None:
            raise EvaluationError("pass --results FILE (or --write-gt-results FILE for the self-check)")
        started = time.monotonic()
        report = evaluate_tracking(args.dataset, args.results, eval_set=args.eval_set, version=args.nusc_version,
                                   progress=lambda k, n, what: print(
                                       f"mmbev eval --tracking [{k}/{n}] +{time.monotonic() - started:.1f} s: {what}",
                                       file=sys.stderr, flush=True))
    except EvaluationError as e:
        print(f"mmbev eval: {e}", file=sys.stderr)
        return 2
    print_tracking_report(report)
    _write_report(args, report)
    return 0


def run(args: argparse.Namespace) -> int:
    if args.tracking:
        return run_tracking(args)
    try:
        cfg = load_config(args.config)
        if args.write_gt_results:
            from mmbev.evaluation.nuscenes import ground_truth_results
            _write_ground_truth(args, ground_truth_results, "results")
        if args.results is None:
            raise EvaluationError("pass --results FILE (or --write-gt-results FILE for the self-check)")
        started = time.monotonic()
        report = evaluate(args.dataset, args.results, cfg, eval_set=args.eval_set, version=args.nusc_version,
                          progress=lambda k, n, what: print(f"mmbev eval [{k}/{n}] +{time.monotonic() - started:.1f} s:"
                                                            f" {what}", file=sys.stderr, flush=True))
    except (ConfigError, EvaluationError) as e:
        print(f"mmbev eval: {e}", file=sys.stderr)
        return 2
    print_report(report)
    _write_report(args, report)
    return 0


def _write_ground_truth(args, document_of, what: str) -> None:
    """--write-gt-results: the split's ground truth as a results document (the metrics' self-check), then scored."""
    from mmbev.evaluation.dataset import load_split
    nusc, split, tokens = load_split(args.dataset, args.nusc_version, args.eval_set)
    args.write_gt_results.parent.mkdir(parents=True, exist_ok=True)
    args.write_gt_results.write_text(json.dumps(document_of(nusc, tokens)))
    print(f"wrote the ground truth of split {split} as {what}: {args.write_gt_results}")
    args.results = args.results or args.write_gt_results


def _write_report(args, report: dict) -> None:
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=2))
        print(f"wrote {args.out}")
