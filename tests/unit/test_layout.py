"""The tree follows the data, and each package keeps to what it may import (see each __init__.py)."""
import ast
import re
from pathlib import Path

import mmbev

PKG = Path(mmbev.__file__).parent
SERVICES = PKG.parents[1] / "services"


def _imports(path: Path) -> set:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
    return out


def _package_imports(sub: str) -> dict:
    return {str(p.relative_to(PKG)): {m for m in _imports(p) if m.split(".")[0] in ("mmbev", "services")}
            for p in (PKG / sub).rglob("*.py")}


def test_nothing_in_the_library_imports_a_service():
    offenders = {f: m for f, m in _package_imports("").items() if any(x.split(".")[0] == "services" for x in m)}
    assert offenders == {}


def test_each_package_keeps_to_what_it_may_import():
    allowed = {  # package -> the mmbev packages it may import (besides itself)
        "core": set(),
        "config": {"core"},
        "transport": {"core", "config"},
        # ingest reads the sim, nuScenes and recordings (the mcap: source reads record.mcap_writer's raw channels)
        "stages": {"core", "config", "transport", "coordinator", "model", "sim", "nuscenes_io", "record"},
        "coordinator": {"core", "config", "transport", "model"},  # camera crops in the backbone's shapes
        # recordings: the topics' decoders (mesh.inputs), criticality, and a nuScenes dataset to convert
        "record": {"core", "config", "transport", "coordinator", "mesh", "nuscenes_io"},
    }
    bad = []
    for pkg, ok in allowed.items():
        for f, mods in _package_imports(pkg).items():
            for m in mods:
                parts = m.split(".")
                if parts[0] == "mmbev" and len(parts) > 1 and parts[1] != pkg and parts[1] not in ok:
                    bad.append(f"{f} imports {m}")
    assert bad == []
    users = [f for f, mods in _package_imports("").items()
             if any(m.startswith("mmbev.commands") for m in mods) and not f.startswith("commands/")]
    assert users == [], users  # only the CLI dispatches to the commands, by module name


def test_every_service_is_a_short_loop_with_an_injectable_node():
    for main in sorted(SERVICES.glob("*/main.py")):
        lines = main.read_text().splitlines()
        assert len(lines) <= 60, f"{main.relative_to(SERVICES)}: {len(lines)} lines"
        assert re.search(r"^def main\(args, node=None\) -> int:", main.read_text(), re.M), main
