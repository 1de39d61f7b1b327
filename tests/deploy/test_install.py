"""The package installs like a package: a wheel built from this checkout, installed (not editable) into a folder
of its own, runs the mesh from another working folder, finding its configs, scenarios, rig and weights as package
data (importlib.resources), not through the repository."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import TEST_SCENE

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_a_non_editable_install_runs_the_mesh_from_another_folder(tmp_path, scene_cache):
    wheels, target, work = tmp_path / "wheels", tmp_path / "site", tmp_path / "work"
    work.mkdir()
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w",
                    str(wheels), str(ROOT)], check=True, cwd=tmp_path, timeout=600)
    wheel = next(wheels.glob("mmbev-*.whl"))
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
                   check=True, timeout=600)
    env = dict(os.environ, PYTHONPATH=str(target), MMBEV_SIM__CACHE_DIR=str(scene_cache))
    where = subprocess.run([sys.executable, "-c", "import mmbev, mmbev.core.sensors as s; "
                            "print(mmbev.__file__); print(s.CONFIG_DIR); print(s.DEFAULT_RIG.is_file())"],
                           cwd=work, env=env, capture_output=True, text=True, check=True).stdout.split("\n")
    assert where[0].startswith(str(target)) and where[1].startswith(str(target)) and where[2] == "True", where
    _, seed, duration = TEST_SCENE
    done = subprocess.run([sys.executable, "-m", "mmbev.cli", "up", "--seed", str(seed), "--duration",
                           str(duration), "--summary", "summary.json", "--log-dir", "logs", "--status-every", "0"],
                          cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((work / "summary.json").read_text())
    assert summary["frames"] > 0 and summary["source_streamed"] is False, summary
    assert not (work / "configs").exists() and not (work / "shared").exists()
