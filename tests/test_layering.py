"""The import graph pins the layering (CONTRIBUTING.md "Layout"). The rules are written once, in
``RULES`` and the two tables after it; every .py file is parsed with ``ast`` and every import is
checked against them:

- static imports at module level, inside functions and under ``if TYPE_CHECKING:``;
- dynamic ones: ``importlib.import_module("x")``, ``import_module("x")``, ``__import__("x")``
  and ``pkgutil.resolve_name("x:y")`` with a constant name; one with a computed name is
  reported unless the file is in ``DYNAMIC_IMPORTS`` (with the reason it is safe);
- no cycles between the project's modules (any import, lazy ones included: a lazy import that
  closes a loop still ties the two modules together).

``layering_violations(root)`` works on any checkout, so the rules can be shown to catch a
planted violation (test_each_planted_violation_is_caught) or an old layout.
"""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SKIP_DIRS = {".venv", ".git", "build", "dist", "__pycache__", "node_modules"}

# What each layer may import of the project besides itself (tests and benchmarks: anything).
# estimation does no file I/O: the bounded readers live in fileio, above it.
RULES: dict[str, set[str]] = {
    "estimation": set(),
    "fileio": {"estimation"},
    "firmware_protocols": {"estimation"},
    "drivers": {"estimation", "fileio", "firmware_protocols"},
    "twin": {"estimation", "fileio", "firmware_protocols", "drivers"},
    "daemon": {"estimation", "fileio", "firmware_protocols", "drivers"},
}
# The composition root: config -> drivers or twin -> rig. The only daemon files that import twin.
COMPOSITION_ROOT = {"daemon/composition.py", "daemon/emulated_rig.py"}
# What the twin may use of drivers: interfaces and value types, never a concrete driver.
TWIN_DRIVER_INTERFACES = ("drivers.axis", "drivers.rig", "drivers.kinematics", "drivers.errors", "drivers.truth",
                          "drivers.config_reader", "drivers.axes.config", "drivers.camera.FrameSource",
                          "drivers.trigger.TriggerResult")
# Files whose computed-name dynamic imports are known to stay inside their rules.
DYNAMIC_IMPORTS = {
    "daemon/cli.py": "imports the command modules named in COMMANDS",
    "drivers/camera_dslr.py": "imports an optional third-party camera binding by name",
}
LAYERS = (*RULES, "tests", "benchmarks")
DYNAMIC = object()        # marks an import whose module name is computed at run time


def _constant(node: ast.AST) -> str | None:
    return node.value if isinstance(node, ast.Constant) and isinstance(node.value, str) else None


def _dynamic_target(call: ast.Call) -> object | None:
    """The module a dynamic-import call names (DYNAMIC when computed), None when not one."""
    f = call.func
    name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
    if name not in ("import_module", "__import__", "resolve_name") or not call.args:
        return None
    target = _constant(call.args[0])
    if target is None:
        return DYNAMIC
    return target.split(":")[0] if name == "resolve_name" else target


