"""The package installs like a package: a wheel built from this checkout, installed (not editable) into a folder
of its own, runs the mesh from another working folder, finding its configs, scenarios, rig and weights as package
data (importlib.resources), not through the repository.

And the pins install on both Pythons the project runs on: CPython 3.11+ (CI, x86_64) and 3.10 (the Jetson image,
dustynv/l4t-pytorch r36.2.0: JetPack 6, Ubuntu 22.04, aarch64), where the releases pinned for 3.11+ of a few packages
(KNOWN_311_ONLY) do not install; those come as a pair of pins with python_version markers. These checks read
pyproject.toml only (no network): whether a new pin has a 3.10 release is checked by hand, with pip download
--python-version 3.10 --platform manylinux2014_aarch64 --only-binary=:all: (see pyproject.toml's note)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from packaging.markers import Marker
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from tests.conftest import TEST_SCENE

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10 (the Jetson image): tomllib is 3.11+, pytest brings tomli there
    import tomli as tomllib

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


# the packages whose pin (for Python >= 3.11) has no release for Python 3.10: each has a second pin for 3.10
KNOWN_311_ONLY = {"fastapi", "starlette", "uvicorn", "matplotlib", "scipy", "onnxruntime"}
SPLIT = {Marker("python_version >= '3.11'"), Marker("python_version < '3.11'")}
# the interpreters the pins must cover: the Jetson's 3.10 (aarch64) and CI's 3.11+ (x86_64), on either machine
ENVIRONMENTS = [{"python_version": v, "python_full_version": f"{v}.0", "platform_machine": m, "sys_platform": "linux",
                 "platform_system": "Linux", "os_name": "posix", "implementation_name": "cpython",
                 "platform_python_implementation": "CPython", "extra": ""}
                for v in ("3.10", "3.11", "3.12", "3.13") for m in ("aarch64", "x86_64")]


def _groups():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    yield "dependencies", [Requirement(r) for r in project["dependencies"]]
    for extra, reqs in project["optional-dependencies"].items():
        yield f"[{extra}]", [Requirement(r) for r in reqs if not Requirement(r).name == "mmbev"]


def _pins(reqs):
    """{name: [requirement, ...]} of a dependency list."""
    out = {}
    for r in reqs:
        out.setdefault(canonicalize_name(r.name), []).append(r)
    return out


@pytest.mark.parametrize("group", [g for g, _ in _groups()])
def test_the_python_version_pairs_are_complete(group):
    """Each package pinned for python_version >= '3.11' has its pin for < '3.11' (and the other way round), both
    exact (==), the 3.10 one the older release; the packages so split are exactly KNOWN_311_ONLY's (in the groups
    that name them), and no other marker on python_version is used."""
    reqs = dict(_groups())[group]
    split = {}
    for name, rs in _pins(reqs).items():
        py = [r for r in rs if r.marker is not None and "python_version" in str(r.marker)]
        if not py:
            assert len(rs) == 1, f"{name}: pinned {len(rs)} times without a python_version marker"
            continue
        assert len(rs) == 2 and {r.marker for r in rs} == SPLIT, \
            f"{name}: wants one pin for python_version >= '3.11' and one for < '3.11', has {[str(r) for r in rs]}"
        assert all(len(r.specifier) == 1 and next(iter(r.specifier)).operator == "==" for r in rs), rs
        new, old = sorted(rs, key=lambda r: str(r.marker) != "python_version >= '3.11'")
        assert Version(next(iter(old.specifier)).version) < Version(next(iter(new.specifier)).version), rs
        split[name] = rs
    named = {n for r in reqs for n in [canonicalize_name(r.name)]} & KNOWN_311_ONLY
    assert set(split) == named, f"split {sorted(split)}, KNOWN_311_ONLY here {sorted(named)}"


def test_known_311_only_are_all_pinned_somewhere():
    pinned = {canonicalize_name(r.name) for _, reqs in _groups() for r in reqs}
    assert KNOWN_311_ONLY <= pinned, KNOWN_311_ONLY - pinned


@pytest.mark.parametrize("env", ENVIRONMENTS, ids=lambda e: f"py{e['python_version']}-{e['platform_machine']}")
def test_every_interpreter_gets_exactly_one_pin_of_each_package(env):
    """Evaluated for one interpreter, every dependency list pins each package once (the pairs cover both sides
    and never overlap), and for 3.11+ the pins are the unmarked ones' or the >= '3.11' side's."""
    for group, reqs in _groups():
        chosen = [r for r in reqs if r.marker is None or r.marker.evaluate(env)]
        for name, rs in _pins(chosen).items():
            assert len(rs) == 1, f"{group} on {env['python_version']} {env['platform_machine']}: {name} {rs}"
        if Version(env["python_version"]) >= Version("3.11"):
            assert not any(r.marker and r.marker == Marker("python_version < '3.11'") for r in chosen)


def test_the_jetson_install_gets_the_310_pins():
    """deploy/install.sh (KEEP_BASE_TORCH=1) installs pyproject's dependencies minus torch from a requirements file it
    writes: each line keeps its marker, and on the Jetson's Python 3.10 (aarch64) they pick the 3.10 pins, no
    torch; the onnx and ml-dtypes it pins beside JetPack's onnxruntime-gpu are the onnx extra's."""
    script = (ROOT / "deploy/install.sh").read_text()
    program = script.split("<<'PY'", 1)[1].split("\nPY\n", 1)[0].split("\n", 1)[1]
    out = subprocess.run([sys.executable, "-c", program, "1"], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    jetson = next(e for e in ENVIRONMENTS if e["python_version"] == "3.10" and e["platform_machine"] == "aarch64")
    reqs = [Requirement(line) for line in out.stdout.splitlines()]
    chosen = _pins([r for r in reqs if r.marker is None or r.marker.evaluate(jetson)])
    assert "torch" not in chosen and all(len(rs) == 1 for rs in chosen.values()), chosen
    deps = dict(_groups())["dependencies"]
    for name in KNOWN_311_ONLY & set(chosen):
        (r,) = chosen[name]
        assert r.marker == Marker("python_version < '3.11'"), r
    assert set(chosen) == {canonicalize_name(r.name) for r in deps} - {"torch"}
    onnx = {canonicalize_name(r.name): str(r.specifier) for r in dict(_groups())["[onnx]"]
            if r.marker is None or r.marker.evaluate(jetson)}
    for name in ("onnx", "ml-dtypes"):
        assert f"{name}{onnx[name]}" in script, f"install.sh's {name} pin is not the onnx extra's {onnx[name]}"
