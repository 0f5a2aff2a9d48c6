"""The daemon's one TOML config file, validated at start into frozen dataclasses.

Every option is read once, here, through the one config reader (drivers/config_reader.py) with
the type, bounds and default the schema declares for it (daemon/config_schema.py, their one
owner); an unknown section or key is a ConfigError naming its key path
(``[policy] option 'max_iteration' = 3: unknown key 'max_iteration' (did you mean 'max_iterations'? ...)``). Units at this edge carry their names
(``stop_translation_mm``, ``safe_pose = { x_mm = 0, pan_deg = 0 }``); the dataclasses hold SI.
The [rig] table is handed unchanged to ``daemon.composition.build_rig``, which validates its own keys.

Directories: $STATE_DIRECTORY / $LOGS_DIRECTORY / $RUNTIME_DIRECTORY (set by systemd from
StateDirectory= etc.) win; otherwise the config's value, relative to the config file; otherwise
a default relative to the config file (``state``, ``logs``, ``run``).
"""
from __future__ import annotations

import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from acr.drivers.axis import AxisTravel
from acr.drivers.config_reader import ConfigReader, config_message
from acr.estimation.settings import PolicySettings, misapplied, users_of
from acr.fileio.limits import FileKind, read_bounded

from . import config_schema as schema
from .errors import ConfigError
from .fleet.settings import FleetSection, parse_fleet
from .schedule import schedule_problem

SOCKET_NAME: Final = "control.sock"
# the same rule as the reference store (daemon/store.py SITE_NAME): the name is a directory
SITE_NAME_RE: Final = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
# OnCalendar= expressions (systemd.time(7)): letters, digits, and * , . - : / ~ .. and spaces.
ONCALENDAR_RE: Final = re.compile(r"^[A-Za-z0-9*,.:/~ _+-]{1,128}$")
# A safe pose at the very edge of travel is allowed: the drivers' round-off tolerance
# (drivers/kinematics.py LIMIT_TOL_M / LIMIT_TOL_RAD), m or rad.
SAFE_POSE_TOL: Final = 1e-9

ENV_DIRS: Final = {"state_dir": "STATE_DIRECTORY", "logs_dir": "LOGS_DIRECTORY", "runtime_dir": "RUNTIME_DIRECTORY"}


@dataclass(frozen=True)
class DaemonSection:
    state_dir: Path
    logs_dir: Path
    runtime_dir: Path
    queue_inspections: bool          # False: a second inspection request is refused (BusyError)
    max_queue: int                   # queued inspections kept when queue_inspections is true
    safe_pose: dict[str, float]      # axis -> SI position to return to after a crash ({} = just stop)
    max_clients: int                 # control requests handled at once (worker threads; connections: control.MAX_CONNECTIONS)
    client_timeout_s: float          # one request's deadline from its first byte; also the idle timeout
    safe_pose_keys: dict[str, str] = field(default_factory=dict)   # axis -> its key as written ("x_mm")

    @property
    def socket_path(self) -> Path:
        return self.runtime_dir / SOCKET_NAME


@dataclass(frozen=True)
class EstimationSection:
    """Options of daemon/inspection.py's InspectionConfig given in [estimation], already typed
    and bounded (SI); an option absent here keeps the dataclass's own default (one place).
    ``features`` / ``pose``: options of estimation.features.FeatureConfig and
    estimation.i2pe.PoseConfig from [estimation.features] / [estimation.pose]."""

    inspection: dict[str, Any] = field(default_factory=dict)
    features: dict[str, Any] = field(default_factory=dict)
    pose: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class RecordingSection:
    enabled: bool
    image_max_side: int
    live_url: str
    # the free-space guard (daemon/retention.py check_free_space): no job starts with less free
    # on the logs or state file system; 0 turns it off
    min_free_mb: int = schema.BY_KEY["recording.min_free_mb"].default


