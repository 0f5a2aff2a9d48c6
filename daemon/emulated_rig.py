"""The emulated rig: the REAL drivers talking to device emulators on virtual buses.

What runs (the daemon's default rig, ``[rig] type = "emulated"``):
- the twin's ``VirtualStage`` on ``time.monotonic``: one plant per axis, with the scene's speeds,
  positioning errors and the true camera pose;
- per linear axis a CiA 402 drive emulator on one python-can ``virtual`` channel (node ids
  1, 2, ...) and a ``CiA402Axis`` (the drivers share one bus, ``CanNetworkPool``); per rotary axis a Modbus TCP stage controller emulator on
  127.0.0.1 (ephemeral port) and a ``ModbusAxis``;
- the trigger board emulator on a pty and a ``TriggerBoard`` opened with pyserial; each pulse
  snapshots the stage's true T_world_cam and the twin renderer draws the image
  (``TwinFrameSource``);
- an ``AxesRig`` over those drivers: images follow the stage positions.

The drives' encoders count from the plant's zero (absolute encoders; no homing run needed) and,
as on the twin, do not see the stage's positioning error (``_EncoderView``).
Every limit and guard stays on (CONTRIBUTING.md: no test mode that switches safety off).

Frames: ``world`` (scene), ``base`` (rig base), ``ee`` (end effector), ``cam`` (camera).
"""
from __future__ import annotations

import logging
import math
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from acr.estimation.geometry import Pose
from acr.firmware_protocols.motion_profile import MotionLimits
from acr.firmware_protocols.cia402.emulator import CiA402Emulator, CiA402EmulatorConfig
from acr.firmware_protocols.modbus_stage.emulator import ModbusStageEmulator
from acr.firmware_protocols.trigger.emulator import TriggerBoardEmulator

from acr.drivers.axes.can_network import CanNetworkPool
from acr.drivers.axes.cia402 import CiA402Axis
from acr.drivers.axes.modbus import ModbusAxis
from acr.drivers.axes_rig import AxesRig
from acr.drivers.axis import Axis, AxisKind
from acr.drivers.camera import TriggeredCamera
from acr.twin.camera import TwinFrameSource

from acr.twin.render import Renderer
from acr.twin.scene import Scene, load_scene, shipped_scene
from acr.twin.stage import StagePlant, VirtualStage
from acr.twin.truth import TwinTruth, camera_error, check_epoch, disturbance_size, disturbed_positions, random_disturbance
from acr.drivers.trigger import DEFAULT_REPLY_TIMEOUT_S, TriggerBoard
from .rig_config import axis_config

log = logging.getLogger(__name__)

INCREMENTS_PER_MM = 1000              # 1 um per increment, a typical linear-encoder resolution
# Heartbeat 200 ms: a drive that drops off the bus is noticed after 3 periods (0.6 s), inside
# the 1 s fault budget. Measured (benchmarks/rig_bench.py): 100 ms cost 1.7-2.3 % of a core
# while holding (emulators included), 200 ms 1.1 %.
HEARTBEAT_MS = 200
# Drive TPDO period while moving: arrival is signalled by the statusword edge (event-driven), so
# the periodic position only feeds displays; 10 Hz instead of the emulator's 20 Hz default
# halves the bus traffic while waiting for a move (benchmarks/rig_bench.py). The drive's
# following-error check runs at this period too: a stall is still seen well inside 1 s.
TPDO_PERIOD_MOVING_S = 0.1
DEFAULT_SCENE = "ci_small"


