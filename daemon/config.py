"""The daemon's one TOML config file, validated at start into frozen dataclasses.

Every option is read once, here, with its bounds; an unknown section or key is a ConfigError
naming its full key path (``policy.max_iteration``). Units at this edge carry their names
(``stop_translation_mm``, ``safe_pose = { x_mm = 0, pan_deg = 0 }``); the dataclasses hold SI.
The [rig] table is handed unchanged to ``drivers.factory.build_rig``, which validates its own keys.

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

from .errors import ConfigError

SOCKET_NAME: Final = "control.sock"
POLICY_METHODS: Final = ("i2acr", "5pt-acr")
# the same rule as the reference store (daemon/store.py SITE_NAME): the name is a directory
SITE_NAME_RE: Final = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
# OnCalendar= expressions (systemd.time(7)): letters, digits, and * , . - : / ~ .. and spaces.
ONCALENDAR_RE: Final = re.compile(r"^[A-Za-z0-9*,.:/~ _+-]{1,128}$")
# safe_pose keys: <axis>_<unit>; the unit converts to SI.
POSE_UNITS: Final[Mapping[str, float]] = {"mm": 1e-3, "m": 1.0, "deg": math.pi / 180.0, "rad": 1.0}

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
    max_clients: int                 # concurrent control connections (bounded threads)
    client_timeout_s: float          # per-connection read/write timeout

    @property
    def socket_path(self) -> Path:
        return self.runtime_dir / SOCKET_NAME


@dataclass(frozen=True)
class EstimationSection:
    """daemon/inspection.py's InspectionConfig at the edge; None/{} = its own defaults.

    ``features`` and ``pose`` hold scalar options of estimation.features.FeatureConfig and
    estimation.i2pe.PoseConfig by field name; their names and bounds are checked when the daemon
    builds the procedure's config at start (daemon/procedures.py), naming the key."""

    pose_method: str                              # "" (the policy's own), "i2pe", "5pt", "deh"
    depth_route: str                              # "ref-aux" or "init"
    aux_translation_m: tuple[float, float, float] | None
    reference_planes: bool | None
    afd_every_iteration: bool | None
    capture_timeout_s: float | None
    move_timeout_s: float | None
    features: dict[str, Any] = field(default_factory=dict)
    pose: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PolicySection:
    """The ACR policy; None = the policy's own default (estimation/acr_policy.py)."""

    method: str                                  # "i2acr" or "5pt-acr"
    max_iterations: int | None = None
    stop_translation_m: float | None = None      # i2acr: estimated step; 5pt-acr: guessed S
    stop_rotation_rad: float | None = None
    scale_route: str | None = None               # i2acr only: "auto", "eq15", "fixed-depth"
    init_translation_m: tuple[float, float, float] | None = None   # i2acr only: the known init step (ee frame)
    init_step_m: float | None = None             # 5pt-acr only: first guessed S
    init_angle_bound_rad: float | None = None    # 5pt-acr only


@dataclass(frozen=True)
class RecordingSection:
    enabled: bool
    image_max_side: int
    live_url: str


@dataclass(frozen=True)
class SiteSection:
    name: str
    note: str
    schedule: str                    # systemd OnCalendar expression ("" = on demand only)


@dataclass(frozen=True)
class DaemonConfig:
    source: Path                     # the config file
    daemon: DaemonSection
    estimation: EstimationSection
    policy: PolicySection
    recording: RecordingSection
    rig: dict[str, Any]
    sites: dict[str, SiteSection] = field(default_factory=dict)

    @property
    def base_dir(self) -> Path:
        return self.source.parent


class _Table:
    """Reads one TOML table; ``done()`` turns every key not read into a ConfigError."""

    def __init__(self, data: Any, path: str, source: str) -> None:
        if not isinstance(data, dict):
            raise ConfigError(path, f"must be a table, got {type(data).__name__}", source=source)
        self.data, self.path, self.source, self.seen = data, path, source, set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def err(self, name: str, problem: str) -> ConfigError:
        return ConfigError(self.key(name), problem, source=self.source)

    def get(self, name: str, types: type | tuple[type, ...], default: Any) -> Any:
        self.seen.add(name)
        if name not in self.data:
            return default
        value = self.data[name]
        # bool is an int in Python; never accept it where a number is meant
        if isinstance(value, bool) and bool not in (types if isinstance(types, tuple) else (types,)):
            raise self.err(name, f"expected {_tname(types)}, got a boolean")
        if not isinstance(value, types):
            raise self.err(name, f"expected {_tname(types)}, got {type(value).__name__}")
        return value

    def number(self, name: str, default: float, lo: float, hi: float) -> float:
        v = float(self.get(name, (int, float), default))
        if not (lo <= v <= hi) or not math.isfinite(v):
            raise self.err(name, f"{v:g} outside [{lo:g}, {hi:g}]")
        return v

    def integer(self, name: str, default: int, lo: int, hi: int) -> int:
        v = self.get(name, int, default)
        if not lo <= v <= hi:
            raise self.err(name, f"{v} outside [{lo}, {hi}]")
        return v

    def choice(self, name: str, default: str, choices: tuple[str, ...]) -> str:
        v = self.get(name, str, default)
        if v not in choices:
            raise self.err(name, f"'{v}' is not one of {', '.join(choices)}")
        return v

    def table(self, name: str) -> dict:
        return dict(self.get(name, dict, {}))

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.seen)
        if unknown:
            known = ", ".join(sorted(self.seen)) or "none"
            raise self.err(unknown[0], f"unknown key (known keys here: {known})")


