"""mmbev: real-time LiDAR + surround-camera BEV detection over Zenoh.

Each subcommand lives in the module that owns it (HELP, add_arguments(parser), run(args) -> exit code); only the
chosen one is imported, so `mmbev eval` does not pay for torch and a broken optional module breaks only itself.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# A service process computes on one thread (detector.threads for torch): numpy's BLAS pool would add a worker per
# core that spin-waits after every call — on a 2-core machine running nine processes that is CPU taken from the
# others, and under the mandatory lane's SCHED_FIFO a spinning pool thread starved the full frame (the lane
# process measured 112% CPU for ~55% of compute). Set before numpy is first imported; the environment still wins.
if sys.argv[1:2] == ["service"]:
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

# subcommand -> (module, one-line help)
SUBCOMMANDS = {
    "sim": ("mmbev.commands.sim", "run the synthetic world: previews, throughput benchmark"),
    "export": ("mmbev.commands.export", "write a synthetic scene as a nuScenes v1.0 dataset"),
    "criticality": ("mmbev.commands.criticality", "mandatory / optional fractions of a dataset, with a figure"),
    "eval": ("mmbev.commands.eval", "score detections: nuScenes mAP/NDS and criticality-bucketed recall"),
    "up": ("mmbev.commands.up", "start the whole mesh locally, supervised; results and frame records out"),
    "service": ("mmbev.commands.service", "run one service process"),
    "demo": ("mmbev.commands.demo", "a 30 s synthetic scene through the whole mesh: latency, recall, memory summary"),
    "train": ("mmbev.training.train", "train the fusion or LiDAR-only detector on sim worlds or nuScenes (resumable)"),
    "bench": ("mmbev.commands.bench", "all nine configurations side by side: latency, recall by criticality, e2e mesh"),
    "config": ("mmbev.commands.config", "the configuration schema: effective config, default.yaml, README table, drift check"),
    "onnx": ("mmbev.commands.onnx", "export the detector to ONNX, check and time it against PyTorch, TensorRT builds"),
    "faults": ("mmbev.commands.faults", "the fault suite: kill, stop and restart every process of a running mesh in turn"),
    "soak": ("mmbev.commands.soak", "the mesh on a looping scene for N minutes: memory, latency, errors over time"),
    "status": ("mmbev.commands.status", "list the services alive on the Zenoh network and their counters"),
    "record": ("mmbev.commands.record", "record a running mesh into an MCAP file (Foxglove channels + raw messages)"),
    "view": ("mmbev.commands.view", "show a running mesh live in Foxglove (WebSocket server, ws://127.0.0.1:8765)"),
    "replay": ("mmbev.commands.replay", "replay an MCAP recording through the mesh (mmbev up --source mcap:FILE)"),
    "mcap": ("mmbev.commands.mcap", "convert a nuScenes dataset (real or exported) into an MCAP file for Foxglove"),
}


def _top_parser() -> argparse.ArgumentParser:
    lines = "\n".join(f"  {name:<12} {help_}" for name, (_, help_) in SUBCOMMANDS.items())
    return argparse.ArgumentParser(
        prog="mmbev", description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
        usage="mmbev [--version] COMMAND [ARGS]", epilog=f"commands:\n{lines}\n\n'mmbev COMMAND --help' for details")


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        _top_parser().print_help()
        return 0 if argv else 2
    if argv[0] == "--version":
        from mmbev import __version__
        print(__version__)
        return 0
    name = argv[0]
    if name not in SUBCOMMANDS:
        _top_parser().print_usage(sys.stderr)
        print(f"mmbev: unknown command {name!r}; choose from {', '.join(SUBCOMMANDS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(SUBCOMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"mmbev {name}", description=module.HELP)
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    return int(module.run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
