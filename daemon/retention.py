"""Retention: old inspection results and their recordings are deleted ([retention] keys).

A result older than ``keep_days`` goes unless it is among its site's newest
``keep_min_results``; its recording goes with it. An inspection recording no kept result names
(a job that stored no result, a result removed before) goes by the file's age alone. References
and reference recordings are never deleted: they are the baseline later inspections compare
with. ``keep_days = 0`` keeps everything (the default). The daemon applies it at start and
after every inspection (daemon/service.py).
"""
from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from .config import RetentionSection
from .errors import DaemonError

log = logging.getLogger(__name__)

DAY_S: Final = 86400.0
INSPECTION_RECORDING_GLOB: Final = "*-inspection-*.rrd"      # daemon/recorder.py recording_name


@dataclass(frozen=True)
class RetentionReport:
    results: tuple[str, ...]            # "<site>/<result id>"
    recordings: tuple[Path, ...]


def _recording_of(result_path: str) -> str:
    try:
        with open(Path(result_path) / "result.json", "rb") as f:
            return str(json.load(f).get("recording") or "")
    except (OSError, ValueError):
        return ""


def apply_retention(store, logs_dir: Path, rule: RetentionSection, *, now: float | None = None) -> RetentionReport:
    """Delete what ``rule`` no longer keeps; returns what was deleted. Never raises for one
    file or bundle that cannot be removed (logged; retried at the next application)."""
    if rule.keep_days <= 0:
        return RetentionReport((), ())
    now = time.time() if now is None else now
    cutoff = now - rule.keep_days * DAY_S
    removed_results: list[str] = []
    removed_recordings: list[Path] = []
    kept_recordings: set[Path] = set()
    for site in store.list_sites():
        try:
            results = store.results(site)               # oldest first
        except DaemonError as exc:
            log.warning("retention: cannot list the results of %s: %s", site, exc)
            continue
        protected = {r.id for r in results[-rule.keep_min_results:]}
        for r in results:
            recording = _recording_of(r.path)
            if r.id in protected or r.problem or r.started >= cutoff:
                if recording:
                    kept_recordings.add(Path(recording).resolve())
                continue
            try:
                store.delete_result(site, r.id)
                removed_results.append(f"{site}/{r.id}")
            except (DaemonError, OSError) as exc:
                log.warning("retention: cannot delete result %s/%s: %s", site, r.id, exc)
                if recording:
                    kept_recordings.add(Path(recording).resolve())
    for path in sorted(Path(logs_dir).glob(INSPECTION_RECORDING_GLOB)):
        try:
            if path.resolve() in kept_recordings or path.stat().st_mtime >= cutoff:
                continue
            path.unlink()
            removed_recordings.append(path)
        except OSError as exc:
            log.warning("retention: cannot delete recording %s: %s", path, exc)
    if removed_results or removed_recordings:
        log.info("retention: deleted %d results and %d recordings older than %d days",
                 len(removed_results), len(removed_recordings), rule.keep_days)
    return RetentionReport(tuple(removed_results), tuple(removed_recordings))
