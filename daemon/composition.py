"""The composition root: the daemon config's [rig] table -> drivers or the twin -> a Rig
(drivers/RIG_CONFIG.md documents the table). It sits above drivers/ and twin/ and is the only
module besides daemon/emulated_rig.py (the real drivers wired to device emulators moving the
twin) that imports the twin (tests/test_layering.py).

``type`` picks the builder and every sub-table maps to a driver class through an explicit dict
(Klipper style): [rig.axes.<name>] ``driver`` -> AXIS_DRIVERS, [rig.camera] ``source``
-> CAMERA_SOURCES. Every option is read once with its bounds; an unknown key is a
DriverConfigError naming its key path (``[rig.camera] option 'fps' = 30: unknown key 'fps' (known here: ...)``),
read with the one config reader (drivers/config_reader.py). Devices opened
before a failure are shut down again, so a bad config never leaves a drive enabled.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Final

from acr.estimation.errors import InputError
from acr.fileio.camera_file import load_camera_file

from acr.drivers.axes.can_network import CanNetworkPool
from acr.drivers.axes.cia402 import CiA402Axis
from acr.drivers.axes.cia402 import read_settings as read_cia402_settings
from acr.drivers.axes.modbus import ModbusAxis
from acr.drivers.axes.modbus import read_settings as read_modbus_settings
from acr.drivers.axes_rig import AxesRig
from acr.drivers.axis import Axis, AxisKind, AxisTravel, TravelLimits
from acr.drivers.config_reader import ConfigReader, config_message
from acr.drivers.camera import FrameSource, HotFolderSource, TriggeredCamera, V4L2Source
from acr.drivers.camera_settings import V4L2_CONTROLS
from acr.drivers.errors import DriverConfigError
from acr.drivers.kinematics import KinematicChain
from acr.drivers.rig import Rig
from acr.drivers.trigger import DEFAULT_REPLY_TIMEOUT_S, TriggerBoard

log = logging.getLogger(__name__)

HOME_TIMEOUT_DEFAULT_S = 120.0      # [rig] home_timeout_s (the daemon's start-up budget adds it)

DEFAULT_SCENE = "ci_small"          # the shipped CI scene (twin/scenes/ci_small.toml)


def _modbus(transport: str) -> Callable[[str, dict, CanNetworkPool], Axis]:
    def build(name: str, section: dict, networks: CanNetworkPool) -> Axis:
        if "transport" in section:
            raise DriverConfigError(f"[rig.axes.{name}] option 'transport' is implied by driver = "
                                    f"'modbus-{transport}'")
        return ModbusAxis.from_config(name, {**section, "transport": transport})
    return build


# Builders get the rig's CAN network pool: CiA 402 axes on one channel share one bus.
AXIS_DRIVERS: dict[str, Callable[[str, dict, CanNetworkPool], Axis]] = {
    "cia402": CiA402Axis.from_config,
    "modbus-tcp": _modbus("tcp"),
    "modbus-rtu": _modbus("rtu"),
    # simulated axis, no device (twin/virtual_axis.py)
    "twin": lambda name, section, networks: _virtual_axis(name, section),
}

# The same sections read without opening anything (`acr config check`): the axis kind and the
# drive's travel limits they give.
AXIS_CHECKS: dict[str, Callable[[str, dict], tuple[AxisKind, TravelLimits]]] = {
    "cia402": lambda name, section: _kind_limits(read_cia402_settings(name, section)),
    "modbus-tcp": lambda name, section: _modbus_kind(name, section, "tcp"),
    "modbus-rtu": lambda name, section: _modbus_kind(name, section, "rtu"),
    "twin": lambda name, section: _kind_limits(_virtual_axis(name, section)),      # an object in memory, no device
}


def _kind_limits(settings) -> tuple[AxisKind, TravelLimits]:
    return settings.kind, settings.limits


def _modbus_kind(name: str, section: dict, transport: str) -> tuple[AxisKind, TravelLimits]:
    if "transport" in section:
        raise DriverConfigError(f"[rig.axes.{name}] option 'transport' is implied by driver = 'modbus-{transport}'")
    return AxisKind.ROTARY, read_modbus_settings(name, {**section, "transport": transport}).limits


def _virtual_axis(name: str, section: dict) -> Axis:
    from acr.twin.virtual_axis import VirtualAxis

    return VirtualAxis.from_config(name, section)


def _rekey(exc: DriverConfigError, name: str, path: str) -> DriverConfigError:
    """Driver modules name their section by the axis name; say where it is in the daemon config."""
    msg = str(exc)
    return DriverConfigError(msg.replace(f"[{name}]", f"[{path}]", 1) if f"[{name}]" in msg else f"[{path}] {msg}")


# -- sources ------------------------------------------------------------------------------
CAMERA_COMMON_KEYS = ("source", "intrinsics", "pulse_us", "exposure_s")


# Each source reader validates its options and returns the opener (called only by build_rig).
def _v4l2(section: dict, base_dir: Path) -> Callable[[], FrameSource]:
    r = ConfigReader(section, "rig.camera")
    # ``device``: a /dev/video index, or a path / URL string.
    if isinstance(section.get("device"), str):
        device: int | str = r.getstr("device")
    else:
        device = r.getint("device", 0, minval=0, maxval=255)
    width = r.getint("width", 0, minval=0, maxval=20000)
    height = r.getint("height", 0, minval=0, maxval=20000)
    # the driver's own units (v4l2-ctl --list-ctrls); absent = left as the device has it
    controls = {k: r.getfloat(k, minval=-1e6, maxval=1e6) for k in V4L2_CONTROLS if r.has(k)}
    r.check_unknown()
    return lambda: V4L2Source(device, width=width, height=height, controls=controls)


def _hot_folder(section: dict, base_dir: Path) -> Callable[[], FrameSource]:
    r = ConfigReader(section, "rig.camera")
    folder = base_dir / r.getstr("folder")
    poll_ms = r.getfloat("poll_ms", 50.0, minval=5.0, maxval=1000.0)
    stable = r.getint("stable_polls", 2, minval=1, maxval=100)
    r.check_unknown()
    missing = r.error("folder", f"{folder} is not an existing directory", r.get("folder"))

    def open_source() -> FrameSource:
        # checked when the camera opens (daemon start), not by `acr config check`, which may run
        # on another machine: the tethering tool's setup creates the folder, never acr
        if not folder.is_dir():
            raise missing
        return HotFolderSource(folder, poll_s=poll_ms / 1000.0, stable_polls=stable)
    return open_source


def _gphoto2(section: dict, base_dir: Path) -> Callable[[], FrameSource]:
    r = ConfigReader(section, "rig.camera")
    port = r.getstr("port", "")                    # e.g. "usb:001,004"; "" = the first camera found
    keep = r.getboolean("keep_on_card", False)
    settings = _string_table(r, "settings")        # libgphoto2 config names: iso, shutterspeed, aperture, ...
    r.check_unknown()

    def open_source() -> FrameSource:
        from .camera_dslr import GPhoto2Source

        return GPhoto2Source(port=port, settings=settings, keep_on_card=keep)
    return open_source


def _genicam(section: dict, base_dir: Path) -> Callable[[], FrameSource]:
    r = ConfigReader(section, "rig.camera")
    cti = base_dir / r.getstr("cti")                # the camera maker's GenTL producer (.cti)
    serial = r.getstr("serial_number", "")
    trigger_source = r.getstr("trigger_source", "Line1")
    features = _string_table(r, "features")        # GenICam SFNC names: ExposureTime, Gain, ...
    r.check_unknown()

    def open_source() -> FrameSource:
        from .camera_genicam import GenICamSource

        return GenICamSource(cti, serial_number=serial, trigger_source=trigger_source, features=features)
    return open_source


def _string_table(r: ConfigReader, option: str) -> dict[str, str | float | bool]:
    table = r.get(option, {})
    if not isinstance(table, dict):
        raise r.error(option, "must be a table of name = value", table)
    for k, v in table.items():
        if not isinstance(v, (str, int, float, bool)):
            raise r.error(f"{option}.{k}", "must be a string, number or boolean", v)
    return dict(table)


CAMERA_SOURCES: dict[str, Callable[[dict, Path], Callable[[], FrameSource]]] = {
    "v4l2": _v4l2,
    "hot-folder": _hot_folder,
    "gphoto2": _gphoto2,        # extra "dslr": pip install 'acr[dslr]'
    "genicam": _genicam,        # extra "genicam": pip install 'acr[genicam]'

    # "twin" exists only inside the emulated rig (rig type "emulated"): it renders the
    # emulated stage, which a hardware rig does not have.
}


def trigger_opener(section: dict, path: str = "rig.trigger") -> Callable[[], TriggerBoard]:
    r = ConfigReader(section, path)
    port = r.getstr("port")
    baud = r.getint("baud", 115200, minval=1200, maxval=4_000_000)
    timeout = r.getfloat("reply_timeout_s", DEFAULT_REPLY_TIMEOUT_S, minval=0.001, maxval=10.0)
    r.check_unknown()
    return lambda: TriggerBoard(port, baudrate=baud, reply_timeout_s=timeout)


def _build_camera(section: ConfigReader, trigger_section: ConfigReader, base_dir: Path,
                  opened: list, *, dry: bool = False) -> TriggeredCamera | None:
    """The camera (``dry``: every option and the K.json checked, nothing opened, None)."""
    r = section
    source_name = r.getchoice("source", tuple(CAMERA_SOURCES) + ("twin",))
    if source_name == "twin":
        raise r.error("source", "needs rig type 'emulated' or 'twin'", source_name)
    k_path = base_dir / r.getstr("intrinsics")
    pulse_us = r.getint("pulse_us", 1000, minval=1, maxval=1_000_000)
    exposure_s = r.getfloat("exposure_s", 0.0, minval=0.0, maxval=60.0)
    try:
        intr = load_camera_file(k_path).intrinsics
    except InputError as exc:
        raise r.error("intrinsics", str(exc), r.get("intrinsics")) from None
    open_source = CAMERA_SOURCES[source_name](dict(r.without(*CAMERA_COMMON_KEYS).data), base_dir)
    open_trigger = trigger_opener(dict(trigger_section.data))
    if dry:
        return None
    source = open_source()
    opened.append(source)
    trigger = open_trigger()
    opened.append(trigger)
    return TriggeredCamera(trigger, source, intr, pulse_us=pulse_us, exposure_s=exposure_s)


def _check_axes(section: ConfigReader, chain: KinematicChain) -> dict[str, AxisTravel]:
    """Every [rig.axes.<name>] read as _build_axes reads it (no bus or device is opened); each
    axis' kind and travel (the chain's limits, which must lie within the drive's)."""
    for name in section.options():
        if name not in chain.names:
            raise section.error(name, f"not an axis of [rig.chain] (axes: {', '.join(chain.names)})", section.get(name))
    travel: dict[str, AxisTravel] = {}
    for name in chain.names:
        sub = section.getsection(name)
        check = sub.getchoice("driver", AXIS_CHECKS)
        try:
            kind, drive = check(name, dict(sub.without("driver").data))
        except DriverConfigError as exc:
            raise _rekey(exc, name, sub.path) from None
        joint = chain.joint(name)
        if kind is not joint.kind:
            raise sub.error("kind", f"does not match [rig.chain], which says '{joint.kind.value}'", kind.value)
        _check_chain_within_drive(sub, joint, drive)     # so the chain's limits (and its home) are the travel
        _check_speeds(sub, joint)
        travel[name] = AxisTravel(name, kind, joint.limits)
    return travel