@dataclass(frozen=True)
class RetentionSection:
    """What the daemon deletes (daemon/retention.py): results and inspection recordings older
    than ``keep_days`` (0: never), except each site's newest ``keep_min_results`` results."""

    keep_days: int
    keep_min_results: int
    # total size cap of the logs folder's recordings (0: none): the oldest inspection recordings go first
    max_recordings_mb: int = schema.BY_KEY["retention.max_recordings_mb"].default


@dataclass(frozen=True)
class SiteSection:
    name: str
    note: str
    schedule: str                    # systemd OnCalendar expression ("" = on demand only)
    keep_days: int | None = None     # this site's [retention] keep_days (None: the global one)


@dataclass(frozen=True)
class DaemonConfig:
    source: Path                     # the config file
    daemon: DaemonSection
    estimation: EstimationSection
    policy: PolicySettings
    recording: RecordingSection
    rig: dict[str, Any]
    sites: dict[str, SiteSection] = field(default_factory=dict)
    retention: RetentionSection = field(default_factory=lambda: RetentionSection(**schema.defaults("retention")))
    fleet: FleetSection | None = None           # [fleet]: events and artifacts to the fleet's broker and store

    @property
    def base_dir(self) -> Path:
        return self.source.parent



def _reader(data: Any, path: str, src: str) -> ConfigReader:
    return ConfigReader(data, path, source=src, error=ConfigError)


def _directory(reader: ConfigReader, name: str, base: Path, env: Mapping[str, str]) -> Path:
    configured = schema.read(reader, schema.BY_KEY[f"daemon.{name}"])
    from_env = env.get(ENV_DIRS[name], "")
    if from_env:
        # systemd passes a colon-separated list when several directories are configured: the first is ours
        return Path(from_env.split(":")[0])
    p = Path(configured).expanduser()
    return p if p.is_absolute() else (base / p)


def check_safe_pose(cfg: "DaemonConfig", axes: Mapping[str, AxisTravel | None]) -> None:
    """Every daemon.safe_pose key against the rig's axes: the axis exists, the unit is its kind's
    (``x_deg`` on a linear axis was taken as 0.17 m), the value lies within its travel.
    Run by `acr config check` (axes from the dry rig read) and at daemon start (from the rig);
    an axis given as None (a rig that does not report its axes) is checked by name only."""
    names = ", ".join(n if a is None else f"{n} ({a.kind.value})" for n, a in axes.items())
    for axis, value in cfg.daemon.safe_pose.items():
        key = cfg.daemon.safe_pose_keys.get(axis, "")        # "" when built in code, already SI
        unit = key.rpartition("_")[2]
        path, shown = f"daemon.safe_pose.{key or axis}", value / schema.POSE_UNITS.get(unit, 1.0)
        a = axes.get(axis)
        if axis not in axes:
            problem = f"not an axis of the rig (axes: {names})"
        elif a is None:
            continue
        elif unit and unit not in a.units:
            problem = f"axis {axis} is {a.kind.value}: its unit is {' or '.join(a.units)}, not {unit}"
        elif not a.limits.contains(value, SAFE_POSE_TOL):
            problem = (f"outside the travel of axis {axis} [{a.to_edge(a.limits.low):g}, "
                       f"{a.to_edge(a.limits.high):g}] {a.units[0]}")
        else:
            continue
        raise ConfigError(config_message(path, problem, value=shown, source=str(cfg.source)), path)


def _daemon(reader: ConfigReader, base: Path, env: Mapping[str, str]) -> DaemonSection:
    dirs = {name: _directory(reader, name, base, env) for name in ENV_DIRS}
    values = schema.read_table(reader, "daemon", skip=ENV_DIRS)
    safe_pose, safe_pose_keys = values.pop("safe_pose")
    section = DaemonSection(**dirs, **values, safe_pose=safe_pose, safe_pose_keys=safe_pose_keys)
    reader.check_unknown()
    # AF_UNIX paths are limited to 107 bytes on Linux; say so now rather than at bind()
    if len(os.fsencode(section.socket_path)) > 107:
        raise reader.error("runtime_dir", f"socket path {section.socket_path} is longer than 107 bytes")
    return section


