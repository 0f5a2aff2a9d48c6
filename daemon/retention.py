"""Retention: old inspection results and their recordings are deleted ([retention] keys), and
the disk the daemon writes to is watched.

A result older than ``keep_days`` (a site's own ``[sites.NAME] keep_days`` when it has one)
goes unless it is among its site's newest ``keep_min_results``; its recording goes with it. An
inspection recording no kept result names (a job that stored no result, a result removed
before) goes by the file's age alone. Then ``max_recordings_mb`` caps the recordings' total
size: the oldest inspection recordings go first, each site's newest one stays (its result stays
too: results are small, and `acr history` says the recording was deleted). References and
reference recordings are never deleted: they are the baseline later inspections compare with.
``keep_days = 0`` and ``max_recordings_mb = 0`` keep everything (the defaults). The daemon
applies it at start and after every inspection (daemon/job_runner.py).

``check_free_space`` is the guard the daemon runs before it accepts a job: a job it could not
record (or whose result it could not store) is refused with a FreeSpaceError (kind 'disk', exit
code 8) naming the file system, rather than run half-recorded. ``disk_figures`` is what
`acr status` shows.
"""
from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from acr.fileio.limits import FileKind, read_bounded

from .config import RetentionSection, SiteSection
from .errors import DaemonError, FreeSpaceError

log = logging.getLogger(__name__)

DAY_S: Final = 86400.0
INSPECTION_RECORDING_GLOB: Final = "*-inspection-*.rrd"      # daemon/recorder.py recording_name
RECORDING_GLOB: Final = "*.rrd"
MB: Final = 1_000_000


@dataclass(frozen=True)
class RetentionReport:
    results: tuple[str, ...]            # "<site>/<result id>"
    recordings: tuple[Path, ...]


def _recording_of(result_path: str) -> str:
    try:
        return str(json.loads(read_bounded(Path(result_path) / "result.json", FileKind.BUNDLE_JSON)).get("recording") or "")
    except (OSError, ValueError):
        return ""


def _site_of_recording(path: Path) -> str:
    """<site>-inspection-<time>[-n].rrd (daemon/recorder.py recording_name) -> site."""
    return path.name.rpartition("-inspection-")[0]


def apply_retention(store, logs_dir: Path, rule: RetentionSection, *, now: float | None = None,
                    sites: Mapping[str, SiteSection] | None = None) -> RetentionReport:
    """Delete what ``rule`` (and each site's own keep_days in ``sites``) no longer keeps, then
    enforce the size cap; returns what was deleted. Never raises for one file or bundle that
    cannot be removed (logged; retried at the next application)."""
    sites = sites or {}
    days = {name: s.keep_days for name, s in sites.items() if s.keep_days is not None}
    now = time.time() if now is None else now
    removed_results: list[str] = []
    removed_recordings: list[Path] = []
    if rule.keep_days > 0 or any(d > 0 for d in days.values()):
        removed_results, removed_recordings = _by_age(store, Path(logs_dir), rule, days, now)
    if rule.max_recordings_mb > 0:
        removed_recordings += _by_size(Path(logs_dir), rule.max_recordings_mb * MB)
    if removed_results or removed_recordings:
        log.info("retention: deleted %d results and %d recordings (keep_days %d%s, cap %s)",
                 len(removed_results), len(removed_recordings), rule.keep_days,
                 "".join(f", {n} {d}" for n, d in sorted(days.items())),
                 f"{rule.max_recordings_mb} MB" if rule.max_recordings_mb else "none")
    return RetentionReport(tuple(removed_results), tuple(removed_recordings))


def _by_age(store, logs_dir: Path, rule: RetentionSection, days: Mapping[str, int],
            now: float) -> tuple[list[str], list[Path]]:
    def cutoff(site: str) -> float:
        keep = days.get(site, rule.keep_days)
        return -1.0 if keep <= 0 else now - keep * DAY_S      # -1: nothing is older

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
        site_cutoff = cutoff(site)
        for r in results:
            recording = _recording_of(r.path)
            if r.id in protected or r.problem or r.started >= site_cutoff:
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
    for path in sorted(logs_dir.glob(INSPECTION_RECORDING_GLOB)):
        try:
            if path.resolve() in kept_recordings or path.stat().st_mtime >= cutoff(_site_of_recording(path)):
                continue
            path.unlink()
            removed_recordings.append(path)
        except OSError as exc:
            log.warning("retention: cannot delete recording %s: %s", path, exc)
    return removed_results, removed_recordings


def _by_size(logs_dir: Path, cap_bytes: int) -> list[Path]:
    """Oldest inspection recordings first until every recording together fits ``cap_bytes``;
    each site's newest inspection recording and every reference recording stay."""
    sizes: dict[Path, tuple[float, int]] = {}
    for path in logs_dir.glob(RECORDING_GLOB):
        try:
            st = path.stat()
        except OSError:
            continue
        sizes[path] = (st.st_mtime, st.st_size)
    total = sum(size for _, size in sizes.values())
    if total <= cap_bytes:
        return []
    inspections = sorted((p for p in sizes if "-inspection-" in p.name), key=lambda p: sizes[p][0])
    newest = {_site_of_recording(p): p for p in inspections}        # the last one per site wins
    removed: list[Path] = []
    for path in inspections:
        if total <= cap_bytes:
            break
        if newest.get(_site_of_recording(path)) == path:
            continue
        try:
            path.unlink()
        except OSError as exc:
            log.warning("retention: cannot delete recording %s: %s", path, exc)
            continue
        total -= sizes[path][1]
        removed.append(path)
    if total > cap_bytes:
        log.warning("retention: recordings in %s take %.1f MB, over the %.1f MB cap, with only each site's "
                    "newest inspection and the reference recordings left", logs_dir, total / MB, cap_bytes / MB)
    return removed


def recordings_size(logs_dir: Path) -> tuple[int, int]:
    """(number, total bytes) of the recordings in ``logs_dir``."""
    n = total = 0
    for path in Path(logs_dir).glob(RECORDING_GLOB):
        try:
            total += path.stat().st_size
            n += 1
        except OSError:
            continue
    return n, total


def check_free_space(folders: Mapping[str, Path], min_free_mb: int) -> None:
    """FreeSpaceError when a file system holding one of ``folders`` (what -> path) has less than
    ``min_free_mb`` free; 0 turns the guard off. A folder that cannot be measured is let through
    (its first write names the problem: DiskError)."""
    if min_free_mb <= 0:
        return
    for what, folder in folders.items():
        try:
            free = shutil.disk_usage(folder).free
        except OSError:
            continue
        if free < min_free_mb * MB:
            raise FreeSpaceError(str(folder), what, free / MB, float(min_free_mb))


def disk_figures(logs_dir: Path, state_dir: Path, rule: RetentionSection, min_free_mb: int) -> dict:
    """What `acr status` shows of the disk: free and total MB of the logs and state file systems,
    the recordings' number and size, the cap and the free-space guard."""
    out: dict = {"min_free_mb": min_free_mb, "max_recordings_mb": rule.max_recordings_mb}
    for what, folder in (("logs", Path(logs_dir)), ("state", Path(state_dir))):
        try:
            u = shutil.disk_usage(folder)
            out[what] = {"path": str(folder), "free_mb": round(u.free / MB, 1), "total_mb": round(u.total / MB, 1)}
        except OSError as exc:
            out[what] = {"path": str(folder), "error": exc.strerror or str(exc)}
    n, total = recordings_size(Path(logs_dir))
    out["recordings"] = {"count": n, "size_mb": round(total / MB, 2)}
    return out
