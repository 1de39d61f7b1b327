"""A synthetic world written as a nuScenes v1.0 dataset (the export behind `mmbev export` and the scene cache)."""
from __future__ import annotations

from mmbev.nuscenes_io.writer import DEFAULT_JPEG_QUALITY, DEFAULT_VERSION, write_nuscenes


def export_world(scenario: str, seed: int, duration_s, out_dir, jpeg_quality: int = DEFAULT_JPEG_QUALITY,
                 version: str = DEFAULT_VERSION, overwrite: bool = False):
    """Build mmbev.sim.World(scenario, seed) and write world.stream(duration) as a nuScenes dataset."""
    from mmbev.sim import World  # imported here so the reader/writer never need the world

    world = World(scenario, seed)
    duration = world.duration_s if duration_s is None else float(duration_s)
    if duration <= 0:
        raise ValueError(f"duration must be positive, got {duration}")
    return write_nuscenes(world.stream(duration), world.rig, out_dir, scene=world.scene, version=version,
                          description=f"mmbev synthetic scenario {scenario}, seed {seed}, {duration:g} s",
                          jpeg_quality=jpeg_quality, overwrite=overwrite)