def _estimation(reader: ConfigReader) -> EstimationSection:
    """[estimation] and its [estimation.features] / [estimation.pose]: the options given, by the
    field names of InspectionConfig, FeatureConfig and PoseConfig (absent: their defaults)."""
    section = EstimationSection(inspection=schema.read_table(reader, "estimation"),
                                features=_subtable(reader, "features"), pose=_subtable(reader, "pose"))
    reader.check_unknown()
    return section


def _subtable(reader: ConfigReader, name: str) -> dict[str, Any]:
    sub = reader.getsection(name, {})
    values = schema.read_table(sub, sub.path)
    sub.check_unknown()
    return values


def _policy(reader: ConfigReader) -> PolicySettings:
    """[policy] into estimation.settings.PolicySettings; absent keys keep the policy's defaults.
    A key the method does not read is an error naming the methods that do."""
    values = schema.read_table(reader, "policy")
    section = PolicySettings(**values)
    for name in misapplied(section):
        key = next(o.name for o in schema.options_of("policy") if o.field == name)
        raise reader.error(key, f"applies to method {' or '.join(users_of(name))} only "
                                f"(method is '{section.method}')", reader.get(key))
    reader.check_unknown()
    return section


def _recording(reader: ConfigReader) -> RecordingSection:
    section = RecordingSection(**schema.read_table(reader, "recording"))
    reader.check_unknown()
    return section


def _retention(reader: ConfigReader) -> RetentionSection:
    section = RetentionSection(**schema.read_table(reader, "retention"))
    reader.check_unknown()
    return section


def _sites(top: ConfigReader) -> dict[str, SiteSection]:
    sites: dict[str, SiteSection] = {}
    for name in top.options():
        if not SITE_NAME_RE.match(name):
            raise top.error(name, "site names are 1-64 characters of letters, digits, '_', '-'")
        site = top.getsection(name)
        values = schema.read_table(site, f"sites.{schema.EXAMPLE_SITE}")
        schedule = values["schedule"]
        if schedule and not ONCALENDAR_RE.match(schedule):
            raise site.error("schedule", "not an OnCalendar expression (systemd.time(7))", schedule)
        problem = schedule_problem(schedule)       # systemd's own parser, where installed
        if problem:
            raise site.error("schedule", problem, schedule)
        sites[name] = SiteSection(name=name, **values)
        site.check_unknown()
    return sites


def parse_config(data: dict, source: Path, env: Mapping[str, str] | None = None) -> DaemonConfig:
    """Validate an already-parsed TOML document (``source`` anchors relative paths)."""
    env = os.environ if env is None else env
    top = _reader(data, "", str(source))
    if not top.has("rig"):
        raise top.error("rig", "missing: the [rig] table says which rig to drive (type = ...)")
    cfg = DaemonConfig(
        source=source,
        daemon=_daemon(top.getsection("daemon", {}), source.parent, env),
        estimation=_estimation(top.getsection("estimation", {})),
        policy=_policy(top.getsection("policy", {})),
        recording=_recording(top.getsection("recording", {})),
        retention=_retention(top.getsection("retention", {})),
        # daemon.composition.build_rig reads [rig] with the same reader (and the drivers' error class)
        rig=dict(top.getsection("rig").data),
        sites=_sites(top.getsection("sites", {})),
        fleet=parse_fleet(top.getsection("fleet"), source.parent, env) if top.has("fleet") else None,
    )
    top.check_unknown()
    return cfg


def load_config(path: str | Path, env: Mapping[str, str] | None = None) -> DaemonConfig:
    """Read and validate one TOML file; ConfigError names the key path (or the TOML syntax error)."""
    source = Path(path).expanduser().resolve()
    try:
        data = tomllib.loads(read_bounded(source, FileKind.CONFIG).decode("utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{source} does not exist", "(file)") from None
    except OSError as exc:
        raise ConfigError(f"cannot read {source}: {exc.strerror}", "(file)") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{source}: not UTF-8 text (byte {exc.start}: {exc.reason}); a config is UTF-8 TOML",
                          "(encoding)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML (syntax): {exc}", "(syntax)") from None
    return parse_config(data, source, env)
