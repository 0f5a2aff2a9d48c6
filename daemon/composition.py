"""The composition root: the daemon config's [rig] table -> drivers or the twin -> a Rig
(drivers/RIG_CONFIG.md documents the table). It sits above drivers/ and twin/ and is the only
module besides daemon/emulated_rig.py (the real drivers wired to device emulators moving the
twin) that imports the twin (tests/test_layering.py).

``type`` picks the builder (RIG_TYPES), [rig.axes.<name>] ``driver`` the axis driver
(open_axis), [rig.camera] ``source`` the frame source (CAMERA_SOURCES). Every option is read
once through the config schema (daemon/config_schema.py RIG_SCHEMA: type, bounds, default;
daemon/rig_config.py for an axis table) and the drivers take the values as given; an unknown
key is a DriverConfigError naming its key path (``[rig.camera] option 'fps' = 30: unknown key
'fps' (known here: ...)``). Devices opened before a failure are shut down again, so a bad
config never leaves a drive enabled.
"""
from __future__ import annotations

import contextlib
import logging
from pathlib import Path
from typing import Callable

from acr.estimation.errors import InputError
from acr.fileio.camera_file import load_camera_file

from acr.drivers.axes.can_network import CanNetworkPool
from acr.drivers.axes.cia402 import CiA402Axis
from acr.drivers.axes.modbus import ModbusAxis
from acr.drivers.axes_rig import AxesRig
from acr.drivers.axis import Axis, AxisTravel, TravelLimits
from acr.drivers.config_reader import ConfigReader, config_message
from acr.drivers.camera import FrameSource, HotFolderSource, TriggeredCamera, V4L2Source
from acr.drivers.camera_settings import V4L2_CONTROLS
from acr.drivers.errors import DriverConfigError
from acr.drivers.kinematics import KinematicChain
from acr.drivers.rig import Rig
from acr.drivers.trigger import TriggerBoard

from . import config_schema as schema
from .rig_config import AxisConfig, axis_config, read_axis

log = logging.getLogger(__name__)

HOME_TIMEOUT_DEFAULT_S = schema.BY_RIG_KEY["rig.home_timeout_s"].default   # the daemon's start-up budget adds it
DEFAULT_SCENE = schema.BY_RIG_KEY["rig.scene"].default      # the shipped CI scene (twin/scenes/ci_small.toml)


def _option(key: str) -> schema.Option:
    return schema.BY_RIG_KEY[key]


def open_axis(name: str, config: AxisConfig, networks: CanNetworkPool | None = None) -> Axis:
    """The driver of one axis, from its schema-read settings (nothing is connected yet).
    ``networks``: the rig's pool, so that CiA 402 axes on one channel share one bus."""
    if config.driver == "cia402":
        return CiA402Axis.on_network(name, config.settings, networks)
    if config.driver == "twin":
        from acr.twin.virtual_axis import VirtualAxis      # an object in memory, no device

        s = config.settings
        return VirtualAxis(name, s.kind, s.limits, s.motion, s.position)
    return ModbusAxis(name, config.settings)


def axis_from_table(name: str, table: dict, *, path: str | None = None,
                    networks: CanNetworkPool | None = None) -> Axis:
    """The driver of one axis as a [rig.axes.NAME] table spells it (``driver`` included);
    errors name ``path`` (default: the axis name)."""
    return open_axis(name, axis_config(name, table, path), networks)


def _chain_axes(section: ConfigReader, chain: KinematicChain) -> dict[str, AxisConfig]:
    """Every [rig.axes.<name>] read (no bus or device is opened): one per chain axis, of the
    chain's kind, its chain limits within the drive's travel (config_schema.RULES)."""
    for name in section.options():
        if name not in chain.names:
            raise section.error(name, f"not an axis of [rig.chain] (axes: {', '.join(chain.names)})", section.get(name))
    configs: dict[str, AxisConfig] = {}
    for name in chain.names:
        sub = section.getsection(name)
        config = read_axis(sub)
        joint = chain.joint(name)
        if config.kind is not joint.kind:
            raise sub.error("kind", f"does not match [rig.chain], which says '{joint.kind.value}'", config.kind.value)
        _check_chain_within_drive(sub, joint, config.settings.limits)   # so the chain's limits (and its home) are the travel
        configs[name] = config
    return configs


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