class _EncoderView:
    """A StagePlant as the drive's motor encoder sees it: the positioning error (repeatability,
    backlash) stays invisible, as on the twin, so the controller cannot read the truth off the
    drives; the renderer uses the physical pose."""

    def __init__(self, plant: StagePlant) -> None:
        self._plant = plant

    @property
    def name(self) -> str:
        return self._plant.name

    @property
    def limits(self) -> MotionLimits:
        return self._plant.limits

    # what the drive emulators use of a plant (firmware_protocols/*/emulator.py), the position
    # the encoder's
    def position(self) -> float:
        return self._plant.encoder_position()

    def command_move(self, target: float, speed: float | None = None, accel: float | None = None) -> float:
        return self._plant.command_move(target, speed, accel)

    def stop(self) -> None:
        self._plant.stop()

    def freeze(self) -> None:
        self._plant.freeze()

    def is_moving(self) -> bool:
        return self._plant.is_moving()

    def in_position(self) -> bool:
        return self._plant.in_position()

    def remaining_seconds(self) -> float:
        return self._plant.remaining_seconds()


class EmulatedRig(AxesRig):
    """See the module docstring. ``seed``: positioning errors and sensor noise (None: fresh)."""

    def __init__(self, scene: Scene | str | Path = DEFAULT_SCENE, *, seed: int | None = None,
                 trigger_reply_timeout_s: float = DEFAULT_REPLY_TIMEOUT_S) -> None:
        if not isinstance(scene, Scene):
            p = Path(scene)
            scene = load_scene(p if p.suffix == ".toml" else shipped_scene(str(scene)))
        self.scene = scene
        self._seed = seed
        self._epoch = "reference"
        self.stage = VirtualStage(scene, time.monotonic, seed=seed)
        self.renderer = Renderer(scene)
        self.renderer.build_textures()         # the first trigger must not wait for them
        self.channel = f"acr-emulated-{uuid.uuid4().hex[:8]}"
        self.emulators: dict[str, CiA402Emulator | ModbusStageEmulator] = {}
        self.trigger_emulator: TriggerBoardEmulator | None = None
        axes: dict[str, Axis] = {}
        camera = None
        networks = CanNetworkPool()            # the CiA 402 drivers share one bus and notifier
        try:
            node = 0
            for j in scene.rig.chain.joints:
                motion = scene.rig.motion[j.name]
                plant = _EncoderView(self.stage.plant(j.name))
                if j.kind is AxisKind.LINEAR:
                    node += 1
                    emu = CiA402Emulator(self.channel, node, plant,
                                         CiA402EmulatorConfig(increments_per_unit=INCREMENTS_PER_MM * 1e3,
                                                              motion_update_s=TPDO_PERIOD_MOVING_S)).start()
                    self.emulators[j.name] = emu
                    # read as a [rig.axes.NAME] table is (daemon/config_schema.py), so the scene's
                    # values meet the same bounds as a hardware config's
                    axes[j.name] = CiA402Axis.on_network(j.name, axis_config(j.name, {
                        "driver": "cia402", "interface": "virtual", "channel": self.channel, "node_id": node,
                        "kind": "linear", "increments_per_mm": INCREMENTS_PER_MM,
                        "travel_min_mm": j.limits.low * 1e3, "travel_max_mm": j.limits.high * 1e3,
                        "speed_mm_s": motion.speed * 1e3, "accel_mm_s2": motion.accel * 1e3,
                        "heartbeat_ms": HEARTBEAT_MS}).settings, networks)
                else:
                    emu = ModbusStageEmulator(plant, "127.0.0.1", 0, device_id=1).start()
                    self.emulators[j.name] = emu
                    axes[j.name] = ModbusAxis(j.name, axis_config(j.name, {
                        "driver": "modbus-tcp", "host": "127.0.0.1", "port": emu.port, "device_id": 1,
                        "travel_min_deg": math.degrees(j.limits.low), "travel_max_deg": math.degrees(j.limits.high),
                        "speed_deg_s": math.degrees(motion.speed), "accel_deg_s2": math.degrees(motion.accel)}).settings)
            source = TwinFrameSource(self._render, self.stage.T_world_cam, lambda: self._epoch,
                                     render_at_exposure=self._render)
            self.trigger_emulator = TriggerBoardEmulator(source.on_trigger)
            try:
                board = TriggerBoard(self.trigger_emulator.port, reply_timeout_s=trigger_reply_timeout_s,
                                     device=f"trigger board {self.trigger_emulator.port} (emulated)")
            except BaseException:
                source.shutdown()
                raise
            camera = TriggeredCamera(board, source, scene.camera.intrinsics, exposure_s=scene.camera.exposure_s,
                                     device="camera (twin)")
            super().__init__(axes, scene.rig.chain, camera)
            self.enable_all()
        except BaseException:
            self._release(axes, camera)
            raise

    def _render(self, T_world_cam: Pose, epoch: str, count: int, exposure_scale: float = 1.0) -> np.ndarray:
        seed = None if self._seed is None else int(np.random.SeedSequence([self._seed, count]).generate_state(1)[0])
        return self.renderer.render(T_world_cam, epoch, seed, exposure_scale=exposure_scale).image

    # -- twin-only controls, delegated to the twin objects ---------------------------------
    @property
    def epoch(self) -> str:
        return self._epoch

    def set_epoch(self, epoch: str) -> None:
        self._epoch = check_epoch(self.scene, epoch)

    def disturb(self, seed: int, *, translation_m: float | None = None, rotation_rad: float | None = None,
                timeout: float = 60.0) -> Pose:
        """Drive (through the real drivers) to the reference pose moved by a random end-effector
        motion M = T_ee_ref_ee_new, |t| = translation_m, angle rotation_rad; returns M.
        Defaults: the scene's perturbation, else twin/truth.py's DEFAULT_DISTURBANCE."""
        size = disturbance_size(self.scene)
        translation_m = size.translation_m if translation_m is None else translation_m
        rotation_rad = size.rotation_rad if rotation_rad is None else rotation_rad
        M = random_disturbance(seed, translation_m, rotation_rad)
        self.move_axes(disturbed_positions(self.chain, self.scene.poses.reference, M, seed=seed,
                                           device="emulated rig"), timeout=timeout)
        return M

    def go_to_reference_pose(self, timeout: float = 60.0) -> None:
        self.move_axes(dict(self.scene.poses.reference), timeout=timeout)

    def go_to_start_pose(self, timeout: float = 60.0) -> None:
        """Drive to the start of inspection: the scene's start positions, its perturbation of the
        reference, or the reference itself."""
        p = self.scene.poses
        if p.start is not None:
            self.move_axes(dict(p.start), timeout=timeout)
        elif p.perturbation is not None:
            self.disturb(p.perturbation.seed, timeout=timeout)
        else:
            self.go_to_reference_pose(timeout)

    def ground_truth(self) -> TwinTruth:
        return TwinTruth(self)

    def true_T_world_cam(self) -> Pose:
        """The stage's true camera pose (X_world = R X_cam + t), from the physical positions."""
        return self.stage.T_world_cam()

    def reference_T_world_cam(self) -> Pose:
        return self.scene.T_world_cam_at(self.scene.poses.reference)

    def true_error_to(self, T_world_cam_ref: Pose) -> tuple[float, float]:
        """(translation mm, rotation deg) between the true camera pose and T_world_cam_ref."""
        return camera_error(T_world_cam_ref, self.stage.T_world_cam())

    # -- shutdown -------------------------------------------------------------------------
    def _release(self, axes: dict[str, Axis], camera: Any) -> None:
        for n, ax in axes.items():
            try:
                ax.shutdown()
            except Exception:
                log.exception("axis %s: shutdown failed", n)
        if camera is not None:
            try:
                camera.shutdown()
            except Exception:
                log.exception("camera: shutdown failed")
        for n, emu in self.emulators.items():
            try:
                emu.stop()
            except Exception:
                log.exception("emulator of axis %s: stop failed", n)
        if self.trigger_emulator is not None:
            self.trigger_emulator.close()

    def _shutdown(self) -> None:
        super()._shutdown()
        self._release({}, None)
