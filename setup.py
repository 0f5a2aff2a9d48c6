"""Build hook: the shipped configs (config/*.toml) go into the wheel as daemon/shipped_config/.

An installed ``acr demo`` finds the sim profile with importlib.resources
(daemon/profiles.py) instead of a path into a source tree it does not have. config/ stays the
one copy in the repository (README, tests and benchmarks name config/sim.toml).
Everything else about the package is in pyproject.toml.
"""
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

PROFILES_SOURCE = Path(__file__).resolve().parent / "config"


class BuildPyWithProfiles(build_py):
    def run(self) -> None:
        super().run()
        dest = Path(self.build_lib) / "daemon" / "shipped_config"
        self.mkpath(str(dest))
        for src in sorted(PROFILES_SOURCE.glob("*.toml")):
            self.copy_file(str(src), str(dest / src.name))


setup(cmdclass={"build_py": BuildPyWithProfiles})