def _imports(tree: ast.AST, module: str) -> list[tuple[int, object]]:
    """(line, imported dotted name or DYNAMIC) for every import in the tree, at any depth."""
    found: list[tuple[int, object]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:                                    # relative: resolve against the module
                parts = module.split(".")[: -node.level]
                base = ".".join(parts + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            found += [(node.lineno, f"{base}.{a.name}") for a in node.names if base]
        elif isinstance(node, ast.Call):
            target = _dynamic_target(node)
            if target is not None:
                found.append((node.lineno, target))
    return found


NAMESPACE = "acr"         # import names: acr.daemon, acr.drivers, ... (setup.py maps the folders)


def _layer(module: str) -> str:
    """The layer a dotted module name belongs to ('' when not the project's)."""
    top = module.removeprefix(NAMESPACE + ".").split(".")[0]
    return top if top in LAYERS else ""


def _bare(name: str) -> bool:
    """An import of a layer by its folder name instead of its acr.* name (tests and benchmarks
    are not installed packages: they are imported by their folder name)."""
    return name.split(".")[0] in RULES


def _project_module(name: str, modules: set[str]) -> str | None:
    """The project module an imported name lives in (``a.b.C`` -> ``a.b``), None if none."""
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        cand = ".".join(parts[:k])
        if cand in modules:
            return cand
    return None


def _rule_broken(rel: str, owner: str, name: str) -> str | None:
    pkg = _layer(name)
    if not pkg or pkg == owner or owner in ("tests", "benchmarks"):
        return None
    if pkg == "twin":
        if rel in COMPOSITION_ROOT:
            return None
        return f"imports the twin ({name}; only the composition root {', '.join(sorted(COMPOSITION_ROOT))} may)"
    if owner == "twin" and pkg == "drivers":
        if any(name == i or name.startswith(i + ".") for i in TWIN_DRIVER_INTERFACES):
            return None
        return f"twin imports a concrete driver ({name}; only drivers' interfaces: {', '.join(TWIN_DRIVER_INTERFACES)})"
    if owner in RULES and pkg not in RULES[owner]:
        return f"{owner} imports {pkg} ({name})"
    return None


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(out)


def layering_violations(root: Path) -> list[str]:
    """Every import in ``root``'s .py files that breaks the rules, as 'path:line: message', then
    every import cycle as 'cycle: a -> b -> ...'."""
    files: dict[str, tuple[str, str, ast.AST]] = {}
    # each layer's folder only: a walk of the whole root would read the .venv's thousands of files
    paths = sorted(p for layer in LAYERS if (root / layer).is_dir() for p in (root / layer).rglob("*.py"))
    for path in paths:
        rel = path.relative_to(root)
        if SKIP_DIRS & set(rel.parts) or not _layer(rel.parts[0]):
            continue
        module = ".".join(rel.with_suffix("").parts)
        package_module = module.removesuffix(".__init__")
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(rel))
        files[package_module] = (rel.as_posix(), module, tree)
    modules = set(files)
    out: list[str] = []
    edges: dict[str, set[str]] = {}
    for mod, (rel, module, tree) in files.items():
        owner = _layer(mod)
        reported: set[tuple[int, str]] = set()
        # relative imports resolve against the installed name (acr.daemon.x) of a layer's module
        installed = f"{NAMESPACE}.{module}" if owner in RULES else module
        for line, name in _imports(tree, installed):
            where = f"{rel}:{line}"
            if name is DYNAMIC:
                if owner in RULES and rel not in DYNAMIC_IMPORTS:
                    out.append(f"{where}: a dynamic import with a computed name (the rules cannot follow it)")
                continue
            assert isinstance(name, str)
            if _bare(name):
                out.append(f"{where}: imports {name} without the {NAMESPACE} namespace ({NAMESPACE}.{name})")
                continue
            name = name.removeprefix(NAMESPACE + ".")
            target = _project_module(name, modules)
            if target and target != mod and owner in RULES:
                edges.setdefault(mod, set()).add(target)
            broken = _rule_broken(rel, owner, name)
            if broken and (line, broken.split(" (")[0]) not in reported:
                reported.add((line, broken.split(" (")[0]))
                out.append(f"{where}: {broken}")
    out += [f"cycle: {' -> '.join(c)}" for c in _cycles(edges)]
    return out


def _write_tree(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def test_the_tree_keeps_its_layering():
    assert layering_violations(REPO) == []


CLEAN = {
    "estimation/core.py": "import numpy as np\n",
    "drivers/axis.py": "from acr.estimation.core import np\n",
    "drivers/axes/cia402.py": "from ..axis import np\n",
    "twin/stage.py": "from acr.drivers.axis import np\nfrom .plant import AxisPlant\n",
    "twin/plant.py": "AxisPlant = 1\n",
    "daemon/composition.py": "def build():\n    from acr.twin.stage import np\n    from acr.drivers.axes.cia402 import np\n",
    "daemon/cli.py": "import importlib\nfor n in ('acr.daemon.composition',):\n    importlib.import_module(n)\n",
    "tests/test_x.py": "from acr.twin.stage import np\n",
}

# Six violations, one of each kind the old checker missed or allowed, and file reads in the
# estimation core, planted one at a time.
PLANTED = {
    "importlib in the daemon": ("daemon/service.py", "import importlib\nm = importlib.import_module('acr.twin.stage')\n",
                                "daemon/service.py:2: imports the twin (twin.stage;"),
    "__import__ in estimation": ("estimation/x.py", "def f():\n    return __import__('acr.drivers.axis')\n",
                                 "estimation/x.py:2: estimation imports drivers (drivers.axis)"),
    "TYPE_CHECKING import": ("estimation/y.py", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                             "    from acr.daemon.cli import importlib\n",
                             "estimation/y.py:3: estimation imports daemon (daemon.cli.importlib)"),
    "a lazy twin import in drivers": ("drivers/factory.py", "def build():\n    from acr.twin.stage import np\n",
                                      "drivers/factory.py:2: imports the twin (twin.stage.np;"),
    "twin reaches a concrete driver": ("twin/emulated.py", "from acr.drivers.axes.cia402 import np\n",
                                       "twin/emulated.py:1: twin imports a concrete driver (drivers.axes.cia402.np;"),
    "a cycle": ("estimation/policy.py", "def make():\n    from .core import np\n",
                "cycle: estimation.core -> estimation.policy"),
    "file reads in estimation": ("estimation/camera_model.py", "from acr.fileio.limits import read_bounded\n",
                                 "estimation/camera_model.py:1: estimation imports fileio (fileio.limits.read_bounded)"),
}


def test_a_clean_tree_has_no_violations(tmp_path):
    _write_tree(tmp_path, CLEAN)
    assert layering_violations(tmp_path) == []


def test_each_planted_violation_is_caught(tmp_path):
    """Each planted violation, alone in the clean tree, is reported; the cycle needs its other
    half, estimation/core.py importing the policy module, planted with it."""
    for what, (rel, text, expected) in PLANTED.items():
        root = tmp_path / what.replace(" ", "_")
        files = dict(CLEAN, **{rel: text})
        if what == "a cycle":
            files["estimation/core.py"] = "import numpy as np\nfrom .policy import make\n"
        _write_tree(root, files)
        found = layering_violations(root)
        assert len(found) == 1 and found[0].startswith(expected), (what, found)


def test_a_computed_dynamic_import_is_reported_outside_the_known_files(tmp_path):
    _write_tree(tmp_path, dict(CLEAN, **{"drivers/plugins.py": "import importlib\n"
                                         "def load(n):\n    return importlib.import_module(n)\n"}))
    assert layering_violations(tmp_path) == [
        "drivers/plugins.py:3: a dynamic import with a computed name (the rules cannot follow it)"]


def test_a_bare_import_name_is_reported(tmp_path):
    """The installed names live under acr: ``from daemon.x import y`` would find a user's module
    called daemon (or python-daemon) instead of ours."""
    _write_tree(tmp_path, dict(CLEAN, **{"daemon/service.py": "from daemon.cli import importlib\n"}))
    assert layering_violations(tmp_path) == [
        "daemon/service.py:1: imports daemon.cli.importlib without the acr namespace (acr.daemon.cli.importlib)"]
