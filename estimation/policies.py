"""The ACR methods by name and their settings: the one registry the daemon config, `acr sim`
and the benchmarks build a policy from (estimation/acr_policy.py has the policies themselves)."""
from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

from .acr_policy import ACRPolicy, FivePointACRConfig, FivePointACRPolicy, I2ACRConfig, I2ACRPolicy
from .errors import InputError
from .hand_eye_policy import I2ACRHandEyePolicy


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


COMMON_SETTINGS = ("max_iterations", "stop_translation_m", "stop_rotation_rad")


@dataclass(frozen=True)
class PolicyEntry:
    """One ACR method: its builder and the PolicySettings fields it reads beyond COMMON_SETTINGS."""

    build: Callable[[PolicySettings], ACRPolicy]
    settings: tuple[str, ...]


# The methods by name (Klipper style: an explicit dict; a new method is one entry).
POLICIES: dict[str, PolicyEntry] = {
    "i2acr": PolicyEntry(_i2acr, ("scale_route", "init_translation_m", "max_step_m", "max_step_rad")),
    "i2acr-he": PolicyEntry(_i2acr_he, ("scale_route", "init_translation_m", "max_step_m", "max_step_rad")),
    "5pt-acr": PolicyEntry(_five_point, ("init_step_m", "init_angle_bound_rad")),
}


def make_policy(settings: PolicySettings | str = PolicySettings()) -> ACRPolicy:
    """A fresh policy (policies keep per-inspection history): a method name with its defaults,
    or PolicySettings. InputError names an unknown method, a setting the method does not read,
    or a bad value."""
    if isinstance(settings, str):
        settings = PolicySettings(method=settings)
    entry = POLICIES.get(settings.method)
    if entry is None:
        raise InputError(f"unknown ACR method '{settings.method}' (known: {', '.join(POLICIES)})")
    for f in dataclasses.fields(PolicySettings):
        if f.name not in ("method", *COMMON_SETTINGS, *entry.settings) and getattr(settings, f.name) is not None:
            users = [m for m, e in POLICIES.items() if f.name in e.settings]
            raise InputError(f"policy setting {f.name} applies to method {' or '.join(users)} only "
                             f"(method is '{settings.method}')")
    return entry.build(settings)
