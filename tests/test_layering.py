"""The import graph pins the layering (CONTRIBUTING.md "Layout"): every .py file is parsed with
``ast`` and every import, at module level or inside a function, is checked against the rules:

- estimation/ imports nothing of the project (pure computation);
- drivers/ imports estimation and firmware_protocols only (and itself), except drivers/factory.py,
  whose registry may import twin lazily (inside a function);
- firmware_protocols/ imports nothing of drivers, twin or daemon;
- daemon/ imports no twin;
- only drivers/factory.py, tests and benchmarks import twin (twin itself aside).

``layering_violations(root)`` works on any checkout, so the rule can be shown to catch the old
layout (see the report of issue 8: the parent of the commit that moved the twin out of drivers/).
"""
from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("estimation", "drivers", "twin", "firmware_protocols", "daemon")
SKIP_DIRS = {".venv", ".git", "build", "dist", "__pycache__", "node_modules"}

# what each package may import of the project, besides itself
ALLOWED = {
    "estimation": set(),
    "drivers": {"estimation", "firmware_protocols"},
    "firmware_protocols": {"estimation"},
    "daemon": {"estimation", "drivers", "firmware_protocols"},
    "twin": {"estimation", "drivers", "firmware_protocols"},
}
TWIN_DOOR = "drivers/factory.py"          # its registry may import twin, lazily


def _imports(tree: ast.AST, module: str) -> list[tuple[int, str, bool]]:
    """(line, imported module's dotted name, at module level) for every import."""
    top_level = {id(n) for n in getattr(tree, "body", [])}
    found = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:                                    # relative: resolve against the module
                parts = module.split(".")[: -node.level]
                base = ".".join(parts + ([node.module] if node.module else []))
                names = [f"{base}.{a.name}" for a in node.names] if base else []
            elif node.module:
                names = [f"{node.module}.{a.name}" for a in node.names]
        found += [(node.lineno, name, id(node) in top_level) for name in names]
    return found


def _package(module: str, twin: tuple[str, ...]) -> str:
    """The layer a dotted module name belongs to ('' when not the project's)."""
    if any(module == t or module.startswith(t + ".") for t in twin):
        return "twin"
    pkg = module.split(".")[0]
    return pkg if pkg in PACKAGES or pkg in ("tests", "benchmarks") else ""


def layering_violations(root: Path, twin: tuple[str, ...] = ("twin",)) -> list[str]:
    """Every import in ``root``'s .py files that breaks the rules, as 'path:line: message'.
    ``twin``: the dotted modules that make up the digital twin (before the move to twin/ it lived
    at drivers.sim, drivers.emulated_rig and drivers.virtual_axis)."""
    out = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root)
        if SKIP_DIRS & set(rel.parts):
            continue
        module = ".".join(rel.with_suffix("").parts)
        owner = _package(module, twin)
        if path.name == "__init__.py":
            module += ".__init__"
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(rel))
        reported = set()
        for line, name, module_level in _imports(tree, module):
            pkg = _package(name, twin)
            if not pkg or pkg == owner or (line, pkg) in reported:
                continue
            where = f"{rel.as_posix()}:{line}"
            if pkg == "twin":
                if owner in ("tests", "benchmarks"):
                    continue
                if rel.as_posix() == TWIN_DOOR and not module_level:
                    continue
                out.append(f"{where}: imports the twin ({name}; only {TWIN_DOOR}'s registry, tests and "
                           "benchmarks may)")
            elif owner in ALLOWED and pkg not in ALLOWED[owner]:
                out.append(f"{where}: {owner} imports {pkg} ({name})")
            else:
                continue
            reported.add((line, pkg))
    return out


def _write_tree(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def test_the_tree_keeps_its_layering():
    assert layering_violations(REPO) == []


def test_the_checker_sees_each_kind_of_violation(tmp_path):
    """A small tree with one violation of each rule: each is reported, nothing else is."""
    files = {
        "estimation/core.py": "from drivers.axis import Axis\n",
        "drivers/axes/modbus.py": "from twin.plant import trapezoid_duration\nfrom ..rig import Rig\n",
        "drivers/factory.py": "import twin.scene\n\ndef build():\n    from twin.twin_rig import TwinRig\n",
        "drivers/other.py": "def f():\n    from daemon.errors import ConfigError\n",
        "firmware_protocols/cia402/emulator.py": "from drivers.sim.plant import AxisPlant\n",
        "daemon/inspection.py": "def f():\n    import twin.truth\n",
        "tests/test_x.py": "from twin.twin_rig import TwinRig\n",
        "twin/stage.py": "from drivers.kinematics import KinematicChain\nfrom .plant import AxisPlant\n",
    }
    _write_tree(tmp_path, files)
    door = "only drivers/factory.py's registry, tests and benchmarks may"
    assert layering_violations(tmp_path) == [
        f"daemon/inspection.py:2: imports the twin (twin.truth; {door})",
        f"drivers/axes/modbus.py:1: imports the twin (twin.plant.trapezoid_duration; {door})",
        f"drivers/factory.py:1: imports the twin (twin.scene; {door})",
        "drivers/other.py:2: drivers imports daemon (daemon.errors.ConfigError)",
        "estimation/core.py:1: estimation imports drivers (drivers.axis.Axis)",
        "firmware_protocols/cia402/emulator.py:1: firmware_protocols imports drivers (drivers.sim.plant.AxisPlant)",
    ]


OLD_TWIN = ("drivers.sim", "drivers.emulated_rig", "drivers.virtual_axis")


def test_the_old_twin_address_counts_as_the_twin(tmp_path):
    """With the twin at its old address (drivers/sim, before commit 7101eb3) the same rules
    catch a driver, an emulator and the daemon reaching into it."""
    files = {
        "drivers/axes/modbus.py": "from drivers.sim.plant import trapezoid_duration\n",
        "drivers/sim/twin_rig.py": "from ..kinematics import KinematicChain\nfrom .stage import VirtualStage\n",
        "firmware_protocols/modbus_stage/emulator.py": "from drivers.sim.plant import AxisPlant\n",
        "daemon/commands/sim.py": "def run():\n    from drivers.sim.twin_rig import TwinRig\n",
    }
    _write_tree(tmp_path, files)
    found = layering_violations(tmp_path, twin=OLD_TWIN)
    assert [v.split(":")[0] for v in found] == ["daemon/commands/sim.py", "drivers/axes/modbus.py",
                                                "firmware_protocols/modbus_stage/emulator.py"]
