"""Build the rig from the daemon config's [rig] table (drivers/RIG_CONFIG.md documents it).

``type`` picks the builder and every sub-table maps to a driver class through an explicit dict
(Klipper style, STYLE.md): [rig.axes.<name>] ``driver`` -> AXIS_DRIVERS, [rig.camera] ``source``
-> CAMERA_SOURCES. Every option is read once with its bounds; an unknown key is a
DriverConfigError naming its key path (``[rig.camera] unknown option 'fps'``). Devices opened
before a failure are shut down again, so a bad config never leaves a drive enabled.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Mapping

from estimation.camera_model import load_camera_file
from estimation.errors import InputError

from .axes.can_network import CanNetworkPool
from .axes.cia402 import CiA402Axis
from .axes.config import SectionReader
from .axes.modbus import ModbusAxis
from .axes_rig import AxesRig
from .axis import Axis
from .camera import FrameSource, HotFolderSource, TriggeredCamera, V4L2Source
from .errors import DriverConfigError
from .kinematics import KinematicChain
from .rig import Rig
from .trigger import DEFAULT_REPLY_TIMEOUT_S, TriggerBoard

log = logging.getLogger(__name__)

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

def _virtual_axis(name: str, section: dict) -> Axis:
    from twin.virtual_axis import VirtualAxis       # the registry is the one door into the twin

    return VirtualAxis.from_config(name, section)


def _sub(section: Mapping, key: str, path: str) -> dict:
    if key not in section:
        raise DriverConfigError(f"[{path}] missing table '{key}'")
    v = section[key]
    if not isinstance(v, dict):
        raise DriverConfigError(f"[{path}.{key}] must be a table, got {type(v).__name__}")
    return v


def _rekey(exc: DriverConfigError, name: str, path: str) -> DriverConfigError:
    """Driver modules name their section by the axis name; say where it is in the daemon config."""
    msg = str(exc)
    return DriverConfigError(msg.replace(f"[{name}]", f"[{path}]", 1) if f"[{name}]" in msg else f"[{path}] {msg}")


# -- sources ------------------------------------------------------------------------------
CAMERA_COMMON_KEYS = ("source", "intrinsics", "pulse_us", "exposure_s")


def _v4l2(section: dict, base_dir: Path) -> FrameSource:
    r = SectionReader("rig.camera", section)
    # ``device``: a /dev/video index, or a path / URL string.
    if isinstance(section.get("device"), str):
        device: int | str = r.string("device")
    else:
        device = r.integer("device", 0, lo=0, hi=255)
    width = r.integer("width", 0, lo=0, hi=20000)
    height = r.integer("height", 0, lo=0, hi=20000)
    r.finish()
    return V4L2Source(device, width=width, height=height)


def _hot_folder(section: dict, base_dir: Path) -> FrameSource:
    r = SectionReader("rig.camera", section)
    folder = base_dir / r.string("folder")
    poll_ms = r.number("poll_ms", 50.0, lo=5.0, hi=1000.0)
    stable = r.integer("stable_polls", 2, lo=1, hi=100)
    r.finish()
    return HotFolderSource(folder, poll_s=poll_ms / 1000.0, stable_polls=stable)


CAMERA_SOURCES: dict[str, Callable[[dict, Path], FrameSource]] = {
    "v4l2": _v4l2,
    "hot-folder": _hot_folder,
    # "twin" exists only inside the emulated rig (rig type "emulated"): it renders the
    # emulated stage, which a hardware rig does not have.
}


def build_trigger(section: dict, path: str = "rig.trigger") -> TriggerBoard:
    r = SectionReader(path, section)
    port = r.string("port")
    baud = r.integer("baud", 115200, lo=1200, hi=4_000_000)
    timeout = r.number("reply_timeout_s", DEFAULT_REPLY_TIMEOUT_S, lo=0.001, hi=10.0)
    r.finish()
    return TriggerBoard(port, baudrate=baud, reply_timeout_s=timeout)


def _build_camera(section: dict, trigger_section: dict, base_dir: Path, opened: list) -> TriggeredCamera:
    r = SectionReader("rig.camera", {k: v for k, v in section.items() if k in CAMERA_COMMON_KEYS})
    source_name = r.string("source", choices=tuple(CAMERA_SOURCES) + ("twin",))
    if source_name == "twin":
        raise DriverConfigError("[rig.camera] option 'source' = 'twin' needs rig type 'emulated' or 'twin'")
    k_path = base_dir / r.string("intrinsics")
    pulse_us = r.integer("pulse_us", 1000, lo=1, hi=1_000_000)
    exposure_s = r.number("exposure_s", 0.0, lo=0.0, hi=60.0)
    try:
        intr = load_camera_file(k_path).intrinsics
    except InputError as exc:
        raise DriverConfigError(f"[rig.camera] option 'intrinsics': {exc}") from None
    r.finish()
    source = CAMERA_SOURCES[source_name]({k: v for k, v in section.items() if k not in CAMERA_COMMON_KEYS},
                                         base_dir)
    opened.append(source)
    trigger = build_trigger(trigger_section)
    opened.append(trigger)
    return TriggeredCamera(trigger, source, intr, pulse_us=pulse_us, exposure_s=exposure_s)


def _build_axes(section: dict, chain: KinematicChain, opened: list) -> dict[str, Axis]:
    for name in section:
        if name not in chain.names:
            raise DriverConfigError(f"[rig.axes.{name}] not an axis of [rig.chain] (axes: {', '.join(chain.names)})")
    axes: dict[str, Axis] = {}
    networks = CanNetworkPool()
    for name in chain.names:
        path = f"rig.axes.{name}"
        sub = _sub(section, name, "rig.axes")
        driver = sub.get("driver")
        if driver not in AXIS_DRIVERS:
            raise DriverConfigError(f"[{path}] option 'driver' = {driver!r} not one of {', '.join(AXIS_DRIVERS)}")
        try:
            ax = AXIS_DRIVERS[driver](name, {k: v for k, v in sub.items() if k != "driver"}, networks)
        except DriverConfigError as exc:
            raise _rekey(exc, name, path) from None
        spec = chain.joint(name)
        if ax.kind is not spec.kind:
            raise DriverConfigError(f"[{path}] driver kind '{ax.kind.value}' but [rig.chain] says '{spec.kind.value}'")
        axes[name] = ax
        opened.append(ax)
    return axes


def _build_hardware(section: dict, base_dir: Path) -> Rig:
    tables = ("chain", "axes", "camera", "trigger")
    r = SectionReader("rig", {k: v for k, v in section.items() if k not in tables})
    r.string("type")
    home = r.string("home_on_start", "no", choices=("yes", "no")) == "yes"
    home_timeout = r.number("home_timeout_s", 120.0, lo=1.0, hi=3600.0)
    r.finish()
    try:
        chain = KinematicChain.from_config(_sub(section, "chain", "rig"), source="[rig.chain]")
    except DriverConfigError as exc:
        raise DriverConfigError(str(exc)) from None
    opened: list = []
    try:
        axes = _build_axes(_sub(section, "axes", "rig"), chain, opened)
        camera = _build_camera(_sub(section, "camera", "rig"), _sub(section, "trigger", "rig"), base_dir, opened)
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
    from twin.scene import SceneError, shipped_scene

    if not value.endswith(".toml"):
        try:
            return shipped_scene(value)
        except SceneError as exc:
            raise DriverConfigError(f"[rig] option 'scene': {exc}") from None
    p = Path(value)
    return p if p.is_absolute() else base_dir / p


def _sim_options(section: dict, kind: str) -> tuple[Path, int | None, SectionReader]:
    r = SectionReader("rig", section)
    r.string("type", choices=(kind,))
    scene = r.string("scene", DEFAULT_SCENE)
    seed = r.integer("seed", -1, lo=-1, hi=2**31 - 1)           # -1: fresh randomness
    return Path(scene), (None if seed < 0 else seed), r


def _build_emulated(section: dict, base_dir: Path) -> Rig:
    """[rig] type = "emulated": scene, seed, trigger_reply_timeout_s."""
    from twin.emulated_rig import EmulatedRig
    from twin.scene import load_scene

    scene, seed, r = _sim_options(section, "emulated")
    timeout = r.number("trigger_reply_timeout_s", DEFAULT_REPLY_TIMEOUT_S, lo=0.001, hi=10.0)
    r.finish()
    return EmulatedRig(load_scene(resolve_scene(str(scene), base_dir)), seed=seed, trigger_reply_timeout_s=timeout)


def _build_twin(section: dict, base_dir: Path) -> Rig:
    """[rig] type = "twin": scene, seed (the pure twin on a simulated clock)."""
    from twin.scene import load_scene
    from twin.twin_rig import TwinRig

    scene, seed, r = _sim_options(section, "twin")
    r.finish()
    return TwinRig(load_scene(resolve_scene(str(scene), base_dir)), seed=seed)


RIG_TYPES: dict[str, Callable[[dict, Path], Rig]] = {
    "twin": _build_twin,
    "emulated": _build_emulated,
    "hardware": _build_hardware,
}


def build_rig(section: dict, *, base_dir: str | Path) -> Rig:
    """The Rig described by the [rig] table; DriverConfigError names the bad key path."""
    if not isinstance(section, dict):
        raise DriverConfigError(f"[rig] must be a table, got {type(section).__name__}")
    kind = section.get("type")
    if kind not in RIG_TYPES:
        raise DriverConfigError(f"[rig] option 'type' = {kind!r} not one of {', '.join(RIG_TYPES)}")
    return RIG_TYPES[kind](section, Path(base_dir))