# The fastest a precision positioning stage of a camera rig moves (catalogue linear stages:
# 10-200 mm/s, rotary 10-90 deg/s): a larger speed_<u>_s is a unit slip (m/s for mm/s, rad/s
# for deg/s) or a typo, and would swing a camera into the site.
MAX_SPEED_EDGE: Final = {AxisKind.LINEAR: 500.0, AxisKind.ROTARY: 180.0}     # mm/s, deg/s
SPEED_KEYS: Final = ("speed_{u}_s", "homing_speed_{u}_s")


def _check_chain_within_drive(sub: ConfigReader, joint, drive: TravelLimits) -> None:
    """The chain's limits_<u> must lie within the drive's travel: wider ones promise targets the
    drive refuses (the rig would use the intersection and the config would say otherwise)."""
    u = joint.edge_unit
    lo, hi = joint.limits.low, joint.limits.high
    if lo < drive.low - 1e-9 or hi > drive.high + 1e-9:
        edge = lambda v: joint.to_edge_units(v)       # noqa: E731
        raise sub.error(f"travel_min_{u}", f"the chain's limits_{u} [{edge(lo):g}, {edge(hi):g}] are wider than the "
                        f"drive's travel [{edge(drive.low):g}, {edge(drive.high):g}] {u}: narrow limits_{u} in "
                        f"[rig.chain] (or fix the drive's travel)")


