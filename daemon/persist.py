"""What the daemon was doing, persisted atomically so a restart after a crash or power loss knows.

One small JSON file in the state directory, replaced with write-to-temp + fsync + rename +
fsync(dir): after a power cut it holds either the old or the new content, never half of each.
A file that does not parse (disk damage) is kept aside as ``*.corrupt`` and treated as unknown.
"""
from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Final

log = logging.getLogger(__name__)

STATE_FILE: Final = "daemon-state.json"
PROGRESS_FILE: Final = "daemon-progress.json"
SCHEMA: Final = 1
ACTIVITIES: Final = ("idle", "capturing_reference", "inspecting")


@dataclass(frozen=True)
class Activity:
    """The job in progress (or 'idle'). ``started``: unix time; ``iteration``: last completed."""

    activity: str = "idle"
    site: str = ""
    job_id: int = 0
    started: float = 0.0
    pid: int = 0
    iteration: int = 0
    recording: str = ""
    axis_positions: dict[str, float] = field(default_factory=dict)   # SI, last known
    written: float = 0.0

    def to_json(self) -> dict:
        return {"schema": SCHEMA, **asdict(self)}

    @staticmethod
    def from_json(d: dict) -> "Activity":
        if not isinstance(d, dict) or d.get("schema") != SCHEMA:
            raise ValueError(f"schema {d.get('schema') if isinstance(d, dict) else None!r} != {SCHEMA}")
        if d.get("activity") not in ACTIVITIES:
            raise ValueError(f"unknown activity {d.get('activity')!r}")
        return Activity(
            activity=str(d["activity"]), site=str(d.get("site", "")), job_id=int(d.get("job_id", 0)),
            started=float(d.get("started", 0.0)), pid=int(d.get("pid", 0)),
            iteration=int(d.get("iteration", 0)), recording=str(d.get("recording", "")),
            axis_positions={str(k): float(v) for k, v in dict(d.get("axis_positions", {})).items()},
            written=float(d.get("written", 0.0)),
        )


def atomic_write_json(path: Path, data: dict, *, sync: bool = True) -> None:
    """Replace ``path`` with ``data`` so that a crash leaves the old or the new file, whole.

    ``sync=False`` (progress only) skips both fsyncs: after a power cut the file may be old,
    empty or missing, and readers must treat it as optional."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    payload = json.dumps(data, indent=1, sort_keys=True).encode()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o640)
    try:
        os.write(fd, payload)
        if sync:
            os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    if not sync:
        return
    dfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


class PersistedState:
    """``<state_dir>/daemon-state.json`` (the job, written durably at its start and end) and
    ``daemon-progress.json`` (its last iteration, written cheaply every iteration: two fsyncs
    per iteration cost ~18 ms here, more than the daemon's whole overhead budget). A crash always
    finds the job; the progress file adds detail when it survived and names the same job."""

    def __init__(self, state_dir: Path) -> None:
        self.path = Path(state_dir) / STATE_FILE
        self.progress_path = Path(state_dir) / PROGRESS_FILE

    def load(self) -> Activity | None:
        """The last persisted activity (with its progress merged in); None when there is none
        or it was unreadable."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None
        try:
            activity = Activity.from_json(json.loads(raw))
        except (ValueError, TypeError, KeyError) as exc:
            aside = self.path.with_name(self.path.name + ".corrupt")
            os.replace(self.path, aside)
            log.warning("persisted state %s unreadable (%s); kept as %s", self.path, exc, aside)
            return None
        if activity.activity == "idle":
            return activity
        try:
            progress = Activity.from_json(json.loads(self.progress_path.read_bytes()))
        except FileNotFoundError:
            return activity
        except (ValueError, TypeError, KeyError) as exc:     # torn by a power cut: only detail lost
            log.warning("progress file %s unreadable (%s); ignored", self.progress_path, exc)
            return activity
        if progress.job_id == activity.job_id and progress.iteration >= activity.iteration:
            return progress
        return activity

    def save(self, activity: Activity) -> None:
        """Durable: the start and the end of every job."""
        atomic_write_json(self.path, self._stamped(activity).to_json(), sync=True)

    def save_progress(self, activity: Activity) -> None:
        """Cheap, not durable: the job's progress after each iteration."""
        atomic_write_json(self.progress_path, self._stamped(activity).to_json(), sync=False)

    @staticmethod
    def _stamped(activity: Activity) -> Activity:
        return Activity(**{**asdict(activity), "written": time.time(), "pid": os.getpid()})

    def clear(self, *, sync: bool = True) -> None:
        atomic_write_json(self.path, self._stamped(Activity()).to_json(), sync=sync)
        self.progress_path.unlink(missing_ok=True)
