"""Keep what the world rendered as a nuScenes export, keyed by what it was rendered from.

The live source streams a scene it has not rendered before (mmbev.stages.ingest.live_world) and leaves its export
here; later runs replay the export. The key holds the scenario, seed, duration, camera image size and a code
version: a hash of the world's source (mmbev/sim/*.py), the scenario file, the rig file and the writer, so a change
to any of them renders afresh instead of replaying a stale world.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Optional, Union

from mmbev.core.sensors import CONFIG_DIR, DEFAULT_RIG
from mmbev.nuscenes_io.writer import DEFAULT_JPEG_QUALITY

SIM_DIR = Path(__file__).resolve().parents[1] / "sim"
WRITER_FILE = Path(__file__).resolve().with_name("writer.py")
SCENARIO_DIR = CONFIG_DIR / "scenarios"


def code_version(scenario: str) -> str:
    """12 hex chars over the bytes (and names) of every file the export depends on."""
    scenario_file = SCENARIO_DIR / f"{scenario}.yaml"
    if not scenario_file.is_file():
        raise ValueError(f"unknown scenario {scenario!r}: {scenario_file} does not exist")
    files = sorted(SIM_DIR.glob("*.py")) + [scenario_file, DEFAULT_RIG, WRITER_FILE]
    digest = hashlib.sha256()
    for f in files:
        digest.update(f.name.encode() + b"\0" + f.read_bytes() + b"\0")
    return digest.hexdigest()[:12]


def cache_key(scenario: str, seed: int, duration_s: float, size: Optional[tuple[int, int]] = None) -> str:
    """size: the camera image (width, height); None or nuScenes' 1600x900 leave it out of the key."""
    tag = "" if size is None or tuple(size) == (1600, 900) else f"-{int(size[0])}x{int(size[1])}"
    return f"{scenario}-{int(seed)}-{float(duration_s):g}{tag}-{code_version(scenario)}"


# SimConfig fields that change what the world renders besides the image size (the key's own field)
_SENSOR_FIELDS = ("lidar_hz", "camera_hz", "ego_hz", "keyframe_hz", "clock_jitter_ms", "camera_dropout", "lidar_dropout")


def cache_path(scenario: str, seed: int, duration_s: float, cache_dir: Union[str, Path], sim=None) -> Path:
    """Where the export of (scenario, seed, duration_s) at sim's image size lives (whether or not it exists).
    Sensor timing that differs from the schema's defaults (rates, jitter, dropouts) adds a hash of it to the key."""
    size = None if sim is None else (sim.image_width, sim.image_height)
    key = cache_key(scenario, seed, duration_s, size)
    if sim is not None:
        from mmbev.config.schema import SimConfig
        default = SimConfig()
        timing = {f: getattr(sim, f) for f in _SENSOR_FIELDS if getattr(sim, f) != getattr(default, f)}
        if timing:
            key += "-t" + hashlib.sha256(repr(sorted(timing.items())).encode()).hexdigest()[:6]
    return Path(cache_dir) / key


def new_partial(final: Path) -> Path:
    """A fresh temporary folder beside `final` to write an export into before commit_partial renames it."""
    final.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))


def commit_partial(tmp: Path, final: Path) -> Path:
    """Rename a finished export into place (atomic: a reader never sees half a dataset under the final name)."""
    try:
        os.rename(tmp, final)
    except OSError:
        if not final.is_dir():  # not "someone else finished first": a real failure
            raise
        shutil.rmtree(tmp)  # another process renamed its identical export into place first
    return final


def cached_export(scenario: str, seed: int, duration_s: float, cache_dir: Union[str, Path],
                  jpeg_quality: int = DEFAULT_JPEG_QUALITY, sim=None, progress: bool = True) -> Path:
    """The dataroot of the export of (scenario, seed, duration_s) at sim's image size (None: the world's default
    SimConfig), rendering it first if it is not cached yet, with a progress bar / periodic lines on stderr.

    Written into a temporary folder beside the final one and renamed into place, so a crash or a concurrent
    caller never leaves a half-written dataset under the final name.
    """
    from mmbev.core.progress import Progress
    from mmbev.nuscenes_io.export import export_world

    if duration_s <= 0:
        raise ValueError(f"duration_s must be positive, got {duration_s}")
    final = cache_path(scenario, seed, duration_s, cache_dir, sim)
    if final.is_dir():
        return final
    tmp = new_partial(final)
    try:
        with Progress(f"rendering {scenario} seed {seed}", total=float(duration_s), unit="s",
                      bar=None if progress else False, every_s=5.0 if progress else float("inf")) as bar:
            export_world(scenario, seed, duration_s, tmp, jpeg_quality=jpeg_quality, sim=sim,
                         progress=lambda done, total: bar.update_to(min(done, total)))
        commit_partial(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
