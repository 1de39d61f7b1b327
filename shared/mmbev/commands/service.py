"""`mmbev service NAME`: run one service process (services/<NAME>/main.py)."""
from __future__ import annotations

import faulthandler
import importlib
import sys

from mmbev.mesh.processes import PROCESSES

HELP = "run one service process: control, ingest, sync, camera_encoder, lidar_encoder, fusion_head, coordinator"
# the services stand above the library (mmbev.LAYERS): the command line is what imports one, by its process name
SERVICE_MODULES = {p.name: f"services.{p.name}.main" for p in PROCESSES}


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="name", metavar="NAME", required=True)
    for name, module_name in SERVICE_MODULES.items():
        module = importlib.import_module(module_name)
        sp = sub.add_parser(name, help=(module.__doc__ or "").split("\n")[0])
        module.add_arguments(sp)


def run(args) -> int:
    from mmbev.mesh import counters, detectors, servicekit
    from mmbev.config.schema import ConfigError
    servicekit.setup_logging(args.name)
    from mmbev.mesh.supervisor import STACK_SIGNAL
    faulthandler.register(STACK_SIGNAL, all_threads=True)  # a service that ignores SIGTERM: where it hangs
    module = importlib.import_module(SERVICE_MODULES[args.name])
    try:
        cfg = servicekit.service_config(args)
        if getattr(args, "standby", False) and not detectors.standby(args.name, cfg):
            return 0  # a spare told to stop before it was needed
        counters.start_metrics(args.name, cfg)
        return int(module.main(args) or 0)
    except ConfigError as e:
        print(f"mmbev service {args.name}: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0
