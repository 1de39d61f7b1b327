"""`mmbev export`: render a synthetic-world scenario and write it as a nuScenes v1.0 dataset."""
from __future__ import annotations

import argparse
import time

from mmbev.nuscenes_io.export import export_world
from mmbev.nuscenes_io.writer import DEFAULT_JPEG_QUALITY, DEFAULT_VERSION

HELP = "render a synthetic scenario and write it as a nuScenes v1.0 dataset (loadable by nuscenes-devkit)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, help="scenario name (configs/scenarios/<name>.yaml)")
    parser.add_argument("--seed", type=int, required=True, help="world seed")
    parser.add_argument("--duration", type=float, default=None,
                        help="seconds to render (default: the scenario's own duration)")
    parser.add_argument("--out", required=True, help="dataset root to write (the nuScenes 'dataroot')")
    parser.add_argument("--jpeg-quality", type=int, default=DEFAULT_JPEG_QUALITY, help="camera JPEG quality 1..100")
    parser.add_argument("--nusc-version", dest="dataset_version", default=DEFAULT_VERSION,
                        help="nuScenes version folder name (default %(default)s; evaluate with eval_set='mmbev')")
    parser.add_argument("--force", action="store_true", help="replace a dataset of this version already in --out")


def run(args: argparse.Namespace) -> int:
    from mmbev.config.schema import load_config
    from mmbev.core.progress import Progress
    started = time.perf_counter()
    try:
        with Progress(f"export {args.scenario} seed {args.seed}", total=args.duration, unit="s") as bar:
            summary = export_world(args.scenario, args.seed, args.duration, args.out, args.jpeg_quality,
                                   args.dataset_version, args.force, sim=load_config().sim,
                                   progress=lambda done, total: (bar.set_total(total), bar.update_to(min(done, total))))
    except (ValueError, FileExistsError) as e:
        print(f"mmbev export: {e}")
        return 2
    took = time.perf_counter() - started
    print(f"wrote {summary.out_dir} ({summary.version}, scene {summary.scene}, eval split '{summary.eval_split}'): "
          f"{summary.samples} samples, {summary.sample_data} sample_data ({summary.keyframe_sample_data} keyframes), "
          f"{summary.annotations} annotations of {summary.instances} instances, "
          f"{summary.bytes_written / 1e6:.1f} MB in {took:.1f} s")
    return 0