def _check_speeds(sub: ConfigReader, joint) -> None:
    """Speeds within MAX_SPEED_EDGE (the drivers bound them only loosely, at 1e5)."""
    u = joint.edge_unit
    cap = MAX_SPEED_EDGE[joint.kind]
    for pattern in SPEED_KEYS:
        key = pattern.format(u=u)
        value = sub.data.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and value > cap:
            raise sub.error(key, f"{value:g} {u}/s is faster than any camera-rig stage ({cap:g} {u}/s at most): "
                            f"a unit slip?", value)


def _build_axes(section: ConfigReader, chain: KinematicChain, opened: list) -> dict[str, Axis]:
    for name in section.options():
        if name not in chain.names:
            raise section.error(name, f"not an axis of [rig.chain] (axes: {', '.join(chain.names)})", section.get(name))
    axes: dict[str, Axis] = {}
    networks = CanNetworkPool()
    for name in chain.names:
        sub = section.getsection(name)
        driver = sub.getchoice("driver", AXIS_DRIVERS)
        try:
            ax = driver(name, dict(sub.without("driver").data), networks)
        except DriverConfigError as exc:
            raise _rekey(exc, name, sub.path) from None
        spec = chain.joint(name)
        if ax.kind is not spec.kind:
            raise sub.error("kind", f"does not match [rig.chain], which says '{spec.kind.value}'", ax.kind.value)
        axes[name] = ax
        opened.append(ax)
    return axes


