"""What the daemon was doing, persisted atomically so a restart after a crash or power loss knows.

One small JSON file in the state directory, replaced with write-to-temp + fsync + rename +
fsync(dir): after a power cut it holds either the old or the new content, never half of each.
A file that does not parse (disk damage) is kept aside as ``*.corrupt`` and treated as unknown.
"""
from __future__ import annotations

import fcntl
import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Final

from acr.fileio.limits import FileKind, read_bounded

from .errors import InstanceLockedError, disk_error

log = logging.getLogger(__name__)

STATE_FILE: Final = "daemon-state.json"
LOCK_FILE: Final = "daemon.lock"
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
    def from_json(d: Any) -> "Activity":
        """Schema and activity must be right; any other field that is damaged (wrong type, not
        finite, absurd) falls back to its default with a warning: the crash record is kept."""
        if not isinstance(d, dict) or d.get("schema") != SCHEMA:
            raise ValueError(f"schema {d.get('schema') if isinstance(d, dict) else None!r} != {SCHEMA}")
        if d.get("activity") not in ACTIVITIES:
            raise ValueError(f"unknown activity {str(d.get('activity'))[:40]!r}")
        fields: dict[str, Any] = {"activity": d["activity"]}
        for name, read in _FIELD_READERS.items():
            if name not in d:
                continue
            try:
                fields[name] = read(d[name])
            except (ValueError, TypeError, OverflowError) as exc:
                log.warning("persisted state: field %r unreadable (%s); default used", name, exc)
        return Activity(**fields)


def _finite(v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"not a finite number: {str(v)[:40]}")
    return float(v)


def _count(v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 2**53:
        raise ValueError(f"not a count: {str(v)[:40]}")
    return v


def _text(v: Any) -> str:
    if not isinstance(v, str) or len(v) > 4096:
        raise ValueError("not a short string")
    return v


def _positions(v: Any) -> dict[str, float]:
    if not isinstance(v, dict) or len(v) > 64:
        raise ValueError("not a table of axis positions")
    return {_text(k): _finite(x) for k, x in v.items()}


_FIELD_READERS: Final[dict[str, Callable[[Any], Any]]] = {
    "site": _text, "job_id": _count, "started": _finite, "pid": _count, "iteration": _count,
    "recording": _text, "axis_positions": _positions, "written": _finite,
}



def atomic_write_json(path: Path, data: dict, *, sync: bool = True) -> None:
    """Replace ``path`` with ``data`` so that a crash leaves the old or the new file, whole.

    ``sync=False`` (progress only) skips both fsyncs: after a power cut the file may be old,
    empty or missing, and readers must treat it as optional."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    payload = json.dumps(data, indent=1, sort_keys=True).encode()
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o640)
        try:
            view = memoryview(payload)
            while view:                          # a short write (nearly full disk) is not the end
                view = view[os.write(fd, view):]
            if sync:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)          # never a .tmp left behind by a failed write
        except OSError:
            pass
        raise disk_error(path, exc) from None
    if not sync:
        return
    try:
        dfd = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError as exc:
        raise disk_error(path.parent, exc) from None


class PersistedState:
    """``<state_dir>/daemon-state.json`` (the job, written durably at its start and end) and
    ``daemon-progress.json`` (its last iteration, written cheaply every iteration: two fsyncs
    per iteration cost ~18 ms here, more than the daemon's whole overhead budget). A crash always
    finds the job; the progress file adds detail when it survived and names the same job."""

    def __init__(self, state_dir: Path) -> None:
        self.path = Path(state_dir) / STATE_FILE
        self.progress_path = Path(state_dir) / PROGRESS_FILE

    def remove_stale_temps(self) -> list[Path]:
        """Call at start, holding the instance lock: a temp file of either state file is then a
        dead daemon's (killed between its write and its rename: the kill -9 matrix found them
        left for good). Returns the files removed."""
        removed = []
        for target in (self.path, self.progress_path):
            for tmp in target.parent.glob(f".{target.name}.*.tmp"):
                if tmp.name == f".{target.name}.{os.getpid()}.tmp":
                    continue
                try:
                    tmp.unlink()
                    removed.append(tmp)
                except IsADirectoryError:
                    log.warning("%s is a directory; left alone", tmp)
                except OSError as exc:
                    log.warning("cannot remove the stale temp file %s: %s", tmp, exc)
        return removed

    def load(self) -> Activity | None:
        """The last persisted activity (with its progress merged in); None when there is none
        or it was unreadable."""
        try:
            raw = read_bounded(self.path, FileKind.STATE)
        except FileNotFoundError:
            return None
        except OSError as exc:                   # a directory, unreadable: set aside, start clean
            return self._set_aside(exc)
        try:
            activity = Activity.from_json(json.loads(raw))
        except (ValueError, TypeError, KeyError, RecursionError) as exc:
            return self._set_aside(exc)
        if activity.activity == "idle":
            return activity
        try:
            progress = Activity.from_json(json.loads(read_bounded(self.progress_path, FileKind.STATE)))
        except FileNotFoundError:
            return activity
        except (OSError, ValueError, TypeError, KeyError, RecursionError) as exc:   # torn by a power cut: only detail lost
            log.warning("progress file %s unreadable (%s); ignored", self.progress_path, exc)
            return activity
        if progress.job_id == activity.job_id and progress.iteration >= activity.iteration:
            return progress
        return activity

    def _set_aside(self, exc: BaseException) -> None:
        aside = self.path.with_name(self.path.name + ".corrupt")
        try:
            if aside.is_dir() and not aside.is_symlink():
                aside = aside.with_name(f"{aside.name}.{int(time.time())}")
            os.replace(self.path, aside)
        except OSError as move_exc:
            raise disk_error(self.path, move_exc) from None
        log.warning("persisted state %s unreadable (%s); kept as %s", self.path, exc, aside)
        return None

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
        try:
            self.progress_path.unlink(missing_ok=True)
        except IsADirectoryError:
            log.warning("progress file %s is a directory; left alone", self.progress_path)


class InstanceLock:
    """``<dir>/daemon.lock`` held with flock(LOCK_EX) for the daemon's lifetime (one in each
    directory it writes, daemon/dirs.py); the kernel drops it when the process dies (kill -9
    included), so a stale file never blocks a start."""

    def __init__(self, path: Path, fd: int) -> None:
        self.path = path
        self._fd = fd

    @classmethod
    def acquire(cls, state_dir: Path, what: str = "state directory") -> "InstanceLock":
        """Take the lock of ``state_dir`` (``what`` names it) before anything else is opened or
        written; InstanceLockedError names the holder's pid when another daemon has it."""
        state_dir = Path(state_dir)
        path = state_dir / LOCK_FILE
        try:
            state_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o640)
        except OSError as exc:
            raise disk_error(path, exc) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise InstanceLockedError(f"another acr daemon (pid {holder}) uses the {what} {state_dir}",
                                      hint=f"one daemon per {what}: stop the other one, or give this one its own") from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError:
            pass                                  # the pid is for people; the lock is what counts
        return cls(path, fd)

    def release(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)                    # closing the fd drops the flock
            self._fd = -1
