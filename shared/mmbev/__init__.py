"""mm-bev: real-time LiDAR + surround-camera BEV detection, computing where and when it matters.

The package is the library every service imports. Its packages are layered in the order the data flows, from the
shared vocabulary up to the command line; a module may import its own package and the layers below it, never one
above, at module level or inside a function (tests/unit/test_layout.py reads LAYERS and checks every file).
"""
__version__ = "0.1.0"

# (layer, what it holds), bottom first. "services" is the top-level services/ package (one loop per process), which
# stands above the library's processing layers; only the command line (commands, cli) starts one.
LAYERS = (
    ("core", "classes, sensor messages and the rig, geometry (frames, ego motion, the BEV grid), tokens, health"),
    ("config", "the one parameter schema, its versioned store, the live view"),
    ("transport", "the topic table, the wire format, the Zenoh runtime (its only importer), raw MCAP channels"),
    ("coordinator", "criticality, temporal ROIs, camera crops, the budget planner and keyframes, the plan"),
    ("sim", "the synthetic world, its scenarios and threats"),
    ("nuscenes_io", "nuScenes-format dataset reading and writing, the world's export and scene cache"),
    ("model", "the BEVFusion-style network and its inference (Detector, SparseDecoder, backends, weights)"),
    ("stages", "each pipeline process's pure step: ingest, sync, lidar, camera, fusion, the mandatory lane"),
    ("evaluation", "nuScenes metrics and criticality-bucketed recall, live scoring, tracking metrics, misses"),
    ("mesh", "the process table, supervisor, service shell and its metrics, wire decoders, faults, soak"),
    ("record", "Foxglove forms, the MCAP recorder, the live recorder and viewer, renders"),
    ("control", "the control plane's HTTP API (FastAPI routers over the config store and a view of the mesh)"),
    ("training", "training, offline evaluation and the network's benchmark"),
    ("services", "services/<process>/main.py: each process's loop, wired to Zenoh"),
    ("commands", "one module per `mmbev` subcommand"),
    ("cli", "the `mmbev` entry point"),
)
