"""The directories a daemon writes (state, logs, runtime), claimed by one daemon at a time.

Each is created if absent, checked to be a usable directory, and locked: ``daemon.lock`` in it
held with flock (daemon/persist.py InstanceLock) for the daemon's lifetime. A second daemon that
shares any of them (its own state directory but the same logs directory truncated the first's
live recording) stops at start with InstanceLockedError naming the directory and the
holder's pid, before it opens a device, a recording or the socket. A path that cannot serve
(a file, not writable, under /proc) is a ConfigError naming the key: exit 78, not a traceback.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final

from .config import DaemonSection, ENV_DIRS
from .errors import ConfigError, DiskError
from .persist import InstanceLock

# config key -> what the messages call it
DIRECTORY_KEYS: Final = {"state_dir": "state directory", "logs_dir": "logs directory", "runtime_dir": "runtime directory"}


def _where(key: str) -> str:
    env = ENV_DIRS[key]
    return f" (from ${env})" if os.environ.get(env) else ""


def check_not_a_file(path: Path, key: str) -> None:
    """ConfigError naming ``key`` when ``path`` exists but is not a directory (creates nothing:
    `acr config check` calls it too)."""
    if path.exists() and not path.is_dir():
        raise ConfigError(f"[daemon] {key}{_where(key)}: the {DIRECTORY_KEYS[key]} {path} is a file, not a directory",
                          f"daemon.{key}", hint="point it at a directory (or remove the file)")


def usable_directory(path: Path, key: str) -> Path:
    """``path`` created if absent and checked to be a directory; ConfigError naming ``key`` if not."""
    what = DIRECTORY_KEYS[key]
    check_not_a_file(path, key)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"[daemon] {key}{_where(key)}: cannot create the {what} {path}: {exc.strerror}",
                          f"daemon.{key}", hint="point it at a writable directory on a real file system") from None
    return path


@dataclass
class DirectoryLocks:
    """The locks of every directory one daemon writes; ``release`` drops them all (idempotent)."""

    locks: list[InstanceLock] = field(default_factory=list)

    def release(self) -> None:
        while self.locks:
            self.locks.pop().release()


def claim_directories(section: DaemonSection) -> DirectoryLocks:
    """Create, check and lock the state, logs and runtime directories (one lock per distinct
    directory: two keys naming one directory share its lock). On any refusal the locks already
    taken are released and the error raised."""
    held = DirectoryLocks()
    seen: set[Path] = set()
    try:
        for key, what in DIRECTORY_KEYS.items():
            path = usable_directory(Path(getattr(section, key)), key)
            real = path.resolve()
            if real in seen:
                continue
            seen.add(real)
            try:
                held.locks.append(InstanceLock.acquire(path, what))
            except (OSError, DiskError) as exc:      # no lock file: not writable, not a real file system
                why = exc.message if isinstance(exc, DiskError) else exc.strerror or str(exc)
                raise ConfigError(f"[daemon] {key}{_where(key)}: cannot write in the {what} {path}: {why}",
                                  f"daemon.{key}",
                                  hint="point it at a writable directory on a real file system") from None
    except BaseException:
        held.release()
        raise
    return held
