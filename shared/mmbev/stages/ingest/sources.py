"""Data sources for the ingest service: the synthetic world (rendered once into a cached nuScenes export, so the
services never wait on rendering) or any nuScenes-format dataset on disk. Both replay through NuScenesReader, so
a live run and `mmbev eval` agree on sample tokens.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mmbev.nuscenes_io.reader import NuScenesReader


@dataclass
class Source:
    kind: str  # "sim" | "nuscenes"
    reader: NuScenesReader
    dataroot: Path
    scene: str | None  # None: every scene of the dataset, in order
    description: str


def parse_source(spec: str) -> tuple[str, str]:
    kind, sep, arg = spec.partition(":")
    if not sep or kind not in ("sim", "nuscenes") or not arg:
        raise ValueError(f"source must be sim:SCENARIO or nuscenes:DIR, got {spec!r}")
    return kind, arg


def open_source(spec: str, seed: int, duration_s: float, cache_dir: str) -> Source:
    """duration_s <= 0: the whole scenario (sim: its default duration) or dataset."""
    kind, arg = parse_source(spec)
    if kind == "sim":
        from mmbev.nuscenes_io.cache import cached_export
        from mmbev.sim import World, list_scenarios
        if arg not in list_scenarios():
            raise ValueError(f"unknown scenario {arg!r}; scenarios: {', '.join(list_scenarios())}")
        if duration_s <= 0:
            duration_s = World(arg, seed).duration_s
        root = cached_export(arg, seed, duration_s, cache_dir)
        reader = NuScenesReader(root)
        return Source("sim", reader, root, reader.scenes[0], f"sim:{arg} seed {seed}, {duration_s:g} s")
    root = Path(arg)
    if not root.is_dir():
        raise ValueError(f"nuScenes dataset folder {root} does not exist")
    reader = NuScenesReader(root)
    return Source("nuscenes", reader, root, None, f"nuscenes:{root} ({len(reader.scenes)} scenes)")
