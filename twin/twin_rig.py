"""The pure digital twin of the rig: drivers.rig.Rig over a virtual stage, a renderer and a SimClock.

Frames: ``world`` (scene), ``base`` (rig base), ``ee`` (end effector), ``cam`` (camera). The
controller sees only the Rig interface: encoder positions, images, elapsed simulated time. The
truth (T_world_cam, the hand-eye T_ee_cam) is available through the twin-only methods for tests
and benchmarks.

Time: every move advances the simulated clock by the slowest axis' profile plus its settle time;
every capture by the camera's exposure plus readout (from the scene).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from acr.estimation.camera_model import Intrinsics
from acr.estimation.geometry import Pose
from acr.drivers.errors import MotionTimeout
from acr.drivers.axis import AxisKind
from acr.drivers.rig import AxisReport, Frame, MoveReport, Rig, check_exposure_scale
from .plant import SimClock
from .render import Renderer
from .scene import Scene, load_scene
from .stage import VirtualStage
from .truth import TwinTruth, camera_error, check_epoch, disturbed_positions, random_disturbance


class TwinRig(Rig):
    """Rig implementation on the twin. ``seed`` fixes positioning errors, sensor noise and
    disturbances (None: fresh randomness). Starts at the scene's reference pose, reference epoch.
    ``renderer``: reuse one (its textures are built once), e.g. across the runs of a benchmark."""

    def __init__(self, scene: Scene | str | Path, *, seed: int | None = None,
                 renderer: Renderer | None = None) -> None:
        self.scene = scene if isinstance(scene, Scene) else load_scene(scene)
        self.clock = SimClock()
        self._seed = seed
        self.stage = VirtualStage(self.scene, self.clock, seed=seed)
        self.renderer = renderer if renderer is not None else Renderer(self.scene)
        self._epoch = "reference"
        self._sequence = 0

    # -- Rig interface ----------------------------------------------------------------------
    @property
    def intrinsics(self) -> Intrinsics:
        return self.scene.camera.intrinsics

    def capture(self, timeout: float = 10.0) -> Frame:
        """Render at the true camera pose under the current epoch; costs exposure + readout."""
        return self._capture(1.0)

    def capture_exposure(self, scale: float, timeout: float = 10.0) -> Frame:
        """As ``capture``, the sensor exposed ``scale`` times as long (the renderer's sensor
        multiplies the radiance by the exposure before noise, clipping and the gamma)."""
        return self._capture(check_exposure_scale(scale), {"exposure_scale": float(scale)})

    def _capture(self, scale: float, meta: dict | None = None) -> Frame:
        cam = self.scene.camera
        t_trigger = self.clock()
        self._sequence += 1
        noise_seed = None if self._seed is None else int(
            np.random.SeedSequence([self._seed, self._sequence]).generate_state(1)[0])
        r = self.renderer.render(self.stage.T_world_cam(), self._epoch, noise_seed, exposure_scale=scale)
        self.clock.advance(cam.exposure_s * scale + cam.readout_s)
        return Frame(image=r.image, timestamp=t_trigger, sequence=self._sequence, exposure_s=cam.exposure_s * scale,
                     meta={"source": "twin", "epoch": self._epoch, **(meta or {})})

    def move_relative(self, T_ee_new: Pose, timeout: float = 60.0) -> MoveReport:
        """Move the end effector to T_ee_new (new ee pose in the current ee frame, as the
        encoders see it); limits checked before any axis moves."""
        q_now = self.stage.encoder_positions()
        T_base_target = self.stage.chain.forward(q_now) @ T_ee_new
        res = self.stage.chain.inverse(T_base_target, initial=q_now)
        self.stage.chain.check_limits(res.positions)
        return self._execute(res.positions, timeout, res.residual)

    def move_axes(self, positions: dict[str, float], timeout: float = 60.0) -> MoveReport:
        full = {**self.stage.encoder_positions(), **positions}
        self.stage.chain.check_limits(full)
        return self._execute(full, timeout, None)

    def axis_positions(self) -> dict[str, float]:
        return self.stage.encoder_positions()

    def stop(self) -> None:
        self.stage.stop()

    def elapsed_seconds(self) -> float:
        return self.clock()

    def axes_report(self) -> list[AxisReport]:
        q = self.stage.encoder_positions()
        return [AxisReport(j.name, j.kind is AxisKind.LINEAR, q[j.name], (j.limits.low, j.limits.high), True, True,
                           "", "twin") for j in self.stage.chain.joints]

    def home(self, timeout: float = 120.0) -> None:
        """The twin has no reference switches: homing drives every axis to the chain's home."""
        self._execute({j.name: j.home for j in self.stage.chain.joints}, timeout, None)

    def _shutdown(self) -> None:
        pass        # nothing to release: no threads or devices outside a render call

    def _execute(self, targets: Mapping[str, float], timeout: float, residual: Pose | None) -> MoveReport:
        seconds = self.stage.command(targets)
        if seconds > timeout:
            self.clock.advance(timeout)
            self.stage.stop()
            raise MotionTimeout(f"move needs {seconds:.3f} s of simulated time, timeout {timeout:.3f} s",
                                device="twin")
        self.clock.advance(seconds)
        return MoveReport(target_positions=dict(targets), reached_positions=self.stage.encoder_positions(),
                          seconds=seconds, unexecuted=residual)

    # -- twin-only controls -----------------------------------------------------------------
    @property
    def epoch(self) -> str:
        return self._epoch

    def set_epoch(self, epoch: str) -> None:
        self._epoch = check_epoch(self.scene, epoch)

    def go_to_reference_pose(self) -> None:
        """Teleport to the scene's reference axis positions (no simulated time)."""
        self.stage.teleport(self.scene.poses.reference)

    def go_to_start_pose(self) -> None:
        """Teleport to the start of inspection: explicit positions, the scene's perturbation of
        the reference, or the reference itself."""
        p = self.scene.poses
        if p.start is not None:
            self.stage.teleport(p.start)
        elif p.perturbation is not None:
            self.disturb(p.perturbation.seed, translation_m=p.perturbation.translation_m,
                         rotation_rad=p.perturbation.rotation_rad)
        else:
            self.go_to_reference_pose()

    def disturb(self, seed: int, *, translation_m: float, rotation_rad: float) -> Pose:
        """Teleport to the reference pose moved by a random end-effector motion M (returned:
        T_ee_ref_ee_new) with |t| = translation_m and rotation angle rotation_rad."""
        M = random_disturbance(seed, translation_m, rotation_rad)
        self.stage.teleport(disturbed_positions(self.stage.chain, self.scene.poses.reference, M,
                                                seed=seed, device="twin"))
        return M

    def true_T_world_cam(self) -> Pose:
        return self.stage.T_world_cam()

    def ground_truth(self) -> TwinTruth:
        return TwinTruth(self)

    def reference_T_world_cam(self) -> Pose:
        """True camera pose at the scene's reference axis positions (no positioning error)."""
        return self.scene.T_world_cam_at(self.scene.poses.reference)

    def true_error_to(self, T_world_cam_ref: Pose) -> tuple[float, float]:
        """(translation mm, rotation deg) between the true camera pose and T_world_cam_ref."""
        return camera_error(T_world_cam_ref, self.stage.T_world_cam())
