"""The tree follows the data: every import of the library and the services, module-level or function-local, and
every module named by a string (importlib), points down mmbev.LAYERS or stays in its own layer. No allow-list."""
import ast
import re
from pathlib import Path

import pytest

import mmbev

PKG = Path(mmbev.__file__).parent
SERVICES = PKG.parents[1] / "services"
LAYER = {name: i for i, (name, _) in enumerate(mmbev.LAYERS)}
MODULE_PATH = re.compile(r"^(mmbev|services)(\.[A-Za-z_]\w*)*\.$|^(mmbev|services)(\.[A-Za-z_]\w*)+$")


def _layer_of(module: str):
    """The layer a dotted module name belongs to, or None when it is not the library's or the services'."""
    parts = module.split(".")
    if parts[0] == "services":
        return "services"
    if parts[0] != "mmbev" or len(parts) < 2:
        return None
    return parts[1] if parts[1] in LAYER else None


def _string_modules(tree) -> set:
    """Module names a file holds as strings (what importlib would import): a constant or the literal head of an
    f-string that spells mmbev.X / services.X. Not imports: logger names (logging.getLogger's argument) and the
    module of a command line ([python, "-m", module, ...]: a new process, which the supervisor starts)."""
    skip = {id(n.args[0]) for n in ast.walk(tree) if isinstance(n, ast.Call) and n.args
            and getattr(n.func, "attr", getattr(n.func, "id", None)) == "getLogger"}
    for n in ast.walk(tree):
        if isinstance(n, (ast.List, ast.Tuple)):
            skip |= {id(b) for a, b in zip(n.elts, n.elts[1:]) if isinstance(a, ast.Constant) and a.value == "-m"}
    out = set()
    for n in ast.walk(tree):
        if id(n) in skip:
            continue
        text = n.value if isinstance(n, ast.Constant) and isinstance(n.value, str) else None
        if isinstance(n, ast.JoinedStr) and n.values and isinstance(n.values[0], ast.Constant):
            text = str(n.values[0].value)
        if text and MODULE_PATH.match(text) and _layer_of(text.rstrip(".")):
            out.add(text.rstrip("."))
    return out


def imports_of(path: Path) -> set:
    """(module, how) for every mmbev / services module a file imports: statement (any depth) or string."""
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add((node.module, "import"))
        elif isinstance(node, ast.Import):
            out |= {(a.name, "import") for a in node.names}
    return {(m, how) for m, how in out if _layer_of(m)} | {(m, "string") for m in _string_modules(tree)}


def own_layer(path: Path) -> str:
    if SERVICES in path.parents:
        return "services"
    rel = path.relative_to(PKG)
    if rel.parts == ("__init__.py",):
        return "core"  # mmbev itself: the version and this table, nothing imported
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def back_imports(files, layer_of_file=None) -> list:
    bad = []
    for f in files:
        me = (layer_of_file or own_layer)(f)
        for module, how in sorted(imports_of(f)):
            target = _layer_of(module)
            if LAYER[target] > LAYER[me]:
                bad.append(f"{f.name if layer_of_file else f.relative_to(PKG.parents[1])} ({me}) imports {module} "
                           f"({target}) by {how}")
    return bad


def library_files():
    return sorted(p for p in PKG.rglob("*.py") if "__pycache__" not in p.parts)


def test_every_package_and_top_module_has_a_layer():
    names = {p.name for p in PKG.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    names |= {p.stem for p in PKG.glob("*.py") if p.stem != "__init__"}
    assert sorted(names - set(LAYER)) == []
    assert sorted(set(LAYER) - names - {"services"}) == []


def test_no_import_runs_back_up_the_layers():
    assert back_imports(library_files() + sorted(SERVICES.rglob("*.py"))) == []


@pytest.mark.parametrize("body", [
    "from mmbev.transport import topics\n",
    "def f():\n    from mmbev.model.detector import Detector\n",  # function-local
    "import importlib\nM = importlib.import_module(f'services.{1}.main')\n",  # by string
    "NAME = 'mmbev.stages.sync.step'\n",
])
def test_a_back_import_added_to_core_fails(tmp_path, body):
    """The check sees what the old allow-list could not: function-local imports and modules named by strings."""
    probe = tmp_path / "probe.py"
    probe.write_text(body)
    assert len(back_imports([probe], layer_of_file=lambda _: "core")) == 1, body
    assert back_imports([probe], layer_of_file=lambda _: "cli") == []


def test_logger_names_are_not_imports(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("import logging\nlog = logging.getLogger('mmbev.record')\n")
    assert imports_of(probe) == set()


PURE = ("core", "config", "coordinator", "sim", "nuscenes_io", "model", "stages", "evaluation", "training")
SHELL_MODULES = ("zenoh", "fastapi", "uvicorn", "mmbev.transport.runtime", "mmbev.transport.router")


def test_the_pure_core_imports_no_transport_shell():
    """Geometry, criticality, ROIs, sync, voxelisation, the model and the metrics: no Zenoh, no FastAPI, anywhere in
    the file (the services and mesh wire them to the network)."""
    bad = []
    for f in library_files():
        if own_layer(f) not in PURE:
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            names = ([node.module] if isinstance(node, ast.ImportFrom) and node.module else
                     [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            names += [f"{node.module}.{a.name}" for a in getattr(node, "names", []) if isinstance(node, ast.ImportFrom)
                      and node.module]
            bad += [f"{f.relative_to(PKG)} imports {n}" for n in names
                    if any(n == m or n.startswith(m + ".") for m in SHELL_MODULES)]
    assert bad == []


def test_every_service_is_a_short_loop_with_an_injectable_node():
    for main in sorted(SERVICES.glob("*/main.py")):
        lines = main.read_text().splitlines()
        assert len(lines) <= 60, f"{main.relative_to(SERVICES)}: {len(lines)} lines"
        assert re.search(r"^def main\(args, node=None\) -> int:", main.read_text(), re.M), main
