"""The ACR methods by name and their settings: the one registry the daemon config, `acr sim`
and the benchmarks build a policy from (estimation/acr_policy.py has the policies themselves)."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from .acr_policy import ACRPolicy, FivePointACRConfig, FivePointACRPolicy, I2ACRConfig, I2ACRPolicy
from .errors import InputError
from .hand_eye_policy import I2ACRHandEyePolicy
from .settings import COMMON_SETTINGS, METHOD_SETTINGS, PolicySettings, misapplied, users_of

__all__ = ["COMMON_SETTINGS", "POLICIES", "PolicyEntry", "PolicySettings", "make_policy"]


def _given(**kw: object) -> dict:
    return {k: v for k, v in kw.items() if v is not None}


def _i2acr_config(s: PolicySettings) -> I2ACRConfig:
    return I2ACRConfig(**_given(
        max_iterations=s.max_iterations, stop_translation_m=s.stop_translation_m, stop_rotation_rad=s.stop_rotation_rad,
        scale_route=s.scale_route, init_translation_m=s.init_translation_m, max_step_m=s.max_step_m,
        max_step_rad=s.max_step_rad))


def _i2acr(s: PolicySettings) -> ACRPolicy:
    return I2ACRPolicy(_i2acr_config(s))


def _i2acr_he(s: PolicySettings) -> ACRPolicy:
    return I2ACRHandEyePolicy(_i2acr_config(s))


def _five_point(s: PolicySettings) -> ACRPolicy:
    return FivePointACRPolicy(FivePointACRConfig(**_given(
        max_steps=s.max_iterations, stop_S_m=s.stop_translation_m, stop_angle_rad=s.stop_rotation_rad,
        init_S_m=s.init_step_m, init_angle_bound_rad=s.init_angle_bound_rad)))


@dataclass(frozen=True)
class PolicyEntry:
    """One ACR method: its builder and the PolicySettings fields it reads beyond COMMON_SETTINGS
    (estimation/settings.py METHOD_SETTINGS, which the config reads without importing this)."""

    build: Callable[[PolicySettings], ACRPolicy]
    settings: tuple[str, ...]


# The methods by name (Klipper style: an explicit dict; a new method is one entry here and one
# in METHOD_SETTINGS).
_BUILDERS: Final = {"i2acr": _i2acr, "i2acr-he": _i2acr_he, "5pt-acr": _five_point}
POLICIES: Final[dict[str, PolicyEntry]] = {m: PolicyEntry(_BUILDERS[m], METHOD_SETTINGS[m]) for m in METHOD_SETTINGS}


def make_policy(settings: PolicySettings | str = PolicySettings()) -> ACRPolicy:
    """A fresh policy (policies keep per-inspection history): a method name with its defaults,
    or PolicySettings whose values the config schema checked (daemon/config_schema.py [policy]).
    InputError names an unknown method or a setting the method does not read."""
    if isinstance(settings, str):
        settings = PolicySettings(method=settings)
    entry = POLICIES.get(settings.method)
    if entry is None:
        raise InputError(f"unknown ACR method '{settings.method}' (known: {', '.join(POLICIES)})")
    for name in misapplied(settings):
        raise InputError(f"policy setting {name} applies to method {' or '.join(users_of(name))} only "
                         f"(method is '{settings.method}')")
    return entry.build(settings)
