"""`mmbev mcap`: a nuScenes-format dataset (real, or one `mmbev export` wrote) as an MCAP file for Foxglove."""
from __future__ import annotations

import json
import sys

HELP = "convert a nuScenes dataset (real or exported) into an MCAP file: Foxglove channels and raw messages"


def add_arguments(p) -> None:
    p.add_argument("--dataset", required=True, help="the dataset folder (holds v1.0-*/ and samples/)")
    p.add_argument("--out", required=True, help="the MCAP file to write (replaced if it exists)")
    p.add_argument("--scene", default=None, help="one scene by name (default: every scene, in order)")
    p.add_argument("--config", default=None, help="config YAML (the criticality thresholds boxes are coloured by)")


def run(args) -> int:
    from mmbev.config.schema import load_config
    from mmbev.nuscenes_io.reader import DatasetError
    from mmbev.record.dataset import convert_dataset
    cfg = load_config(args.config)
    try:
        summary = convert_dataset(args.dataset, args.out, cfg.criticality, args.scene)
    except DatasetError as err:
        print(f"mmbev mcap: {err}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=2))
    return 0
