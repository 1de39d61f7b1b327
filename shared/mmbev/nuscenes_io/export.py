"""A synthetic world written as a nuScenes v1.0 dataset (the export behind `mmbev export` and the scene cache)."""
from __future__ import annotations

from mmbev.nuscenes_io.writer import DEFAULT_JPEG_QUALITY, DEFAULT_VERSION, write_nuscenes


def export_world(scenario: str, seed: int, duration_s, out_dir, jpeg_quality: int = DEFAULT_JPEG_QUALITY,
                 version: str = DEFAULT_VERSION, overwrite: bool = False, sim=None, progress=None):
    """Build mmbev.sim.World(scenario, seed, sim) and write world.stream(duration) as a nuScenes dataset, the
    camera intrinsics scaled to sim's image size. progress: a callable(done_s, total_s) told the sensor time
    written so far (mmbev.core.progress draws the bar)."""
    from mmbev.sim import World  # imported here so the reader/writer never need the world

    world = World(scenario, seed, sim=sim)
    duration = world.duration_s if duration_s is None else float(duration_s)
    if duration <= 0:
        raise ValueError(f"duration must be positive, got {duration}")
    stream = world.stream(duration)
    if progress is not None:
        stream = _reporting(stream, world.start_ns, duration, progress)
    return write_nuscenes(stream, world.rendered_rig(), out_dir, scene=world.scene, version=version,
                          description=f"mmbev synthetic scenario {scenario}, seed {seed}, {duration:g} s",
                          jpeg_quality=jpeg_quality, overwrite=overwrite)


def _reporting(stream, start_ns: int, duration_s: float, progress):
    for msg in stream:
        yield msg
        progress(max(0.0, (msg.stamp_ns - start_ns) / 1e9), duration_s)