# -- sources ------------------------------------------------------------------------------
# Each source builder takes the schema-read [rig.camera] values of its source (and the reader,
# for an error found when the camera opens) and returns the opener (called only by build_rig).
def _v4l2(v: dict, base_dir: Path, r: ConfigReader) -> Callable[[], FrameSource]:
    controls = {k: v[k] for k in V4L2_CONTROLS if k in v}
    return lambda: V4L2Source(v["device"], width=v["width"], height=v["height"], controls=controls)


def _hot_folder(v: dict, base_dir: Path, r: ConfigReader) -> Callable[[], FrameSource]:
    folder = base_dir / v["folder"]
    missing = r.error("folder", f"{folder} is not an existing directory", r.get("folder"))

    def open_source() -> FrameSource:
        # checked when the camera opens (daemon start), not by `acr config check`, which may run
        # on another machine: the tethering tool's setup creates the folder, never acr
        if not folder.is_dir():
            raise missing
        return HotFolderSource(folder, poll_s=v["poll_ms"] / 1000.0, stable_polls=v["stable_polls"])
    return open_source


def _gphoto2(v: dict, base_dir: Path, r: ConfigReader) -> Callable[[], FrameSource]:
    def open_source() -> FrameSource:
        from acr.drivers.camera_dslr import GPhoto2Source

        return GPhoto2Source(port=v["port"], settings=v["settings"], keep_on_card=v["keep_on_card"])
    return open_source


def _genicam(v: dict, base_dir: Path, r: ConfigReader) -> Callable[[], FrameSource]:
    def open_source() -> FrameSource:
        from acr.drivers.camera_genicam import GenICamSource

        return GenICamSource(base_dir / v["cti"], serial_number=v["serial_number"],
                             trigger_source=v["trigger_source"], features=v["features"])
    return open_source


CAMERA_SOURCES: dict[str, Callable[[dict, Path, ConfigReader], Callable[[], FrameSource]]] = {
    "v4l2": _v4l2,
    "hot-folder": _hot_folder,
    "gphoto2": _gphoto2,        # extra "dslr": pip install 'acr[dslr]'
    "genicam": _genicam,        # extra "genicam": pip install 'acr[genicam]'

    # "twin" exists only inside the emulated rig (rig type "emulated"): it renders the
    # emulated stage, which a hardware rig does not have.
}
assert tuple(CAMERA_SOURCES) == schema.CAMERA_SOURCES


def trigger_opener(section: dict, path: str = "rig.trigger") -> Callable[[], TriggerBoard]:
    r = ConfigReader(section, path)
    v = schema.read_table(r, "rig.trigger")
    r.check_unknown()
    return lambda: TriggerBoard(v["port"], baudrate=v["baud"], reply_timeout_s=v["reply_timeout_s"])


def _build_camera(r: ConfigReader, trigger_section: ConfigReader, base_dir: Path,
                  opened: list, *, dry: bool = False) -> TriggeredCamera | None:
    """The camera (``dry``: every option and the K.json checked, nothing opened, None)."""
    if r.data.get("source") == "twin":
        raise r.error("source", "needs rig type 'emulated' or 'twin'", "twin")
    source_name = schema.read(r, _option("rig.camera.source"))
    v = schema.read_table(r, "rig.camera", skip=("source",), variant=source_name)
    r.check_unknown()
    try:
        intr = load_camera_file(base_dir / v["intrinsics"]).intrinsics
    except InputError as exc:
        raise r.error("intrinsics", str(exc), r.get("intrinsics")) from None
    open_source = CAMERA_SOURCES[source_name](v, base_dir, r)
    open_trigger = trigger_opener(dict(trigger_section.data))
    if dry:
        return None
    source = open_source()
    opened.append(source)
    trigger = open_trigger()
    opened.append(trigger)
    return TriggeredCamera(trigger, source, intr, pulse_us=v["pulse_us"], exposure_s=v["exposure_s"])


def _read_hardware(section: dict) -> tuple[dict, KinematicChain, dict[str, AxisConfig], ConfigReader, ConfigReader]:
    r = ConfigReader(section, "rig")
    v = schema.read_table(r, "rig", variant="hardware")
    chain = KinematicChain.from_config(r.getsection("chain"))
    axes_section, camera_section, trigger_section = r.getsection("axes"), r.getsection("camera"), r.getsection("trigger")
    r.check_unknown()
    return v, chain, _chain_axes(axes_section, chain), camera_section, trigger_section


