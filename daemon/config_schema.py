"""The daemon config's schema: every option once, with its type, unit, bounds, default and meaning.

The one owner of each option's bounds. daemon/config.py reads every option through ``read`` /
``read_table`` (the typed, bounded getters of drivers/config_reader.py, given the bounds written
here); docs/CONFIG.md is rendered from ``SCHEMA`` (daemon/config_doc.py); code that builds the
estimation's settings from values of its own (tests, benchmarks) checks them with ``validated``,
the same reads on a table of its values, so a bad value gets the same one-line ConfigError::

    [estimation.features] option 'working_max_side' = 10: must be >= 64

The estimation dataclasses (FeatureConfig, PoseConfig, I2ACRConfig, ...) take the values as
given. Units: a key ending ``_mm`` / ``_deg`` is read in that unit and handed over in metres /
radians under the field name ending ``_m`` / ``_rad``; other units stay as named.

The [rig] table's options are ``RIG_SCHEMA``, read by the composition root (daemon/composition.py,
daemon/rig_config.py) with the same ``read`` / ``read_table``; the drivers take the values as
given. An option there belongs to some values of its table's selector (``Option.variants``: the
rig type, the axis driver, the camera source) and maybe one axis kind (``axis_kind``), and is
handed over under ``Option.to`` in SI (``speed_mm_s`` -> ``speed`` in m/s). What depends on
several options is one rule function, each said in ``RULES``.

This module imports no estimator (SciPy, OpenCV): `acr status` and `acr abort` read the config.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Final

from acr.drivers.config_reader import REQUIRED, ConfigReader
from acr.drivers.trigger import DEFAULT_PULSE_US, DEFAULT_REPLY_TIMEOUT_S
from acr.firmware_protocols.cia402.objects import SUPPORTED_HOMING_METHODS, HomingMethod
from acr.estimation.settings import METHOD_SETTINGS, NORMALISATIONS, PLANE_SOURCES, POSE_METHODS, SCALE_ROUTES

from .errors import ConfigError

OWN: Final = object()            # default of an option: absent, the receiving dataclass keeps its own
EXAMPLE_SITE: Final = "NAME"     # [sites.NAME]: the schema's name for any site's table

# Edge units converted to SI on reading (the field name changes with the unit: _mm -> _m).
SI_UNITS: Final = {"mm": ("m", 1e-3), "deg": ("rad", math.pi / 180.0)}
# Further edge units of the [rig] options (handed over under Option.to): value * factor is SI.
RATE_UNITS: Final = {"mm/s": 1e-3, "mm/s2": 1e-3, "deg/s": math.pi / 180.0, "deg/s2": math.pi / 180.0,
                     "inc/mm": 1e3, "inc/deg": 180.0 / math.pi}
# safe_pose keys: <axis>_<unit>; the unit converts to SI.
POSE_UNITS: Final[Mapping[str, float]] = {"mm": 1e-3, "m": 1.0, "deg": math.pi / 180.0, "rad": 1.0}
# No camera stage travels 10 m, and no rotary axis needs more than one turn either way; the rig's
# own travel limits refuse the rest before anything moves (daemon/config.py check_safe_pose).
SAFE_POSE_MAX_M: Final = 10.0
SAFE_POSE_MAX_RAD: Final = 2 * math.pi
# recording.live_url: the gRPC URLs the Rerun SDK takes; plain http(s):// gets the rerun+ prefix
# (daemon/recorder.py normalize_live_url).
LIVE_URL_PREFIXES: Final = ("rerun://", "rerun+http://", "rerun+https://", "http://", "https://")


def show_bound(v: float) -> str:
    """A bound as the docs write it."""
    return f"{v:g}"


class Kind(enum.Enum):
    STRING = "string"
    CHOICE = "choice"                # a string, one of Option.choices
    BOOLEAN = "boolean"
    INTEGER = "integer"
    NUMBER = "number"
    VECTOR3 = "array of 3 numbers"   # bounds are on its length
    POSE = "table"                   # <axis>_<unit> = number (daemon.safe_pose)
    PAIR = "array of 2 numbers"      # [low, high] ([rig.chain] limits)
    INDEX_OR_PATH = "integer or string"   # a device index (bounded) or its path / URL
    NAMED_VALUES = "table of name = value"    # strings, numbers or booleans, passed to a device

    @property
    def label(self) -> str:
        """The type as the docs name it."""
        return "string" if self is Kind.CHOICE else self.value


@dataclass(frozen=True)
class Option:
    """One config option. ``lo``/``hi`` bound the value as written (in ``unit``), excluded when
    ``lo_open``/``hi_open``; a VECTOR3's bounds are on its length. ``check``: a further rule on a
    value given, returning the problem ("" when none); ``allowed`` says it in the docs."""

    key: str                     # dotted key path as written in the file
    kind: Kind
    doc: str
    default: Any = OWN           # a value, REQUIRED, or OWN
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    choices: tuple[str, ...] = ()
    not_empty: bool = False
    check: Callable[[Any], str] | None = None
    allowed: str = ""
    variants: tuple[str, ...] = ()   # read only for these values of the table's selector ("" = always)
    axis_kind: str = ""              # [rig.axes.NAME]: only for a "linear" or "rotary" axis
    to: str = ""                     # the field name handed over, when not the unit rule's
    reader: str = ""                 # read there, not by read_table (the chain: shared with scenes)

    @property
    def table(self) -> str:
        return self.key.rpartition(".")[0]

    @property
    def name(self) -> str:
        return self.key.rpartition(".")[2]

    @property
    def field(self) -> str:
        """The name the value is handed over under: ``_mm`` -> ``_m``, ``_deg`` -> ``_rad``
        (or ``to``)."""
        if self.to:
            return self.to
        if self.unit in SI_UNITS and self.name.endswith("_" + self.unit):
            return self.name[: -len(self.unit)] + SI_UNITS[self.unit][0]
        return self.name

    @property
    def constraint(self) -> str:
        """The allowed values as the docs show them ("" when any value of the type is)."""
        if self.kind is Kind.CHOICE:
            return "one of " + ", ".join(repr(c) for c in self.choices)
        parts = []
        show = show_bound if self.kind is not Kind.INTEGER else (lambda v: f"{int(v)}")
        if self.lo is not None:
            parts.append(f"{'>' if self.lo_open else '>='} {show(self.lo)}")
        if self.hi is not None:
            parts.append(f"{'<' if self.hi_open else '<='} {show(self.hi)}")
        if self.kind is Kind.INDEX_OR_PATH and parts:
            return ", ".join(parts) + " (an index), or a path / URL"
        if self.kind is Kind.VECTOR3 and parts:
            return f"length {self.lo:g}..{self.hi:g} {self.unit}"
        if self.not_empty:
            parts.append("not empty")
        if self.allowed:
            parts.append(self.allowed)
        return ", ".join(parts)


def _live_url(url: str) -> str:
    ok = not url or url.startswith(LIVE_URL_PREFIXES)
    return "" if ok else "not a rerun://, rerun+http(s):// or http(s):// URL"


_S, _C, _B, _I, _N, _V = Kind.STRING, Kind.CHOICE, Kind.BOOLEAN, Kind.INTEGER, Kind.NUMBER, Kind.VECTOR3
_SITE = f"sites.{EXAMPLE_SITE}"

# Every option of the daemon config, in the order of docs/CONFIG.md. The [rig] table is the
# drivers' (drivers/RIG_CONFIG.md).
SCHEMA: Final[tuple[Option, ...]] = (
    Option("daemon.state_dir", _S, "reference store, results, persisted state; $STATE_DIRECTORY wins "
           "(systemd StateDirectory=)", "state", not_empty=True),
    Option("daemon.logs_dir", _S, "Rerun recordings; $LOGS_DIRECTORY wins (systemd LogsDirectory=)", "logs",
           not_empty=True),
    Option("daemon.runtime_dir", _S, "the control socket control.sock; $RUNTIME_DIRECTORY wins "
           "(systemd RuntimeDirectory=)", "run", not_empty=True),
    Option("daemon.queue_inspections", _B, "true: an inspection asked for while a job runs waits its turn; "
           "false: refused (busy)", False),
    Option("daemon.max_queue", _I, "inspections waiting at most (queue_inspections = true)", 4, lo=1, hi=100),
    Option("daemon.safe_pose", Kind.POSE, "axis positions to return to after a crash, keyed <axis>_<unit> "
           "(mm, m, deg, rad), e.g. { x_mm = 0, pan_deg = 0 }, each in its axis' unit (mm/m linear, deg/rad "
           "rotary) and within its travel (checked by `acr config check` and at start); empty: just stop", {},
           allowed=f"each within +-{SAFE_POSE_MAX_M:g} m or +-360 deg"),
    Option("daemon.max_clients", _I, "concurrent control connections (one more is answered busy)", 8, lo=1, hi=64),
    Option("daemon.client_timeout_s", _N, "read/write timeout of one control connection", 5.0, "s", lo=0.1, hi=300.0),

    Option("estimation.pose_method", _C, "relative pose method: \"\" (the policy's own), i2pe, 5pt, deh",
           choices=("", *POSE_METHODS)),
    Option("estimation.depth_route", _C, "reference depth for the absolute scale: ref-aux (the reference's aux "
           "pair) or init (a known first move)", choices=("ref-aux", "init")),
    Option("estimation.aux_translation_mm", _V, "stage translation [x, y, z] of the reference's aux capture, "
           "ee frame", unit="mm", lo=1.0, hi=500.0),
    Option("estimation.reference_planes", _B, "segment plane regions of the reference at capture (two-view; "
           "the survey's planes replace them when the survey runs)"),
    Option("estimation.survey_views", _I, "reference survey views beyond the aux view (0: off, one-aux "
           "reference), pure stage translations of ~distance/30 in ee x and y (estimation/survey.py)", lo=0, hi=6),
    Option("estimation.survey_max_baseline_mm", _N, "largest survey translation from the reference pose; the "
           "travel limits halve any they refuse", unit="mm", lo=20.0, hi=1000.0),
    Option("estimation.bracket_clipped_frac", _N, "when more of the final image (or of the reference image, at "
           "its capture) than this share clips (any channel >= 250), a shorter exposure of the same view is taken "
           "(2 stops, then 2 more while it still clips as much, down to 1/64) and fused where the image clips; "
           "the change map compares the fusions (estimation/changes/exposure.py); 1: never; a camera that cannot "
           "set its exposure maps the one image", lo=0.0, hi=1.0),
    Option("estimation.afd_every_iteration", _B, "compute the AFD on every iteration (false: only on the last)"),
    Option("estimation.capture_timeout_s", _N, "longest wait for one frame after the trigger", unit="s",
           lo=0.1, hi=600.0),
    Option("estimation.move_timeout_s", _N, "longest wait for one motion to be in position", unit="s",
           lo=1.0, hi=3600.0),

    Option("estimation.features.working_max_side", _I, "longest image side SIFT works at (outputs stay full "
           "resolution)", unit="px", lo=64, hi=20000),
    Option("estimation.features.max_features", _I, "keypoints kept per image (0: all)", lo=0),
    Option("estimation.features.root_sift", _B, "RootSIFT descriptors"),
    Option("estimation.features.contrast_threshold", _N, "SIFT contrast threshold", lo=0.0, hi=1.0,
           lo_open=True, hi_open=True),
    Option("estimation.features.edge_threshold", _N, "SIFT edge threshold", lo=0.0, lo_open=True),
    Option("estimation.features.min_features", _I, "fewer keypoints than this is an error (too little texture)",
           lo=8),
    Option("estimation.features.normalise", _C, "image normalisation before SIFT", choices=NORMALISATIONS),

    Option("estimation.pose.plane_source", _C, "where plane regions come from", choices=PLANE_SOURCES),
    Option("estimation.pose.homography_px_at_1920", _N, "homography inlier threshold, px at 1920 px width",
           unit="px", lo=0.0, lo_open=True),
    Option("estimation.pose.min_plane_inliers", _I, "matches a plane needs to count", lo=8),
    Option("estimation.pose.guided_rounds", _I, "rounds of guided matching", lo=0, hi=10),
    Option("estimation.pose.guided_radius_px_at_1920", _N, "guided matching search radius, px at 1920 px width",
           unit="px", lo=0.0, lo_open=True),
    Option("estimation.pose.guided_ratio", _N, "ratio test of guided matching", lo=0.0, hi=1.0, lo_open=True),
    Option("estimation.pose.final_inlier_px_at_1920", _N, "final inlier threshold, px at 1920 px width",
           unit="px", lo=0.0, lo_open=True),
    Option("estimation.pose.joint_refinement", _B, "refine all planes' pose jointly"),
    Option("estimation.pose.retry_normalise", _C, "normalisation of the retry when no model is found",
           choices=NORMALISATIONS),

    Option("policy.method", _C, "ACR method (i2acr, 5pt-acr, i2acr-he, ...)", "i2acr",
           choices=tuple(METHOD_SETTINGS)),
    Option("policy.max_iterations", _I, "iteration cap", lo=1, hi=100),
    Option("policy.stop_translation_mm", _N, "stop when the estimated step is below this", unit="mm",
           lo=1e-3, hi=100.0),
    Option("policy.stop_rotation_deg", _N, "stop when the estimated rotation is below this", unit="deg",
           lo=1e-4, hi=10.0),
    Option("policy.scale_route", _C, "i2acr: absolute scale route (auto, eq15, fixed-depth)", choices=SCALE_ROUTES),
    Option("policy.init_translation_mm", _V, "i2acr: the known first step [x, y, z], ee frame", unit="mm",
           lo=0.1, hi=500.0),
    Option("policy.init_step_mm", _N, "5pt-acr: the first guessed step", unit="mm", lo=0.1, hi=500.0),
    Option("policy.init_angle_bound_deg", _N, "5pt-acr: bound of the first rotation guess", unit="deg",
           lo=0.01, hi=45.0),
    Option("policy.max_step_mm", _N, "i2acr: the largest camera step commanded (3x the largest expected "
           "disturbance); a larger estimate is re-measured, then the job stops safely", unit="mm", lo=1.0, hi=2000.0),
    Option("policy.max_step_deg", _N, "i2acr: the largest camera rotation commanded (as max_step_mm)", unit="deg",
           lo=0.1, hi=90.0),

    Option("recording.enabled", _B, "write a recording per job", True),
    Option("recording.image_max_side", _I, "longest side of the images shown in recordings", 1024, "px",
           lo=16, hi=16384),
    Option("recording.live_url", _S, "also stream to a Rerun viewer (rerun+http://host:9876/proxy); \"\": off", "",
           check=_live_url, allowed="rerun://, rerun+http(s):// or http(s):// URL"),
    Option("recording.min_free_mb", _I, "refuse to start a job (kind 'disk') with less free space on the logs or "
           "state file system (0: off)", 200, "MB", lo=0, hi=10_000_000),

    # defaults keep everything: deleting inspection history is the operator's decision
    Option("retention.keep_days", _I, "delete results and inspection recordings older than this (0: keep all)",
           0, "days", lo=0, hi=36500),
    Option("retention.keep_min_results", _I, "each site's newest results kept whatever their age", 12,
           lo=1, hi=100000),
    Option("retention.max_recordings_mb", _I, "total size cap of the recordings in logs_dir (0: none); the "
           "oldest inspection recordings are deleted first, each site's newest and every reference recording "
           "kept", 0, "MB", lo=0, hi=100_000_000),

    Option(f"{_SITE}.schedule", _S, "OnCalendar= expression shown by `acr sites`; the timer drop-in runs it "
           "(systemd/README.md)", ""),
    Option(f"{_SITE}.note", _S, "shown by `acr sites`", ""),
    Option(f"{_SITE}.keep_days", _I, "this site's retention.keep_days (unset: the global one)", None, "days",
           lo=0, hi=36500),

    Option("fleet.rig", _S, "this rig's name: one MQTT topic level and the first part of every object key",
           REQUIRED),
    Option("fleet.broker", _S, "the broker: mqtts://host[:port] (mqtt:// only with insecure = true)", REQUIRED),
    Option("fleet.store_endpoint", _S, "the S3-compatible store: https://host[:port] (http:// only with insecure "
           "= true); \"\": no uploads. Credentials: boto3's standard chain (environment, shared file)", ""),
    Option("fleet.bucket", _S, "the bucket artifacts go to (required with store_endpoint)", ""),
    Option("fleet.insecure", _B, "true: allow mqtt:// and http:// (clear text; a closed test network only)", False),
    Option("fleet.ca_file", _S, "CA bundle (PEM) the broker's and the store's certificates are checked against; "
           "\"\": the system's", ""),
    Option("fleet.client_cert", _S, "TLS client certificate (PEM) for the broker", ""),
    Option("fleet.client_key", _S, "its key: a secret file, relative names in $CREDENTIALS_DIRECTORY "
           "(LoadCredential=)", ""),
    Option("fleet.username", _S, "broker user name (\"\": none)", ""),
    Option("fleet.password_file", _S, "file whose first line is the broker password; relative names in "
           "$CREDENTIALS_DIRECTORY", ""),
    Option("fleet.upload_recordings", _B, "upload each job's Rerun recording (the largest artifact)", True),
    # one monthly inspection queues ~8 events (~6 KiB) and ~6 uploads, so 20000 items hold years
    # of a rig that never reaches its broker (docs/FLEET.md)
    Option("fleet.outbox_max_items", _I, "events and uploads the outbox holds at most; at 80 % the journal "
           "warns, at the cap new ones are dropped", 20000, lo=100, hi=10_000_000),
    Option("fleet.outbox_max_mb", _I, "payload bytes the outbox holds at most (files to upload are not copied)",
           64, "MB", lo=1, hi=100_000),
    Option("fleet.heartbeat_s", _N, "the retained status is refreshed this often (its time is the rig's last "
           "seen)", 300.0, "s", lo=1.0, hi=86400.0),
    Option("fleet.retry_max_s", _N, "longest wait between two attempts to reach the broker or the store", 30.0,
           "s", lo=0.5, hi=3600.0),
)

# -- the [rig] table -------------------------------------------------------------------------
AXIS = "rig.axes.NAME"               # [rig.axes.NAME]: the schema's name for any axis' table
RIG_TYPES: Final = ("twin", "emulated", "hardware")
AXIS_DRIVERS: Final = ("cia402", "modbus-tcp", "modbus-rtu", "twin")
AXIS_KINDS: Final = ("linear", "rotary")
CAMERA_SOURCES: Final = ("v4l2", "hot-folder", "gphoto2", "genicam")
# python-can interface names the CiA 402 driver is tested with or documents.
CAN_INTERFACES: Final = ("socketcan", "pcan", "slcan", "kvaser", "ixxat", "vector", "gs_usb", "virtual",
                         "udp_multicast")
# The fastest a precision positioning stage of a camera rig moves (catalogue linear stages:
# 10-200 mm/s, rotary 10-90 deg/s): a larger speed is a unit slip (m/s for mm/s, rad/s for
# deg/s) or a typo, and would swing a camera into the site.
MAX_SPEED_MM_S: Final = 500.0
MAX_SPEED_DEG_S: Final = 180.0
# Travel, as written: no stage travels 1 km or a thousand turns; the wire formats' own limits
# (int32 increments, int32 millidegrees) are the rule below (check_axis_travel).
MAX_TRAVEL_EDGE: Final = 1e6
_CIA, _MB, _TWIN = ("cia402",), ("modbus-tcp", "modbus-rtu"), ("twin",)
_MOVING = ("cia402", "modbus-tcp", "modbus-rtu", "twin")


def _speed_cap(cap: float, unit: str) -> Callable[[float], str]:
    def check(v: float) -> str:
        return "" if v <= cap else f"{v:g} {unit} is faster than any camera-rig stage ({cap:g} {unit} at most): a unit slip?"
    return check


def _axis_motion(u: str, kind: str, cap: float) -> tuple[Option, ...]:
    """The options every moving axis driver has, in the unit ``u`` of its kind."""
    return (
        Option(f"{AXIS}.travel_min_{u}", _N, "the drive's lower travel limit (the chain's limits lie within it)",
               REQUIRED, u, lo=-MAX_TRAVEL_EDGE, hi=MAX_TRAVEL_EDGE, variants=_MOVING, axis_kind=kind, to="travel_min"),
        Option(f"{AXIS}.travel_max_{u}", _N, "the drive's upper travel limit", REQUIRED, u, lo=-MAX_TRAVEL_EDGE,
               hi=MAX_TRAVEL_EDGE, variants=_MOVING, axis_kind=kind, to="travel_max"),
        Option(f"{AXIS}.speed_{u}_s", _N, "profile speed", REQUIRED, f"{u}/s", lo=1e-3, variants=_MOVING,
               axis_kind=kind, to="speed", check=_speed_cap(cap, f"{u}/s"), allowed=f"<= {cap:g} (faster: a unit slip)"),
        Option(f"{AXIS}.accel_{u}_s2", _N, "profile acceleration and deceleration", REQUIRED, f"{u}/s2", lo=1e-3,
               hi=1e6, variants=_MOVING, axis_kind=kind, to="accel"),
    )


def _cia402(u: str, kind: str, cap: float) -> tuple[Option, ...]:
    return (
        Option(f"{AXIS}.increments_per_{u}", _N, "drive position increments per unit", REQUIRED, f"inc/{u}",
               lo=1e-3, hi=1e9, variants=_CIA, axis_kind=kind, to="increments_per_unit"),
        Option(f"{AXIS}.homing_speed_{u}_s", _N, "homing speed (homing_method 17)", 1.0, f"{u}/s", lo=1e-3,
               variants=_CIA, axis_kind=kind, to="homing_speed", check=_speed_cap(cap, f"{u}/s"),
               allowed=f"<= {cap:g} (faster: a unit slip)"),
        Option(f"{AXIS}.following_error_window_{u}", _N, "the drive's following error window (0x6065)", 1.0, u,
               lo=1e-6, hi=1e6, variants=_CIA, axis_kind=kind, to="following_window"),
    )


def _homing_method(v: int) -> str:
    return "" if v in SUPPORTED_HOMING_METHODS else f"not one of {sorted(SUPPORTED_HOMING_METHODS)}"


RIG_SCHEMA: Final[tuple[Option, ...]] = (
    Option("rig.type", _C, "which rig: twin (the pure twin on a simulated clock), emulated (the real drivers "
           "against device emulators moving the twin; config/sim.toml), hardware (the configured drivers)",
           REQUIRED, choices=RIG_TYPES),
    Option("rig.scene", _S, "a shipped scene name (twin/scenes) or a .toml path relative to the config file",
           "ci_small", not_empty=True, variants=("twin", "emulated")),
    Option("rig.seed", _I, "positioning errors and sensor noise; -1: fresh randomness", -1, lo=-1, hi=2**31 - 1,
           variants=("twin", "emulated")),
    Option("rig.trigger_reply_timeout_s", _N, "the emulated trigger board's reply timeout", DEFAULT_REPLY_TIMEOUT_S,
           "s", lo=0.001, hi=10.0, variants=("emulated",)),
    Option("rig.home_on_start", _C, "home every axis at start (no: the drives keep their absolute reference)",
           "no", choices=("yes", "no"), variants=("hardware",)),
    Option("rig.home_timeout_s", _N, "longest homing run at start (the daemon's start-up budget adds it)", 120.0,
           "s", lo=1.0, hi=3600.0, variants=("hardware",)),

    # The chain is read by drivers/kinematics.py (the twin's scene files share it).
    Option("rig.chain.ee_offset_mm", _V, "end effector origin in the last joint's frame", (0.0, 0.0, 0.0), "mm",
           reader="drivers/kinematics.py"),
    Option("rig.chain.axes[].name", _S, "the axis name ([rig.axes.NAME], safe_pose keys)", REQUIRED,
           not_empty=True, reader="drivers/kinematics.py"),
    Option("rig.chain.axes[].type", _C, "the joint kind", REQUIRED, choices=AXIS_KINDS, reader="drivers/kinematics.py"),
    Option("rig.chain.axes[].axis", _V, "unit vector of the joint, previous joint's frame", REQUIRED,
           allowed="unit length", reader="drivers/kinematics.py"),
    Option("rig.chain.axes[].offset_mm", _V, "joint origin in the previous joint's frame", (0.0, 0.0, 0.0), "mm",
           reader="drivers/kinematics.py"),
    Option("rig.chain.axes[].limits_mm", Kind.PAIR, "linear joint: [low, high] positions the rig may command",
           REQUIRED, "mm", allowed="low < high", reader="drivers/kinematics.py"),
    Option("rig.chain.axes[].limits_deg", Kind.PAIR, "rotary joint: [low, high]", REQUIRED, "deg",
           allowed="low < high", reader="drivers/kinematics.py"),
    Option("rig.chain.axes[].home_mm", _N, "linear joint: the home position", 0.0, "mm", allowed="within limits_mm",
           reader="drivers/kinematics.py"),
    Option("rig.chain.axes[].home_deg", _N, "rotary joint: the home position", 0.0, "deg",
           allowed="within limits_deg", reader="drivers/kinematics.py"),

    Option(f"{AXIS}.driver", _C, "cia402 (CiA 402 drive over CANopen, drivers/axes/cia402.py), modbus-tcp / "
           "modbus-rtu (rotary stage controller, drivers/axes/modbus.py), twin (a simulated axis with no device, "
           "twin/virtual_axis.py)", REQUIRED, choices=AXIS_DRIVERS),
    Option(f"{AXIS}.kind", _C, "must agree with the chain's type (modbus: rotary)", REQUIRED, choices=AXIS_KINDS,
           variants=("cia402", "twin")),
    Option(f"{AXIS}.interface", _C, "python-can interface; axes with the same interface and channel share one "
           "bus", REQUIRED, choices=CAN_INTERFACES, variants=_CIA),
    Option(f"{AXIS}.channel", _S, "CAN channel (can0, ...)", REQUIRED, not_empty=True, variants=_CIA),
    Option(f"{AXIS}.bitrate", _I, "CAN bitrate (one per bus)", 500_000, "bit/s", lo=10_000, hi=1_000_000,
           variants=_CIA),
    Option(f"{AXIS}.node_id", _I, "CANopen node id (distinct on a bus)", REQUIRED, lo=1, hi=127, variants=_CIA),
    *_cia402("mm", "linear", MAX_SPEED_MM_S),
    *_cia402("deg", "rotary", MAX_SPEED_DEG_S),
    Option(f"{AXIS}.homing_method", _I, "CiA 402 homing method: 37 (current position is home; 35 older "
           "drives), 17 (negative limit switch)", int(HomingMethod.CURRENT_POSITION), variants=_CIA,
           check=_homing_method, allowed=f"one of {sorted(SUPPORTED_HOMING_METHODS)}"),
    Option(f"{AXIS}.heartbeat_ms", _I, "the drive's heartbeat period; 3 missed is a lost drive", 100, "ms",
           lo=10, hi=1000, variants=_CIA),
    Option(f"{AXIS}.sdo_timeout_s", _N, "SDO reply timeout", 0.3, "s", lo=0.01, hi=5.0, variants=_CIA),
    Option(f"{AXIS}.host", _S, "the controller's address", REQUIRED, not_empty=True, variants=("modbus-tcp",)),
    Option(f"{AXIS}.port", _I, "its TCP port", 502, lo=1, hi=65535, variants=("modbus-tcp",)),
    Option(f"{AXIS}.serial_port", _S, "the serial device (/dev/ttyUSB0)", REQUIRED, not_empty=True,
           variants=("modbus-rtu",)),
    Option(f"{AXIS}.baudrate", _I, "serial baud rate", 115200, "bit/s", lo=1200, hi=4_000_000, variants=("modbus-rtu",)),
    Option(f"{AXIS}.parity", _C, "serial parity", "N", choices=("N", "E", "O"), variants=("modbus-rtu",)),
    Option(f"{AXIS}.device_id", _I, "Modbus unit id", 1, lo=1, hi=247, variants=_MB),
    # the register holds u16 millidegrees: 65.535 deg at most
    Option(f"{AXIS}.following_error_window_deg", _N, "the controller's following error window", 0.5, "deg",
           lo=0.001, hi=65.0, variants=_MB, to="following_window"),
    Option(f"{AXIS}.timeout_s", _N, "reply timeout of one request", 0.3, "s", lo=0.01, hi=10.0, variants=_MB),
    Option(f"{AXIS}.retries", _I, "retries of a request without answer", 0, lo=0, hi=3, variants=_MB),
    *_axis_motion("mm", "linear", MAX_SPEED_MM_S),
    *_axis_motion("deg", "rotary", MAX_SPEED_DEG_S),
    Option(f"{AXIS}.settle_s", _N, "settling time after each move", 0.0, "s", lo=0.0, hi=10.0, variants=_TWIN),
    Option(f"{AXIS}.position_mm", _N, "start position (within the travel)", 0.0, "mm", lo=-MAX_TRAVEL_EDGE,
           hi=MAX_TRAVEL_EDGE, variants=_TWIN, axis_kind="linear", to="position"),
    Option(f"{AXIS}.position_deg", _N, "start position (within the travel)", 0.0, "deg", lo=-MAX_TRAVEL_EDGE,
           hi=MAX_TRAVEL_EDGE, variants=_TWIN, axis_kind="rotary", to="position"),

    Option("rig.camera.source", _C, "the frame source (twin only inside the emulated rig)", REQUIRED,
           choices=CAMERA_SOURCES),
    Option("rig.camera.intrinsics", _S, "K.json (acr camera calibrate), relative to the config file", REQUIRED,
           not_empty=True),
    Option("rig.camera.pulse_us", _I, "trigger pulse length", DEFAULT_PULSE_US, "us", lo=1, hi=1_000_000),
    Option("rig.camera.exposure_s", _N, "exposure recorded in each frame", 0.0, "s", lo=0.0, hi=60.0),
    Option("rig.camera.device", Kind.INDEX_OR_PATH, "v4l2: a /dev/video index, or a path / URL", 0, lo=0, hi=255,
           variants=("v4l2",)),
    Option("rig.camera.width", _I, "v4l2: frame width (0: the device's default)", 0, "px", lo=0, hi=20000,
           variants=("v4l2",)),
    Option("rig.camera.height", _I, "v4l2: frame height (0: the device's default)", 0, "px", lo=0, hi=20000,
           variants=("v4l2",)),
    # the driver's own units (v4l2-ctl --list-ctrls); absent: left as the device has it
    *(Option(f"rig.camera.{c}", _N, f"v4l2: the {c} control, in the driver's units (read back; a refused one "
             "is logged)", unit=u, lo=-1e6, hi=1e6, variants=("v4l2",))
      for c, u in (("exposure", ""), ("gain", ""), ("white_balance_k", "K"), ("focus", ""))),
    Option("rig.camera.folder", _S, "hot-folder: the existing directory the tethering tool writes JPEG/PNG/TIFF "
           "to, relative to the config file (checked when the camera opens)", REQUIRED, not_empty=True,
           variants=("hot-folder",)),
    Option("rig.camera.poll_ms", _N, "hot-folder: poll period", 50.0, "ms", lo=5.0, hi=1000.0,
           variants=("hot-folder",)),
    Option("rig.camera.stable_polls", _I, "hot-folder: a new file is complete once its size and mtime held this "
           "many polls", 2, lo=1, hi=100, variants=("hot-folder",)),
    Option("rig.camera.port", _S, "gphoto2: libgphoto2 port (usb:001,004); \"\": the first camera", "",
           variants=("gphoto2",)),
    Option("rig.camera.keep_on_card", _B, "gphoto2: keep the files on the card (false: deleted once downloaded)",
           False, variants=("gphoto2",)),
    Option("rig.camera.settings", Kind.NAMED_VALUES, "gphoto2: libgphoto2 config names and the camera's own "
           "value strings (gphoto2 --list-config), each checked and read back", {}, variants=("gphoto2",)),
    Option("rig.camera.cti", _S, "genicam: the maker's GenTL producer (.cti), relative to the config file",
           REQUIRED, not_empty=True, variants=("genicam",)),
    Option("rig.camera.serial_number", _S, "genicam: \"\": the first camera", "", variants=("genicam",)),
    Option("rig.camera.trigger_source", _S, "genicam: the hardware trigger line", "Line1", not_empty=True,
           variants=("genicam",)),
    Option("rig.camera.features", Kind.NAMED_VALUES, "genicam: GenICam SFNC names (ExposureTime, Gain, ...), "
           "each read back", {}, variants=("genicam",)),

    Option("rig.trigger.port", _S, "the trigger board's serial device (firmware_protocols/trigger/PROTOCOL.md)",
           REQUIRED, not_empty=True),
    Option("rig.trigger.baud", _I, "serial baud rate", 115200, "bit/s", lo=1200, hi=4_000_000),
    Option("rig.trigger.reply_timeout_s", _N, "reply timeout of one command", DEFAULT_REPLY_TIMEOUT_S, "s",
           lo=0.001, hi=10.0),
)

# The rules over several options, by table (their functions: daemon/config.py check_safe_pose,
# daemon/rig_config.py read_axis, daemon/composition.py, drivers/kinematics.py).
RULES: Final[Mapping[str, str]] = {
    "rig.axes.NAME": "one table per [rig.chain] axis, no other; its kind agrees with the chain's type; "
                     "travel_min < travel_max; the chain's limits lie within the drive's travel; twin: the start "
                     "position within the travel; the travel fits the wire format (cia402: int32 increments, "
                     "modbus: int32 millidegrees); 'transport' is implied by the modbus driver name",
    "rig.chain.axes[]": "names distinct; limits low < high; home within the limits",
    "daemon": "safe_pose names axes of the rig, each in its kind's unit (mm/m linear, deg/rad rotary) and "
              "within its travel (daemon/config.py check_safe_pose, at start and by `acr config check`)",
}

BY_KEY: Final[Mapping[str, Option]] = {o.key: o for o in SCHEMA}
# A [rig] key may be two options of different drivers (following_error_window_deg): the first.
BY_RIG_KEY: Final[Mapping[str, Option]] = {o.key: o for o in reversed(RIG_SCHEMA)}


def options_of(table: str) -> list[Option]:
    """The options of one table (``sites.NAME`` for any site, ``rig.axes.NAME`` for any axis),
    in schema order."""
    return [o for o in SCHEMA + RIG_SCHEMA if o.table == table]


def _bounds(o: Option) -> dict[str, float]:
    lo = {"above" if o.lo_open else "minval": o.lo} if o.lo is not None else {}
    hi = {"below" if o.hi_open else "maxval": o.hi} if o.hi is not None else {}
    return lo | hi


def read(reader: ConfigReader, o: Option) -> Any:
    """Option ``o`` from ``reader`` (its table), typed and bounded, in SI under the unit rule
    (module docstring); None when absent and its default is OWN. Errors are the reader's."""
    default = None if o.default is OWN else o.default
    name = o.name
    if o.kind is Kind.STRING:
        v = reader.getstr(name, default, allow_empty=not o.not_empty)
    elif o.kind is Kind.CHOICE:
        v = reader.getchoice(name, o.choices, default)
    elif o.kind is Kind.BOOLEAN:
        v = reader.getboolean(name, default)
    elif o.kind is Kind.INTEGER:
        assert not (o.lo_open or o.hi_open), "integer bounds are inclusive"
        v = reader.getint(name, default, **_bounds(o))
    elif o.kind is Kind.NUMBER:
        v = reader.getfloat(name, default, **_bounds(o))
    elif o.kind is Kind.VECTOR3:
        v = reader.getfloatlist(name, default, count=3)
        if v is not None and o.lo is not None and not o.lo <= math.hypot(*v) <= o.hi:
            raise reader.error(name, f"length must be {o.lo:g}..{o.hi:g} {o.unit}", v)
    elif o.kind is Kind.INDEX_OR_PATH:
        v = reader.getstr(name) if isinstance(reader.data.get(name), str) else \
            reader.getint(name, default, **_bounds(o))
    elif o.kind is Kind.NAMED_VALUES:
        v = _named_values(reader, name, default)
    elif o.kind is Kind.PAIR:
        v = reader.getfloatlist(name, default, count=2)
    else:
        return _pose(reader.getsection(name, default))
    if v is not None and o.check is not None:
        problem = o.check(v)
        if problem:
            raise reader.error(name, problem, v)
    factor = SI_UNITS[o.unit][1] if o.unit in SI_UNITS else RATE_UNITS.get(o.unit)
    if v is not None and factor is not None:
        v = tuple(x * factor for x in v) if isinstance(v, tuple) else v * factor
    return v


