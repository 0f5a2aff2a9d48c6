"""The names the daemon config chooses between and the policy settings it hands over, importable
without the estimator (SciPy and OpenCV take seconds to import on a loaded 2-core machine, and
`acr status` / `acr abort` read the config).

The bounds of every user-facing value live in the config schema (daemon/config_schema.py); the
estimation dataclasses receive values it has checked. What is here are the lists the estimation
code dispatches on (a new normalisation is one more name here and one more branch there).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Final

# The relative-pose methods of estimation/i2pe.py estimate_pose (named by the command line too).
POSE_METHODS: Final = ("i2pe", "5pt", "deh")
# Photometric normalisations before SIFT (estimation/features.py normalise_image).
NORMALISATIONS: Final = ("none", "clahe", "local")
# Where i2PE's plane regions come from (estimation/i2pe.py PoseConfig.plane_source): "auto" picks.
PLANE_SOURCES: Final = ("auto", "two-view", "learned", "fallback")
# i2ACR's absolute-scale routes (estimation/acr_policy.py I2ACRConfig.scale_route).
SCALE_ROUTES: Final = ("auto", "eq15", "fixed-depth")


@dataclass(frozen=True)
class PolicySettings:
    """Which policy and its settings (SI); None keeps the policy's own default (its config class).

    The daemon builds this from the config's [policy] section (daemon/config.py)."""

    method: str = "i2acr"
    max_iterations: int | None = None
    stop_translation_m: float | None = None      # i2acr: estimated step; 5pt-acr: guessed S
    stop_rotation_rad: float | None = None
    scale_route: str | None = None               # i2acr: "auto", "eq15", "fixed-depth"
    init_translation_m: tuple[float, float, float] | None = None   # i2acr: the known init step (ee frame)
    init_step_m: float | None = None             # 5pt-acr: first guessed S
    init_angle_bound_rad: float | None = None    # 5pt-acr
    max_step_m: float | None = None              # i2acr: the largest camera step it commands
    max_step_rad: float | None = None


# Settings every method reads, and those only some read (estimation/policies.py builds each).
COMMON_SETTINGS: Final = ("max_iterations", "stop_translation_m", "stop_rotation_rad")
_I2ACR_SETTINGS: Final = ("scale_route", "init_translation_m", "max_step_m", "max_step_rad")
METHOD_SETTINGS: Final = {
    "i2acr": _I2ACR_SETTINGS,
    "i2acr-he": _I2ACR_SETTINGS,
    "5pt-acr": ("init_step_m", "init_angle_bound_rad"),
}


def users_of(setting: str) -> list[str]:
    """The methods that read PolicySettings field ``setting`` (all of them for a common one)."""
    return [m for m, names in METHOD_SETTINGS.items() if setting in COMMON_SETTINGS or setting in names]


def misapplied(settings: PolicySettings) -> list[str]:
    """The fields given (not None) that ``settings.method`` does not read."""
    read = ("method", *COMMON_SETTINGS, *METHOD_SETTINGS.get(settings.method, ()))
    return [f.name for f in dataclasses.fields(PolicySettings)
            if f.name not in read and getattr(settings, f.name) is not None]