def _build_hardware(section: dict, base_dir: Path, *, dry: bool = False) -> Rig | dict[str, AxisTravel]:
    """``dry``: validate every option (and read K.json), open nothing, return each axis' travel."""
    v, chain, configs, camera_section, trigger_section = _read_hardware(section)
    if dry:
        _build_camera(camera_section, trigger_section, base_dir, [], dry=True)
        return {name: AxisTravel(name, chain.joint(name).kind, chain.joint(name).limits) for name in chain.names}
    opened: list = []
    try:
        networks = CanNetworkPool()
        axes: dict[str, Axis] = {}
        for name, config in configs.items():
            axes[name] = open_axis(name, config, networks)
            opened.append(axes[name])
        camera = _build_camera(camera_section, trigger_section, base_dir, opened)
        rig = AxesRig(axes, chain, camera)
        opened = [rig]
        rig.enable_all()
        if v["home_on_start"] == "yes":
            rig.home_all(v["home_timeout_s"])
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


def _sim_options(section: dict, kind: str) -> tuple[Path, int | None, dict]:
    r = ConfigReader(section, "rig")
    v = schema.read_table(r, "rig", variant=kind)
    r.check_unknown()
    seed = v["seed"]                                                    # -1: fresh randomness
    return Path(v["scene"]), (None if seed < 0 else seed), v


def _chain_travel(chain: KinematicChain) -> dict[str, AxisTravel]:
    """A simulated rig's axes: the scene's chain (its emulated drives take the same limits)."""
    return {j.name: AxisTravel(j.name, j.kind, j.limits) for j in chain.joints}


def _build_emulated(section: dict, base_dir: Path, *, dry: bool = False) -> Rig | dict[str, AxisTravel]:
    """[rig] type = "emulated": scene, seed, trigger_reply_timeout_s (``dry``: read the scene only)."""
    from acr.twin.scene import load_scene

    scene, seed, v = _sim_options(section, "emulated")
    loaded = load_scene(resolve_scene(str(scene), base_dir))
    if dry:
        return _chain_travel(loaded.rig.chain)
    from .emulated_rig import EmulatedRig

    return EmulatedRig(loaded, seed=seed, trigger_reply_timeout_s=v["trigger_reply_timeout_s"])


def _build_twin(section: dict, base_dir: Path, *, dry: bool = False) -> Rig | dict[str, AxisTravel]:
    """[rig] type = "twin": scene, seed (the pure twin on a simulated clock; ``dry``: read the scene)."""
    from acr.twin.scene import load_scene

    scene, seed, _ = _sim_options(section, "twin")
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
assert tuple(RIG_TYPES) == schema.RIG_TYPES


def _builder(section: dict) -> Callable[..., Rig | dict[str, AxisTravel]]:
    return RIG_TYPES[schema.read(ConfigReader(section, "rig"), _option("rig.type"))]


@contextlib.contextmanager
def _in_file(source: str):
    """A [rig] problem names the config file first, as every other option's does."""
    try:
        yield
    except DriverConfigError as exc:
        if not source:
            raise
        raise DriverConfigError(f"{source}: {exc}") from None


def build_rig(section: dict, *, base_dir: str | Path, source: str = "") -> Rig:
    """The Rig described by the [rig] table; DriverConfigError names the bad key path (after
    ``source``, the config file, when given)."""
    with _in_file(source):
        rig = _builder(section)(section, Path(base_dir))
    assert isinstance(rig, Rig)
    return rig


def check_rig(section: dict, *, base_dir: str | Path, source: str = "") -> dict[str, AxisTravel]:
    """Validate the [rig] table exactly as build_rig reads it, opening no device, bus, port or
    emulator and creating nothing (files it names, K.json and scenes, are read); each axis'
    kind and travel, for the positions the daemon config gives (daemon.safe_pose)."""
    with _in_file(source):
        travel = _builder(section)(section, Path(base_dir), dry=True)
    assert isinstance(travel, dict)
    return travel


def render_calibration_views(n: int, seed: int, out: Path) -> list[Path]:
    """The twin's ChArUco board scene (twin/scenes/charuco_board.toml) seen from ``n`` planned
    views, written as PNGs under ``out`` (`acr camera twin-views`: a calibration rehearsal that
    an installed package can run; the composition root is where the daemon may reach the twin)."""
    from acr.twin.calibration_views import render_views

    render_views(n, seed, Path(out), progress=False)
    return sorted(Path(out).glob(f"charuco_{seed}_*.png"))