def _tname(types: type | tuple[type, ...]) -> str:
    ts = types if isinstance(types, tuple) else (types,)
    names = {int: "integer", float: "number", str: "string", bool: "boolean", dict: "table", list: "array"}
    return " or ".join(names.get(t, t.__name__) for t in ts)


def _directory(t: _Table, name: str, base: Path, env: Mapping[str, str]) -> Path:
    configured = t.get(name, str, DEFAULT_DIRS[name])
    from_env = env.get(ENV_DIRS[name], "")
    if from_env:
        # systemd passes a colon-separated list when several directories are configured: the first is ours
        return Path(from_env.split(":")[0])
    if not configured:
        raise t.err(name, "must not be empty")
    p = Path(configured).expanduser()
    return p if p.is_absolute() else (base / p)


def _safe_pose(t: _Table) -> dict[str, float]:
    raw = t.get("safe_pose", dict, {})
    pose: dict[str, float] = {}
    for key, value in raw.items():
        axis, _, unit = key.rpartition("_")
        if not axis or unit not in POSE_UNITS:
            raise t.err(f"safe_pose.{key}", f"name the unit: <axis>_{'|'.join(POSE_UNITS)}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise t.err(f"safe_pose.{key}", "expected a finite number")
        if axis in pose:
            raise t.err(f"safe_pose.{key}", f"axis '{axis}' given twice")
        pose[axis] = float(value) * POSE_UNITS[unit]
    return pose


def _daemon(data: Any, base: Path, env: Mapping[str, str], src: str) -> DaemonSection:
    t = _Table(data, "daemon", src)
    section = DaemonSection(
        state_dir=_directory(t, "state_dir", base, env),
        logs_dir=_directory(t, "logs_dir", base, env),
        runtime_dir=_directory(t, "runtime_dir", base, env),
        queue_inspections=t.get("queue_inspections", bool, False),
        max_queue=t.integer("max_queue", 4, 1, 100),
        safe_pose=_safe_pose(t),
        max_clients=t.integer("max_clients", 8, 1, 64),
        client_timeout_s=t.number("client_timeout_s", 5.0, 0.1, 300.0),
    )
    t.done()
    # AF_UNIX paths are limited to 107 bytes on Linux; say so now rather than at bind()
    if len(os.fsencode(section.socket_path)) > 107:
        raise t.err("runtime_dir", f"socket path {section.socket_path} is longer than 107 bytes")
    return section


def _vector_mm(t: _Table, name: str, lo_m: float, hi_m: float) -> tuple[float, float, float] | None:
    if name not in t.data:
        t.seen.add(name)
        return None
    v = t.get(name, list, [])
    if len(v) != 3 or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v):
        raise t.err(name, "expected an array of 3 numbers (ee frame, mm)")
    vec = tuple(float(x) * 1e-3 for x in v)
    if not lo_m <= math.hypot(*vec) <= hi_m:
        raise t.err(name, f"length must be {lo_m * 1e3:g}..{hi_m * 1e3:g} mm")
    return vec


def _scalars(t: _Table, name: str) -> dict[str, Any]:
    raw = t.table(name)
    for k, v in raw.items():
        if not isinstance(v, (bool, int, float, str)):
            raise t.err(f"{name}.{k}", "expected a number, boolean or string")
    return raw


def _estimation(data: Any, src: str) -> EstimationSection:
    t = _Table(data, "estimation", src)

    def opt(name: str, types, lo: float | None = None, hi: float | None = None):
        if name not in t.data:
            t.seen.add(name)
            return None
        if lo is None:
            return t.get(name, types, None)
        return t.number(name, 0.0, lo, hi)

    section = EstimationSection(
        pose_method=t.choice("pose_method", "", ("", "i2pe", "5pt", "deh")),
        depth_route=t.choice("depth_route", "ref-aux", ("ref-aux", "init")),
        aux_translation_m=_vector_mm(t, "aux_translation_mm", 1e-3, 0.5),
        reference_planes=opt("reference_planes", bool),
        afd_every_iteration=opt("afd_every_iteration", bool),
        capture_timeout_s=opt("capture_timeout_s", float, 0.1, 600.0),
        move_timeout_s=opt("move_timeout_s", float, 1.0, 3600.0),
        features=_scalars(t, "features"),
        pose=_scalars(t, "pose"),
    )
    t.done()
    return section