def _build_hardware(section: dict, base_dir: Path, *, dry: bool = False) -> Rig | dict[str, AxisTravel]:
    """``dry``: validate every option (and read K.json), open nothing, return each axis' travel."""
    r = ConfigReader(section, "rig")
    r.getstr("type")
    home = r.getchoice("home_on_start", ("yes", "no"), "no") == "yes"
    home_timeout = r.getfloat("home_timeout_s", HOME_TIMEOUT_DEFAULT_S, minval=1.0, maxval=3600.0)
    chain = KinematicChain.from_config(r.getsection("chain"))
    axes_section, camera_section, trigger_section = r.getsection("axes"), r.getsection("camera"), r.getsection("trigger")
    r.check_unknown()
    if dry:
        travel = _check_axes(axes_section, chain)
        _build_camera(camera_section, trigger_section, base_dir, [], dry=True)
        return travel
    opened: list = []
    try:
        axes = _build_axes(axes_section, chain, opened)
        camera = _build_camera(camera_section, trigger_section, base_dir, opened)
        rig = AxesRig(axes, chain, camera)
        opened = [rig]
        rig.enable_all()
        if home:
            rig.home_all(home_timeout)
        return rig
    except BaseException:
        for dev in reversed(opened):
            try:
                dev.shutdown()
            except Exception:                 # the original error matters more
                log.exception("shutdown after a failed start")
        raise


