"""Render a scenario once and keep its nuScenes export, keyed by what it was rendered from.

The live source replays the cached export when the world renders slower than real time. The key holds the scenario,
seed, duration and a code version: a hash of the world's source (mmbev/sim/*.py), the scenario file, the rig file and
the writer, so a change to any of them renders afresh instead of replaying a stale world.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from pathlib import Path
from typing import Union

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


def cache_key(scenario: str, seed: int, duration_s: float) -> str:
    return f"{scenario}-{int(seed)}-{float(duration_s):g}-{code_version(scenario)}"


def cached_export(scenario: str, seed: int, duration_s: float, cache_dir: Union[str, Path],
                  jpeg_quality: int = DEFAULT_JPEG_QUALITY) -> Path:
    """The dataroot of the export of (scenario, seed, duration_s), rendering it first if it is not cached yet.

    Written into a temporary folder beside the final one and renamed into place, so a crash or a concurrent
    caller never leaves a half-written dataset under the final name.
    """
    from mmbev.nuscenes_io.export import export_world

    if duration_s <= 0:
        raise ValueError(f"duration_s must be positive, got {duration_s}")
    cache_dir = Path(cache_dir)
    final = cache_dir / cache_key(scenario, seed, duration_s)
    if final.is_dir():
        return final
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=cache_dir))
    try:
        export_world(scenario, seed, duration_s, tmp, jpeg_quality=jpeg_quality)
        try:
            os.rename(tmp, final)
        except OSError:
            if not final.is_dir():  # not "someone else finished first": a real failure
                raise
            shutil.rmtree(tmp)  # another process renamed its identical export into place first
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final
