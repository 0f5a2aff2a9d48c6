"""Packages and a build hook.

Import names live under one package, ``acr`` (``acr.daemon``, ``acr.drivers``, ...), while the
folders stay at the top of the tree where the layout puts them: each top-level folder is mapped
to its name under ``acr``.

Build hook: the shipped configs (config/*.toml) go into the wheel as acr/daemon/shipped_config/.

An installed ``acr demo`` finds the sim profile with importlib.resources
(daemon/profiles.py) instead of a path into a source tree it does not have. config/ stays the
one copy in the repository (README, tests and benchmarks name config/sim.toml).
Everything else about the package is in pyproject.toml.
"""
from pathlib import Path

from setuptools import find_namespace_packages, setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent
PROFILES_SOURCE = ROOT / "config"
LAYERS = ("estimation", "fileio", "drivers", "firmware_protocols", "daemon", "twin")
PACKAGES = [f"acr.{p}" for p in find_namespace_packages(
    where=str(ROOT), include=[*LAYERS, *(f"{layer}.*" for layer in LAYERS)])]


class BuildPyWithProfiles(build_py):
    def run(self) -> None:
        super().run()
        dest = Path(self.build_lib) / "acr" / "daemon" / "shipped_config"
        self.mkpath(str(dest))
        for src in sorted(PROFILES_SOURCE.glob("*.toml")):
            self.copy_file(str(src), str(dest / src.name))


setup(packages=PACKAGES, package_dir={f"acr.{layer}": layer for layer in LAYERS},
      cmdclass={"build_py": BuildPyWithProfiles})
