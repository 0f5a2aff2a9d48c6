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


def atomic_write_json(path: Path, data: dict, *, durable: bool = True) -> None:
    """Replace ``path`` with ``data`` so that a crash leaves the old or the new file, whole.

    ``durable=False`` skips the directory fsync: after a power cut the rename may be lost and
    the old (whole) file found instead. Used for progress updates, whose loss costs only detail."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    payload = json.dumps(data, indent=1, sort_keys=True).encode()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o640)
    try:
        os.write(fd, payload)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    if not durable:
        return
    dfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


class PersistedState:
    """Reads and writes ``<state_dir>/daemon-state.json``. Owned by the daemon's main loop."""

    def __init__(self, state_dir: Path) -> None:
        self.path = Path(state_dir) / STATE_FILE

    def load(self) -> Activity | None:
        """The last persisted activity; None when there is none or it was unreadable."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None
        try:
            return Activity.from_json(json.loads(raw))
        except (ValueError, TypeError, KeyError) as exc:
            aside = self.path.with_name(self.path.name + ".corrupt")
            os.replace(self.path, aside)
            log.warning("persisted state %s unreadable (%s); kept as %s", self.path, exc, aside)
            return None

    def save(self, activity: Activity, *, durable: bool = True) -> None:
        """``durable=False`` for progress within a job (see atomic_write_json): the job's start
        and end are always saved durably, so a crash always finds the job that was running."""
        stamped = Activity(**{**asdict(activity), "written": time.time(), "pid": os.getpid()})
        atomic_write_json(self.path, stamped.to_json(), durable=durable)

    def clear(self) -> None:
        self.save(Activity())
