"""The daemon's one TOML config file, validated at start into frozen dataclasses.

Every option is read once, here, with its bounds, through the one config reader
(drivers/config_reader.py); an unknown section or key is a ConfigError naming its key path
(``[policy] option 'max_iteration' = 3: unknown key 'max_iteration' (did you mean 'max_iterations'? ...)``). Units at this edge carry their names
(``stop_translation_mm``, ``safe_pose = { x_mm = 0, pan_deg = 0 }``); the dataclasses hold SI.
The [rig] table is handed unchanged to ``daemon.composition.build_rig``, which validates its own keys.

Directories: $STATE_DIRECTORY / $LOGS_DIRECTORY / $RUNTIME_DIRECTORY (set by systemd from
StateDirectory= etc.) win; otherwise the config's value, relative to the config file; otherwise
a default relative to the config file (``state``, ``logs``, ``run``).
"""
from __future__ import annotations

import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from acr.drivers.axis import AxisTravel
from acr.drivers.config_reader import ConfigReader, config_message
from acr.estimation.file_limits import FileKind, read_bounded
from acr.estimation.policies import POLICIES, PolicySettings

from .errors import ConfigError
from .fleet.settings import FleetSection, parse_fleet
from .schedule import schedule_problem

SOCKET_NAME: Final = "control.sock"
# the same rule as the reference store (daemon/store.py SITE_NAME): the name is a directory
SITE_NAME_RE: Final = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
# OnCalendar= expressions (systemd.time(7)): letters, digits, and * , . - : / ~ .. and spaces.
ONCALENDAR_RE: Final = re.compile(r"^[A-Za-z0-9*,.:/~ _+-]{1,128}$")
# safe_pose keys: <axis>_<unit>; the unit converts to SI.
POSE_UNITS: Final[Mapping[str, float]] = {"mm": 1e-3, "m": 1.0, "deg": math.pi / 180.0, "rad": 1.0}
# No camera stage travels 10 m, and no rotary axis needs more than one turn either way.
SAFE_POSE_MAX_M: Final = 10.0
SAFE_POSE_MAX_RAD: Final = 2 * math.pi
# A safe pose at the very edge of travel is allowed: the drivers' round-off tolerance
# (drivers/kinematics.py LIMIT_TOL_M / LIMIT_TOL_RAD), m or rad.
SAFE_POSE_TOL: Final = 1e-9

DEFAULT_DIRS: Final = {"state_dir": "state", "logs_dir": "logs", "runtime_dir": "run"}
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
    min_free_mb: int = 200


@dataclass(frozen=True)
class RetentionSection:
    """What the daemon deletes (daemon/retention.py): results and inspection recordings older
    than ``keep_days`` (0: never), except each site's newest ``keep_min_results`` results."""

    keep_days: int
    keep_min_results: int
    # total size cap of the logs folder's recordings (0: none): the oldest inspection recordings go first
    max_recordings_mb: int = 0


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
    retention: RetentionSection = field(default_factory=lambda: RetentionSection(keep_days=0, keep_min_results=12))
    fleet: FleetSection | None = None           # [fleet]: events and artifacts to the fleet's broker and store

    @property
    def base_dir(self) -> Path:
        return self.source.parent



def _reader(data: Any, path: str, src: str) -> ConfigReader:
    return ConfigReader(data, path, source=src, error=ConfigError)


def _directory(t: ConfigReader, name: str, base: Path, env: Mapping[str, str]) -> Path:
    configured = t.getstr(name, DEFAULT_DIRS[name], allow_empty=False)
    from_env = env.get(ENV_DIRS[name], "")
    if from_env:
        # systemd passes a colon-separated list when several directories are configured: the first is ours
        return Path(from_env.split(":")[0])
    p = Path(configured).expanduser()
    return p if p.is_absolute() else (base / p)


def _safe_pose(t: ConfigReader) -> tuple[dict[str, float], dict[str, str]]:
    """(axis -> SI position, axis -> key as written); the unit is checked against the axis kind
    and the value against its travel once the rig is known (check_safe_pose)."""
    r = t.getsection("safe_pose", {})
    pose: dict[str, float] = {}
    keys: dict[str, str] = {}
    for key in r.options():
        axis, _, unit = key.rpartition("_")
        if not axis or unit not in POSE_UNITS:
            raise r.error(key, f"name the unit: <axis>_{'|'.join(POSE_UNITS)}")
        if axis in pose:
            raise r.error(key, f"axis '{axis}' given twice")
        # bounded at load (1e9 mm was accepted): the rig's own travel limits refuse the rest
        # before anything moves (AxesRig checks every target first)
        bound = SAFE_POSE_MAX_M if unit in ("mm", "m") else SAFE_POSE_MAX_RAD
        pose[axis] = r.getfloat(key, minval=-bound / POSE_UNITS[unit], maxval=bound / POSE_UNITS[unit]) * POSE_UNITS[unit]
        keys[axis] = key
    r.check_unknown()
    return pose, keys


