"""What the daemon calls to do its work, gathered in one injectable value.

The daemon (daemon/service.py) owns states, threads and persistence; the work itself lives in
other modules: the reference store, the Rerun recorder, the rig factory and the inspection
procedure shared with `acr sim`. ``default_procedures()`` wires the real ones; tests of the
daemon's own logic may pass a ``Procedures`` built on an in-test rig.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from drivers.rig import Rig

from .config import DaemonConfig
from .observer import InspectionObserver
from .records import InspectionResult, ReferenceData


@runtime_checkable
class TwinControls(Protocol):
    """Controls only a simulated rig has (refused on hardware by the daemon)."""

    def set_lighting_epoch(self, epoch: int) -> None: ...

    def disturb(self, seed: int) -> Any: ...


@dataclass(frozen=True)
class Procedures:
    open_store: Callable[[Path], Any]
    build_rig: Callable[[DaemonConfig], Rig]
    make_recorder: Callable[[DaemonConfig, str, str], InspectionObserver | None]   # (config, site, kind)
    capture_reference: Callable[[Rig, str, DaemonConfig, InspectionObserver], ReferenceData]
    run_inspection: Callable[[Rig, ReferenceData, DaemonConfig, InspectionObserver], InspectionResult]
    twin_controls: Callable[[Rig | None], TwinControls | None]


def _open_store(root: Path):
    from .store import ReferenceStore

    return ReferenceStore(root)


def _make_recorder(config: DaemonConfig, site: str, kind: str):
    if not config.recording.enabled:
        return None
    from .recorder import RerunRecorder

    return RerunRecorder(config.daemon.logs_dir, site, kind, image_max_side=config.recording.image_max_side,
                         live_url=config.recording.live_url)


def _build_rig(config: DaemonConfig) -> Rig:
    from drivers.factory import build_rig

    return build_rig(config.rig, base_dir=config.base_dir)


def _twin_controls(rig: Rig | None) -> TwinControls | None:
    return rig if isinstance(rig, TwinControls) else None


def _capture_reference(rig: Rig, site: str, config: DaemonConfig, observer: InspectionObserver) -> ReferenceData:
    from . import inspection

    return inspection.capture_reference(rig, site, inspection_config(config), observer)


def _run_inspection(rig: Rig, reference: ReferenceData, config: DaemonConfig,
                    observer: InspectionObserver) -> InspectionResult:
    from . import inspection

    return inspection.run_inspection(rig, reference, make_policy(config), inspection_config(config), observer)


def inspection_config(config: DaemonConfig):
    """The procedure's own config value built from [estimation] and [policy]."""
    from . import inspection

    return inspection.InspectionConfig()


def make_policy(config: DaemonConfig):
    """A fresh policy (policies keep per-inspection history) from [policy]; unset keys keep the
    policy's own defaults."""
    from estimation import acr_policy

    p = config.policy
    if p.method == "i2acr":
        kw = {"max_iterations": p.max_iterations, "stop_translation_m": p.stop_translation_m,
              "stop_rotation_rad": p.stop_rotation_rad, "scale_route": p.scale_route,
              "init_translation_m": p.init_translation_m}
        return acr_policy.I2ACRPolicy(acr_policy.I2ACRConfig(**{k: v for k, v in kw.items() if v is not None}))
    kw = {"max_steps": p.max_iterations, "stop_S_m": p.stop_translation_m, "stop_angle_rad": p.stop_rotation_rad,
          "init_S_m": p.init_step_m, "init_angle_bound_rad": p.init_angle_bound_rad}
    return acr_policy.FivePointACRPolicy(acr_policy.FivePointACRConfig(**{k: v for k, v in kw.items() if v is not None}))


def default_procedures() -> Procedures:
    return Procedures(open_store=_open_store, build_rig=_build_rig, make_recorder=_make_recorder,
                      capture_reference=_capture_reference, run_inspection=_run_inspection,
                      twin_controls=_twin_controls)