def _policy(data: Any, src: str) -> PolicySection:
    t = _Table(data, "policy", src)
    method = t.choice("method", "i2acr", POLICY_METHODS)

    def opt(name: str, lo: float, hi: float, factor: float) -> float | None:
        return None if name not in t.data else t.number(name, 0.0, lo, hi) * factor

    only = {"i2acr": ("scale_route", "init_translation_mm"), "5pt-acr": ("init_step_mm", "init_angle_bound_deg")}
    for other, keys in only.items():
        for k in keys:
            if other != method and k in t.data:
                raise t.err(k, f"applies to method '{other}' only (method is '{method}')")
    init_t = _vector_mm(t, "init_translation_mm", 0.1e-3, 0.5)
    section = PolicySection(
        method=method,
        max_iterations=None if "max_iterations" not in t.data else t.integer("max_iterations", 10, 1, 100),
        stop_translation_m=opt("stop_translation_mm", 1e-3, 100.0, 1e-3),
        stop_rotation_rad=opt("stop_rotation_deg", 1e-4, 10.0, math.pi / 180.0),
        scale_route=None if "scale_route" not in t.data else t.choice("scale_route", "auto", ("auto", "eq15", "fixed-depth")),
        init_translation_m=init_t,
        init_step_m=opt("init_step_mm", 0.1, 500.0, 1e-3),
        init_angle_bound_rad=opt("init_angle_bound_deg", 0.01, 45.0, math.pi / 180.0),
    )
    for k in ("max_iterations", "stop_translation_mm", "stop_rotation_deg", "init_step_mm", "init_angle_bound_deg",
              "scale_route", "init_translation_mm"):
        t.seen.add(k)
    t.done()
    return section


def _recording(data: Any, src: str) -> RecordingSection:
    t = _Table(data, "recording", src)
    section = RecordingSection(
        enabled=t.get("enabled", bool, True),
        image_max_side=t.integer("image_max_side", 1024, 16, 16384),
        live_url=t.get("live_url", str, ""),
    )
    t.done()
    # the same rule as daemon/recorder.py, checked here so a bad URL fails at start, not at the first job
    # (daemon/recorder.py normalize_live_url adds rerun+ to plain http(s))
    if section.live_url and not section.live_url.startswith(("rerun://", "rerun+http://", "rerun+https://",
                                                             "http://", "https://")):
        raise ConfigError("recording.live_url", f"'{section.live_url}' is not a rerun://, rerun+http(s):// or "
                          "http(s):// URL", source=src)
    return section


def _sites(data: Any, src: str) -> dict[str, SiteSection]:
    top = _Table(data, "sites", src)
    sites: dict[str, SiteSection] = {}
    for name in list(top.data):
        if not SITE_NAME_RE.match(name):
            raise top.err(name, "site names are 1-64 characters of letters, digits, '_', '-'")
        t = _Table(top.get(name, dict, {}), f"sites.{name}", src)
        schedule = t.get("schedule", str, "")
        if schedule and not ONCALENDAR_RE.match(schedule):
            raise t.err("schedule", f"'{schedule}' is not an OnCalendar expression (systemd.time(7))")
        sites[name] = SiteSection(name=name, note=t.get("note", str, ""), schedule=schedule)
        t.done()
    return sites


def parse_config(data: dict, source: Path, env: Mapping[str, str] | None = None) -> DaemonConfig:
    """Validate an already-parsed TOML document (``source`` anchors relative paths)."""
    env = os.environ if env is None else env
    src = str(source)
    top = _Table(data, "", src)
    base = source.parent
    cfg = DaemonConfig(
        source=source,
        daemon=_daemon(top.get("daemon", dict, {}), base, env, src),
        estimation=_estimation(top.get("estimation", dict, {}), src),
        policy=_policy(top.get("policy", dict, {}), src),
        recording=_recording(top.get("recording", dict, {}), src),
        rig=top.get("rig", dict, None),
        sites=_sites(top.get("sites", dict, {}), src),
    )
    if cfg.rig is None:
        raise ConfigError("rig", "missing: the [rig] table says which rig to drive (type = ...)", source=src)
    top.done()
    return cfg


def load_config(path: str | Path, env: Mapping[str, str] | None = None) -> DaemonConfig:
    """Read and validate one TOML file; ConfigError names the key path (or the TOML syntax error)."""
    source = Path(path).expanduser().resolve()
    try:
        with open(source, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise ConfigError("(file)", f"{source} does not exist") from None
    except OSError as exc:
        raise ConfigError("(file)", f"cannot read {source}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("(syntax)", str(exc), source=str(source)) from None
    return parse_config(data, source, env)
