"""Typed errors of the daemon layer (config, reference store, control socket, busy).

Each error is one line the CLI prints as ``acr: error: <message>``; the message names the
problem (the config key, the bundle file and what failed) and ends with a short hint of what
to do, kept in ``hint`` as well so the control socket can send it as a separate field.
"""
from __future__ import annotations

import errno


class DaemonError(Exception):
    """Base class of every error a user of the daemon can cause or fix."""

    default_hint = ""

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        self.message = message
        self.hint = self.default_hint if hint is None else hint
        super().__init__(f"{message} (hint: {self.hint})" if self.hint else message)


class ConfigError(DaemonError):
    """A config value is missing, malformed, out of bounds or unknown. ``key`` names it.

    The message is drivers/config_reader.py's one format (``[policy] option 'x' = 3: ...``);
    build one with ``ConfigError.at`` or let a ConfigReader raise it (``error=ConfigError``)."""

    default_hint = "fix the key in the config file; `acr daemon --help` names the file"

    def __init__(self, message: str, key: str = "", *, hint: str | None = None) -> None:
        self.key = key
        super().__init__(message, hint=hint)

    @classmethod
    def at(cls, key: str, problem: str, *, source: str = "", hint: str | None = None) -> "ConfigError":
        from acr.drivers.config_reader import config_message

        return cls(config_message(key, problem, source=source), key, hint=hint)


class StoreError(DaemonError):
    """The reference store cannot do what was asked (unknown site, bad name, I/O failure)."""

    default_hint = "check the store directory (StateDirectory) and `acr sites`"


class CorruptBundleError(StoreError):
    """A stored bundle failed verification. ``path`` names the file, ``check`` what failed:
    'checksum', 'schema version', 'missing member', 'manifest' or 'content'."""

    default_hint = ("the bundle is left untouched for inspection; load an older reference by id "
                    "(`acr history SITE`) or capture a new one")

    def __init__(self, path: str, check: str, detail: str, *, hint: str | None = None) -> None:
        self.path = path
        self.check = check
        super().__init__(f"{path}: {check} failed: {detail}", hint=hint)


class DiskError(StoreError):
    """A write failed for lack of space or a read-only file system. ``path`` names the file,
    ``errno_name`` the cause ('ENOSPC', 'EROFS', 'EDQUOT', ...)."""

    default_hint = "free space on (or remount read-write) the file system holding it; nothing stored was lost"

    def __init__(self, path: str, exc: OSError, *, hint: str | None = None) -> None:
        self.path = path
        self.errno_name = errno.errorcode.get(exc.errno or 0, "EIO")
        super().__init__(f"cannot write {path}: {exc.strerror or exc} ({self.errno_name})", hint=hint)


class FreeSpaceError(DiskError):
    """Refused before a job started: the file system holding ``path`` (the logs or the state
    folder, ``what``) has less free space than [recording] min_free_mb. Kind 'disk' like DiskError."""

    default_hint = ("free space there (`[retention] max_recordings_mb` / `keep_days` bound the recordings), "
                    "or lower [recording] min_free_mb")

    def __init__(self, path: str, what: str, free_mb: float, need_mb: float, *, hint: str | None = None) -> None:
        self.path = path
        self.errno_name = "ENOSPC"
        StoreError.__init__(self, f"{what} folder {path}: {free_mb:.0f} MB free, a job needs at least "
                                  f"{need_mb:.0f} MB ([recording] min_free_mb); nothing was started", hint=hint)


# errors of a write that a person fixes at the disk (space, quota, read-only mount, I/O,
# permissions, a directory where a file belongs): a DiskError naming the file, never "internal"
DISK_ERRNOS = frozenset({errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EIO, errno.EACCES, errno.EPERM,
                         errno.EFBIG, errno.ENOTDIR, errno.EISDIR})


def disk_error(path: object, exc: OSError) -> OSError | DiskError:
    """``exc`` as the DiskError naming ``path`` when a person can fix it at the disk, else as is."""
    return DiskError(str(path), exc) if exc.errno in DISK_ERRNOS else exc


class RequestError(DaemonError):
    """A control-socket request is malformed or unknown (bad JSON, unknown command, bad field)."""

    default_hint = "see `acr --help` for the commands the daemon accepts"


class BusyError(DaemonError):
    """The daemon is running an inspection (or reference capture) and cannot start another."""

    default_hint = "wait for it (`acr status`) or stop it with `acr abort`"


class NotFoundError(DaemonError):
    """What the request names does not exist: an unknown site, a site without a reference, a job."""

    default_hint = "`acr sites` lists the sites and their references"


class FaultStateError(DaemonError):
    """Refused because the daemon is in fault (a person must look at the rig first)."""

    default_hint = "`acr status` names the fault; fix its cause, then `acr clear-fault`"


class ExistsError(DaemonError):
    """The request would replace stored data (a site's current reference) without --force."""

    default_hint = "pass --force to replace it (the old one stays in `acr history SITE`)"


class InspectionAborted(DaemonError):
    """The observer asked to abort (operator abort or shutdown) before a capture or motion."""

    default_hint = "the rig was stopped where it was; start the job again when ready"


class RigCommandError(DaemonError):
    """A commissioning request (daemon/rig_control.py) failed in the rig's drivers; ``kind`` is
    the driver error's class as daemon/faults.py names it ("limit", "device_fault", ...)."""

    def __init__(self, message: str, *, kind: str, hint: str | None = None) -> None:
        self.kind = kind
        super().__init__(message, hint=hint)


class InstanceLockedError(BusyError):
    """Another daemon holds the lock of this state directory."""

    default_hint = "one daemon per state directory: stop the other one (`acr status` names its pid)"


class NotifyError(DaemonError):
    """A notification could not be delivered to $NOTIFY_SOCKET (daemon/sdnotify.py)."""

    default_hint = "check NotifyAccess= and that the service manager is still running"


# ---- the control client's view (daemon/control.py's ControlClient)
class UnreachableError(DaemonError):
    """No daemon can be talked to at the socket path (absent, refused, full, no permission, no reply)."""

    default_hint = "`systemctl status acr` (or start it: `acr daemon --config FILE`), or pass --socket PATH"


class NotRunningError(UnreachableError):
    """No daemon answers at the socket path."""

    default_hint = "start it: `acr daemon --config FILE` (or `systemctl start acr`), or pass --socket PATH"


class BacklogFullError(UnreachableError):
    """The daemon's listen backlog stayed full: overloaded, hung, or flooded with connections."""


class AccessDeniedError(UnreachableError):
    """The socket exists but this user may not connect to it (not in the daemon's group)."""

    default_hint = "join group acr (`sudo usermod -aG acr $USER`, then log in again)"


class ReplyError(DaemonError):
    """The daemon answered a request with an error; ``kind`` is its machine-readable class."""

    def __init__(self, kind: str, message: str, hint: str = "") -> None:
        self.kind = kind
        super().__init__(message, hint=hint)