def _named_values(r: ConfigReader, option: str, default: Any) -> dict[str, str | float | bool] | None:
    table = r.get(option, default)
    if table is None:
        return None
    if not isinstance(table, Mapping):
        raise r.error(option, "must be a table of name = value", table)
    for k, v in table.items():
        if not isinstance(v, (str, int, float, bool)):
            raise r.error(f"{option}.{k}", "must be a string, number or boolean", v)
    return dict(table)


def _pose(r: ConfigReader) -> tuple[dict[str, float], dict[str, str]]:
    """(axis -> SI position, axis -> key as written); the unit is checked against the axis kind
    and the value against its travel once the rig is known (daemon/config.py check_safe_pose)."""
    pose: dict[str, float] = {}
    keys: dict[str, str] = {}
    for key in r.options():
        axis, _, unit = key.rpartition("_")
        if not axis or unit not in POSE_UNITS:
            raise r.error(key, f"name the unit: <axis>_{'|'.join(POSE_UNITS)}")
        if axis in pose:
            raise r.error(key, f"axis '{axis}' given twice")
        bound = (SAFE_POSE_MAX_M if unit in ("mm", "m") else SAFE_POSE_MAX_RAD) / POSE_UNITS[unit]
        pose[axis] = r.getfloat(key, minval=-bound, maxval=bound) * POSE_UNITS[unit]
        keys[axis] = key
    r.check_unknown()
    return pose, keys