def check_safe_pose(cfg: "DaemonConfig", axes: Mapping[str, AxisTravel | None]) -> None:
    """Every daemon.safe_pose key against the rig's axes: the axis exists, the unit is its kind's
    (``x_deg`` on a linear axis was taken as 0.17 m), the value lies within its travel.
    Run by `acr config check` (axes from the dry rig read) and at daemon start (from the rig);
    an axis given as None (a rig that does not report its axes) is checked by name only."""
    names = ", ".join(n if a is None else f"{n} ({a.kind.value})" for n, a in axes.items())
    for axis, value in cfg.daemon.safe_pose.items():
        key = cfg.daemon.safe_pose_keys.get(axis, "")        # "" when built in code, already SI
        unit = key.rpartition("_")[2]
        path, shown = f"daemon.safe_pose.{key or axis}", value / POSE_UNITS.get(unit, 1.0)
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


def _daemon(t: ConfigReader, base: Path, env: Mapping[str, str]) -> DaemonSection:
    dirs = {name: _directory(t, name, base, env) for name in ("state_dir", "logs_dir", "runtime_dir")}
    queue_inspections = t.getboolean("queue_inspections", False)
    max_queue = t.getint("max_queue", 4, minval=1, maxval=100)
    safe_pose, safe_pose_keys = _safe_pose(t)          # read in this order: docs/CONFIG.md follows it
    section = DaemonSection(
        **dirs,
        queue_inspections=queue_inspections,
        max_queue=max_queue,
        safe_pose=safe_pose,
        safe_pose_keys=safe_pose_keys,
        max_clients=t.getint("max_clients", 8, minval=1, maxval=64),
        client_timeout_s=t.getfloat("client_timeout_s", 5.0, minval=0.1, maxval=300.0),
    )
    t.check_unknown()
    # AF_UNIX paths are limited to 107 bytes on Linux; say so now rather than at bind()
    if len(os.fsencode(section.socket_path)) > 107:
        raise t.error("runtime_dir", f"socket path {section.socket_path} is longer than 107 bytes")
    return section


def _vector_mm(t: ConfigReader, name: str, lo_m: float, hi_m: float) -> tuple[float, float, float] | None:
    """An optional 3-vector in mm (ee frame) of bounded length, in metres."""
    v = t.getfloatlist(name, None, count=3)
    if v is None:
        return None
    vec = tuple(x * 1e-3 for x in v)
    if not lo_m <= math.hypot(*vec) <= hi_m:
        raise t.error(name, f"length must be {lo_m * 1e3:g}..{hi_m * 1e3:g} mm", v)
    return vec


def _given(**kw: Any) -> dict[str, Any]:
    return {k: v for k, v in kw.items() if v is not None}


def _features(t: ConfigReader) -> dict[str, Any]:
    """[estimation.features]: estimation.features.FeatureConfig options (it checks the rest)."""
    out = _given(working_max_side=t.getint("working_max_side", None, minval=64, maxval=20000),
                 max_features=t.getint("max_features", None, minval=0),
                 root_sift=t.getboolean("root_sift", None),
                 contrast_threshold=t.getfloat("contrast_threshold", None, above=0.0, below=1.0),
                 edge_threshold=t.getfloat("edge_threshold", None, above=0.0),
                 min_features=t.getint("min_features", None, minval=8),
                 normalise=t.getstr("normalise", None))
    t.check_unknown()
    return out


def _pose(t: ConfigReader) -> dict[str, Any]:
    """[estimation.pose]: estimation.i2pe.PoseConfig options (it checks the rest)."""
    out = _given(plane_source=t.getstr("plane_source", None),
                 homography_px_at_1920=t.getfloat("homography_px_at_1920", None, above=0.0),
                 min_plane_inliers=t.getint("min_plane_inliers", None, minval=8),
                 guided_rounds=t.getint("guided_rounds", None, minval=0, maxval=10),
                 guided_radius_px_at_1920=t.getfloat("guided_radius_px_at_1920", None, above=0.0),
                 guided_ratio=t.getfloat("guided_ratio", None, above=0.0, maxval=1.0),
                 final_inlier_px_at_1920=t.getfloat("final_inlier_px_at_1920", None, above=0.0),
                 joint_refinement=t.getboolean("joint_refinement", None),
                 retry_normalise=t.getstr("retry_normalise", None))
    t.check_unknown()
    return out


