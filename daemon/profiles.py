"""The shipped config profiles (config/*.toml): found in the installed package, or in the source tree.

A wheel carries them as package data under ``daemon/shipped_config/`` (setup.py copies config/*.toml
there); an editable install or a checkout reads ``config/`` beside the packages.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Final

from .errors import ConfigError

SIM_PROFILE: Final = "sim.toml"
PACKAGED_DIR: Final = "shipped_config"
SOURCE_DIR: Final = Path(__file__).resolve().parents[1] / "config"


def profile_path(name: str = SIM_PROFILE) -> Path:
    """The file of a shipped profile (``sim.toml``): the installed package data first, then the
    checkout's config/ (editable installs). ConfigError when neither has it."""
    packaged = resources.files("acr.daemon").joinpath(PACKAGED_DIR, name)
    if packaged.is_file():
        # a regular (unzipped) install: the resource is a file on disk; the daemon reads it by path
        return Path(str(packaged))
    source = SOURCE_DIR / name
    if source.is_file():
        return source
    raise ConfigError(f"the shipped profile '{name}' is missing from this installation "
                      f"(looked in the package's {PACKAGED_DIR}/ and {source})", "--config",
                      hint="reinstall acr (`pip install .`) or pass --config FILE")
