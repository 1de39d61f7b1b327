"""Data sources for the ingest service: the synthetic world, any nuScenes-format dataset on disk, or an MCAP
recording of a run (mcap:RUN.mcap, mcap_source.McapSource: the recorded sensor messages, stamps kept).

A sim source whose scene (scenario, seed, duration, live image size) is in the cache replays the cached export
through NuScenesReader; one that is not streams from the world as it renders (live_world.LiveWorld) and leaves the
export in the cache for the next run. Either way a live run and `mmbev eval` agree on sample tokens.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import cv2
import numpy as np

from mmbev.core.sensors import LidarSweep, Rig
from mmbev.nuscenes_io.reader import NuScenesReader

log = logging.getLogger("mmbev.ingest")


@dataclass
class Source:
    kind: str  # "sim" | "nuscenes"
    rig: Rig
    dataroot: Path  # the export (a sim source streaming its first run: where the cache will hold it)
    scene: Optional[str]  # None: every scene of the dataset, in order
    description: str
    reader: Optional[NuScenesReader] = None  # None while a sim scene is not cached yet
    world: object = field(default=None, repr=False)  # live_world.LiveWorld of a sim scene not cached yet

    @property
    def streaming(self) -> bool:
        return self.reader is None

    def messages(self, decode_images: bool = False) -> Iterator[tuple]:
        """One pass: (message, extra) in stamp order; extra holds a keyframe sweep's sample_token. A streamed
        pass that completes leaves the export in the cache, and the next pass replays it."""
        if self.reader is None and self.dataroot.is_dir():
            self._open_reader()
        if self.reader is None:
            for msg, extra in self.world.stream():
                if decode_images and getattr(msg, "jpeg", None) is not None and msg.image is None:
                    msg.image = cv2.imdecode(np.frombuffer(msg.jpeg, np.uint8), cv2.IMREAD_COLOR)
                yield msg, extra
            return
        scenes = [self.scene] if self.scene else self.reader.scenes
        for scene in scenes:
            tokens = self.reader.sample_tokens(scene)
            for msg in self.reader.stream(scene, decode_images=decode_images):
                extra = {}
                if isinstance(msg, LidarSweep) and msg.is_key_frame and msg.sample_index is not None \
                        and msg.sample_index < len(tokens):
                    extra["sample_token"] = tokens[msg.sample_index]
                yield msg, extra

    def _open_reader(self) -> None:
        self.reader = NuScenesReader(self.dataroot)
        self.scene = self.reader.scenes[0]
        if self.world is not None:
            self.world.close()
            self.world = None

    def start(self) -> None:
        """Log what is played and start rendering now (a sim scene not cached yet): the first messages are then
        ready when asked."""
        log.info("source %s", self.description)
        if self.world is not None:
            self.world.start()

    def close(self) -> None:
        if self.world is not None:
            self.world.close()
            self.world = None


def parse_source(spec: str) -> tuple[str, str]:
    kind, sep, arg = spec.partition(":")
    if not sep or kind not in ("sim", "nuscenes", "mcap") or not arg:
        raise ValueError(f"source must be sim:SCENARIO, nuscenes:DIR or mcap:FILE.mcap, got {spec!r}")
    return kind, arg


def check_source(spec: str) -> None:
    """ValueError when the source does not exist (an unknown scenario, a missing folder), without opening it (a
    recording is read through once: one without LiDAR or calibration is refused here)."""
    kind, arg = parse_source(spec)
    if kind == "sim":
        from mmbev.sim.scenario import list_scenarios
        if arg not in list_scenarios():
            raise ValueError(f"unknown scenario {arg!r}; scenarios: {', '.join(list_scenarios())}")
    elif kind == "mcap":
        if not Path(arg).is_file():
            raise ValueError(f"recording {arg} does not exist")
        from mmbev.stages.ingest.mcap_source import McapSource
        McapSource(arg)  # reads it through: no LiDAR or no calibration is a ValueError now, not in ingest
    elif not Path(arg).is_dir():
        raise ValueError(f"nuScenes dataset folder {arg} does not exist")


def open_source(spec: str, seed: int, duration_s: float, cache_dir: str, sim=None, stream: bool = False) -> Source:
    """duration_s <= 0: the whole scenario (sim: its default duration) or dataset. sim: the SimConfig (default:
    the schema's); a sim source renders at its live size (sim.live()). stream=False renders an uncached scene
    into the cache first (with progress), stream=True returns at once and renders as the source is read."""
    check_source(spec)
    kind, arg = parse_source(spec)
    if kind == "sim":
        from mmbev.config.schema import SimConfig
        from mmbev.nuscenes_io.cache import cache_path, cached_export
        from mmbev.sim import World
        live = (sim or SimConfig()).live()
        if duration_s <= 0:
            duration_s = World(arg, seed).duration_s
        desc = f"sim:{arg} seed {seed}, {duration_s:g} s, {live.image_width}x{live.image_height}"
        final = cache_path(arg, seed, duration_s, cache_dir, live)
        if not final.is_dir() and stream:
            from mmbev.stages.ingest.live_world import LiveWorld
            world = LiveWorld(arg, seed, duration_s, live, workers=live.render_workers, ahead_s=live.render_ahead_s,
                              cache_final=final, nice=live.render_nice)
            return Source("sim", world.rig, final, world.scene, desc + " (rendering as it plays)", world=world)
        root = cached_export(arg, seed, duration_s, cache_dir, sim=live)
        reader = NuScenesReader(root)
        return Source("sim", reader.rig, root, reader.scenes[0], desc + " (cached)", reader=reader)
    if kind == "mcap":  # a recording: its own stamps and rig (duration_s cuts it in Replay)
        from mmbev.stages.ingest.mcap_source import McapSource
        return McapSource(arg)
    root = Path(arg)
    reader = NuScenesReader(root)
    return Source("nuscenes", reader.rig, root, None, f"nuscenes:{root} ({len(reader.scenes)} scenes)", reader=reader)