def _estimation(t: ConfigReader) -> EstimationSection:
    section = EstimationSection(
        inspection=_given(
            pose_method=t.getchoice("pose_method", ("", "i2pe", "5pt", "deh"), None),
            depth_route=t.getchoice("depth_route", ("ref-aux", "init"), None),
            aux_translation_m=_vector_mm(t, "aux_translation_mm", 1e-3, 0.5),
            reference_planes=t.getboolean("reference_planes", None),
            survey_views=t.getint("survey_views", None, minval=0, maxval=6),
            survey_max_baseline_m=_scaled(t.getfloat("survey_max_baseline_mm", None, minval=20.0, maxval=1000.0), 1e-3),
            afd_every_iteration=t.getboolean("afd_every_iteration", None),
            capture_timeout_s=t.getfloat("capture_timeout_s", None, minval=0.1, maxval=600.0),
            move_timeout_s=t.getfloat("move_timeout_s", None, minval=1.0, maxval=3600.0)),
        features=_features(t.getsection("features", {})),
        pose=_pose(t.getsection("pose", {})),
    )
    t.check_unknown()
    return section


# [policy] keys that only some methods read -> their PolicySettings field
POLICY_METHOD_KEYS: Final = {"scale_route": "scale_route", "init_translation_mm": "init_translation_m",
                             "init_step_mm": "init_step_m", "init_angle_bound_deg": "init_angle_bound_rad",
                             "max_step_mm": "max_step_m", "max_step_deg": "max_step_rad"}


def _scaled(v: float | None, factor: float) -> float | None:
    return None if v is None else v * factor


def _policy(t: ConfigReader) -> PolicySettings:
    """[policy] into estimation.policies.PolicySettings; absent keys keep the policy's defaults."""
    method = t.getchoice("method", tuple(POLICIES), "i2acr")
    for key, name in POLICY_METHOD_KEYS.items():
        if t.has(key) and name not in POLICIES[method].settings:
            users = [m for m, e in POLICIES.items() if name in e.settings]
            raise t.error(key, f"applies to method {' or '.join(users)} only (method is '{method}')", t.get(key))
    deg, mm = math.pi / 180.0, 1e-3
    section = PolicySettings(
        method=method,
        max_iterations=t.getint("max_iterations", None, minval=1, maxval=100),
        stop_translation_m=_scaled(t.getfloat("stop_translation_mm", None, minval=1e-3, maxval=100.0), mm),
        stop_rotation_rad=_scaled(t.getfloat("stop_rotation_deg", None, minval=1e-4, maxval=10.0), deg),
        scale_route=t.getchoice("scale_route", ("auto", "eq15", "fixed-depth"), None),
        init_translation_m=_vector_mm(t, "init_translation_mm", 0.1e-3, 0.5),
        init_step_m=_scaled(t.getfloat("init_step_mm", None, minval=0.1, maxval=500.0), mm),
        init_angle_bound_rad=_scaled(t.getfloat("init_angle_bound_deg", None, minval=0.01, maxval=45.0), deg),
        max_step_m=_scaled(t.getfloat("max_step_mm", None, minval=1.0, maxval=2000.0), mm),
        max_step_rad=_scaled(t.getfloat("max_step_deg", None, minval=0.1, maxval=90.0), deg),
    )
    t.check_unknown()
    return section


def _recording(t: ConfigReader) -> RecordingSection:
    section = RecordingSection(
        enabled=t.getboolean("enabled", True),
        image_max_side=t.getint("image_max_side", 1024, minval=16, maxval=16384),
        live_url=t.getstr("live_url", ""),
        min_free_mb=t.getint("min_free_mb", 200, minval=0, maxval=10_000_000),
    )
    t.check_unknown()
    # the same rule as daemon/recorder.py, checked here so a bad URL fails at start, not at the first job
    # (daemon/recorder.py normalize_live_url adds rerun+ to plain http(s))
    if section.live_url and not section.live_url.startswith(("rerun://", "rerun+http://", "rerun+https://",
                                                             "http://", "https://")):
        raise t.error("live_url", "not a rerun://, rerun+http(s):// or http(s):// URL", section.live_url)
    return section


def _retention(t: ConfigReader) -> RetentionSection:
    # defaults keep everything: deleting inspection history is the operator's decision
    section = RetentionSection(keep_days=t.getint("keep_days", 0, minval=0, maxval=36500),
                               keep_min_results=t.getint("keep_min_results", 12, minval=1, maxval=100000),
                               max_recordings_mb=t.getint("max_recordings_mb", 0, minval=0, maxval=100_000_000))
    t.check_unknown()
    return section


def _sites(top: ConfigReader) -> dict[str, SiteSection]:
    sites: dict[str, SiteSection] = {}
    for name in top.options():
        if not SITE_NAME_RE.match(name):
            raise top.error(name, "site names are 1-64 characters of letters, digits, '_', '-'")
        t = top.getsection(name)
        schedule = t.getstr("schedule", "")
        if schedule and not ONCALENDAR_RE.match(schedule):
            raise t.error("schedule", "not an OnCalendar expression (systemd.time(7))", schedule)
        problem = schedule_problem(schedule)       # systemd's own parser, where installed
        if problem:
            raise t.error("schedule", problem, schedule)
        sites[name] = SiteSection(name=name, note=t.getstr("note", ""), schedule=schedule,
                                  keep_days=t.getint("keep_days", None, minval=0, maxval=36500))
        t.check_unknown()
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