def applies(o: Option, variant: str = "", axis_kind: str = "") -> bool:
    """Whether ``o`` is an option of its table for this selector value and axis kind."""
    return (not o.variants or variant in o.variants) and (not o.axis_kind or o.axis_kind == axis_kind)


def read_table(reader: ConfigReader, table: str, skip: Iterable[str] = (), *, variant: str = "",
               axis_kind: str = "") -> dict[str, Any]:
    """Every option of ``table`` (schema name: ``sites.NAME`` for any site, ``rig.axes.NAME``
    for any axis) but ``skip``, by field name (``Option.field``); an absent option whose default
    is OWN is left out. ``variant``/``axis_kind``: the [rig] options of that driver, camera source
    or rig type, and of that axis kind only (Option.variants, Option.axis_kind)."""
    out: dict[str, Any] = {}
    for o in options_of(table):
        if o.name not in skip and applies(o, variant, axis_kind) and not o.reader:
            v = read(reader, o)
            if v is not None:
                out[o.field] = v
    return out


def defaults(table: str) -> dict[str, Any]:
    """What an empty ``table`` reads as, by field name in SI (options whose default is OWN left out)."""
    return validated(table, {})


def validated(table: str, values: Mapping[str, Any], *, source: str = "", variant: str = "",
              axis_kind: str = "") -> dict[str, Any]:
    """``values`` (options of ``table`` as a config file spells them: ``aux_translation_mm``)
    checked exactly as the config file's are, by field name in SI: what builds the estimation's
    settings from values of its own goes through here. ConfigError names the first bad one."""
    reader = ConfigReader(dict(values), table, source=source, error=ConfigError)
    out = read_table(reader, table, variant=variant, axis_kind=axis_kind)
    reader.check_unknown()
    return out
