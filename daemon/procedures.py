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
from typing import Any

from acr.drivers.rig import Rig

from .config import DaemonConfig
from .observer import InspectionObserver
from .records import InspectionResult, ReferenceData


@dataclass(frozen=True)
class Procedures:
    open_store: Callable[[Path], Any]
    build_rig: Callable[[DaemonConfig], Rig]
    make_recorder: Callable[[DaemonConfig, str, str], InspectionObserver | None]   # (config, site, kind)
    capture_reference: Callable[[Rig, str, DaemonConfig, InspectionObserver], ReferenceData]
    # (rig, reference, config, observer, the rig's stored hand-eye estimate or None)
    run_inspection: Callable[[Rig, ReferenceData, DaemonConfig, InspectionObserver, Any], InspectionResult]
    validate: Callable[[DaemonConfig], None] = lambda config: None
    finish_recordings: Callable[[DaemonConfig], list] = lambda config: []   # recordings of a killed daemon
    # (recording path, text, iteration) -> added: the interrupted job's entry in its recording
    mark_interrupted: Callable[[str, str, int], bool] = lambda path, text, iteration: False


def _mark_interrupted(path: str, text: str, iteration: int) -> bool:
    from .recorder import append_entry

    return append_entry(path, text, iteration=iteration, state="aborted at restart")


def _open_store(root: Path):
    from .store import ReferenceStore

    return ReferenceStore(root)


class _SharedRecorderFactory:
    """make_recorder of the real daemon: every recording goes through one long-lived rerun
    stream (created on first use), since rerun-sdk 0.41 keeps ~2 MiB per stream ever opened."""

    def __init__(self) -> None:
        self._stream = None

    def __call__(self, config: DaemonConfig, site: str, kind: str):
        if not config.recording.enabled:
            return None
        from .recorder import RerunRecorder, SharedStream

        if self._stream is None:
            self._stream = SharedStream()
        return RerunRecorder(config.daemon.logs_dir, site, kind, image_max_side=config.recording.image_max_side,
                             live_url=config.recording.live_url, stream=self._stream, close_on_result=False)


def _finish_recordings(config: DaemonConfig) -> list:
    from .recorder import finish_interrupted_recordings

    return finish_interrupted_recordings(config.daemon.logs_dir)


def _build_rig(config: DaemonConfig) -> Rig:
    from acr.daemon.composition import build_rig

    return build_rig(config.rig, base_dir=config.base_dir, source=str(config.source))


def _capture_reference(rig: Rig, site: str, config: DaemonConfig, observer: InspectionObserver) -> ReferenceData:
    from . import inspection

    return inspection.capture_reference(rig, site, inspection_config(config), observer)


def _run_inspection(rig: Rig, reference: ReferenceData, config: DaemonConfig, observer: InspectionObserver,
                    hand_eye=None) -> InspectionResult:
    """``hand_eye``: the rig's stored HandEyeEstimate (daemon/hand_eye.py), or None."""
    from . import inspection

    policy = _make_policy(config)
    policy.seed_hand_eye(hand_eye)
    return inspection.run_inspection(rig, reference, policy, inspection_config(config), observer)


def inspection_config(config: DaemonConfig):
    """daemon/inspection.py's InspectionConfig from [estimation], whose values the config schema
    checked (daemon/config_schema.py); absent keys keep the dataclasses' defaults."""
    from acr.estimation.features import FeatureConfig
    from acr.estimation.i2pe import PoseConfig

    from . import inspection

    e = config.estimation
    parts = {"features": FeatureConfig(**e.features)} if e.features else {}
    parts |= {"pose": PoseConfig(**e.pose)} if e.pose else {}
    return inspection.InspectionConfig(**e.inspection, **parts)


def _make_policy(config: DaemonConfig):
    """A fresh policy from [policy], whose method and values the config schema checked (a
    setting the method does not read too: daemon/config.py), so make_policy has nothing to refuse."""
    from acr.estimation import policies

    return policies.make_policy(config.policy)


def _validate(config: DaemonConfig) -> None:
    inspection_config(config)
    _make_policy(config)


def default_procedures() -> Procedures:
    return Procedures(open_store=_open_store, build_rig=_build_rig, make_recorder=_SharedRecorderFactory(),
                      capture_reference=_capture_reference, run_inspection=_run_inspection,
                      validate=_validate, finish_recordings=_finish_recordings,
                      mark_interrupted=_mark_interrupted)