def resolve_scene(value: str, base_dir: Path) -> Path:
    """A shipped scene name (twin/scenes) or a .toml path relative to the config file."""
    from acr.twin.scene import SceneError, shipped_scene

    if not value.endswith(".toml"):
        try:
            return shipped_scene(value)
        except SceneError as exc:
            raise DriverConfigError(config_message("rig.scene", str(exc), value=value)) from None
    p = Path(value)
    return p if p.is_absolute() else base_dir / p


def _sim_options(section: dict, kind: str) -> tuple[Path, int | None, ConfigReader]:
    r = ConfigReader(section, "rig")
    r.getchoice("type", (kind,))
    scene = r.getstr("scene", DEFAULT_SCENE)
    seed = r.getint("seed", -1, minval=-1, maxval=2**31 - 1)           # -1: fresh randomness
    return Path(scene), (None if seed < 0 else seed), r


def _chain_travel(chain: KinematicChain) -> dict[str, AxisTravel]:
    """A simulated rig's axes: the scene's chain (its emulated drives take the same limits)."""
    return {j.name: AxisTravel(j.name, j.kind, j.limits) for j in chain.joints}


def _build_emulated(section: dict, base_dir: Path, *, dry: bool = False) -> Rig | dict[str, AxisTravel]:
    """[rig] type = "emulated": scene, seed, trigger_reply_timeout_s (``dry``: read the scene only)."""
    from acr.twin.scene import load_scene

    scene, seed, r = _sim_options(section, "emulated")
    timeout = r.getfloat("trigger_reply_timeout_s", DEFAULT_REPLY_TIMEOUT_S, minval=0.001, maxval=10.0)
    r.check_unknown()
    loaded = load_scene(resolve_scene(str(scene), base_dir))
    if dry:
        return _chain_travel(loaded.rig.chain)
    from .emulated_rig import EmulatedRig

    return EmulatedRig(loaded, seed=seed, trigger_reply_timeout_s=timeout)


def _build_twin(section: dict, base_dir: Path, *, dry: bool = False) -> Rig | dict[str, AxisTravel]:
    """[rig] type = "twin": scene, seed (the pure twin on a simulated clock; ``dry``: read the scene)."""
    from acr.twin.scene import load_scene

    scene, seed, r = _sim_options(section, "twin")
    r.check_unknown()
    loaded = load_scene(resolve_scene(str(scene), base_dir))
    if dry:
        return _chain_travel(loaded.rig.chain)
    from acr.twin.twin_rig import TwinRig

    return TwinRig(loaded, seed=seed)


RIG_TYPES: dict[str, Callable[..., Rig | dict[str, AxisTravel]]] = {
    "twin": _build_twin,
    "emulated": _build_emulated,
    "hardware": _build_hardware,
}


def build_rig(section: dict, *, base_dir: str | Path) -> Rig:
    """The Rig described by the [rig] table; DriverConfigError names the bad key path."""
    build = ConfigReader(section, "rig").getchoice("type", RIG_TYPES)
    rig = build(section, Path(base_dir))
    assert isinstance(rig, Rig)
    return rig


def check_rig(section: dict, *, base_dir: str | Path) -> dict[str, AxisTravel]:
    """Validate the [rig] table exactly as build_rig reads it, opening no device, bus, port or
    emulator and creating nothing (files it names, K.json and scenes, are read); each axis'
    kind and travel, for the positions the daemon config gives (daemon.safe_pose)."""
    build = ConfigReader(section, "rig").getchoice("type", RIG_TYPES)
    travel = build(section, Path(base_dir), dry=True)
    assert isinstance(travel, dict)
    return travel


def render_calibration_views(n: int, seed: int, out: Path) -> list[Path]:
    """The twin's ChArUco board scene (twin/scenes/charuco_board.toml) seen from ``n`` planned
    views, written as PNGs under ``out`` (`acr camera twin-views`: a calibration rehearsal that
    an installed package can run; the composition root is where the daemon may reach the twin)."""
    from acr.twin.calibration_views import render_views

    render_views(n, seed, Path(out), progress=False)
    return sorted(Path(out).glob(f"charuco_{seed}_*.png"))
