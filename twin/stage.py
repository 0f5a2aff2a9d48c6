"""The virtual stage: one plant per chain axis, positioning errors, and the true camera pose.

Frames: ``world`` (the scene), ``base`` (rig base, T_world_base from the scene), ``ee`` (end
effector, T_base_ee from forward kinematics of the *physical* axis positions), ``cam`` (the
camera, T_ee_cam = the scene's true hand-eye, unknown to the controller).

Each move draws a positioning error per axis (seeded): a random repeatability error (1 sigma
from the scene) plus half the backlash against the approach direction, so the mechanism stops
short of the target by b/2 whichever way it came. The motor encoder does not see these errors:
``encoder_position()`` reports the commanded position plus the profile progress, the way a
drive reports its motor encoder; ``position()`` is where the load physically is.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Mapping

import numpy as np

from acr.estimation.geometry import Pose
from acr.drivers.kinematics import KinematicChain, KinematicsError
from acr.firmware_protocols.motion_profile import MotionLimits

from .plant import AxisPlant
from .scene import AxisMotion, Scene

# Commands closer than this to the previous target keep the previous approach direction
# (a zero-length move does not take up the backlash).
_SAME_TARGET_TOL = 1e-12


class StagePlant(AxisPlant):
    """An AxisPlant whose every commanded move lands with the stage's positioning error."""

    def __init__(self, name: str, motion: AxisMotion, rng: np.random.Generator, position: float,
                 clock: Callable[[], float]) -> None:
        super().__init__(name, MotionLimits(motion.speed, motion.accel, motion.settle_s), position, clock)
        self.motion = motion
        self._rng = rng
        self._err_lock = threading.Lock()
        self._commanded = float(position)
        self._error = 0.0
        self._direction = 0

    def command_move(self, target: float, speed: float | None = None, accel: float | None = None) -> float:
        """Start moving towards ``target`` (the encoder's target); the load ends at target + error."""
        with self._err_lock:
            d = float(target) - self._commanded
            if abs(d) > _SAME_TARGET_TOL:
                self._direction = 1 if d > 0 else -1
            rep = float(self._rng.normal(0.0, self.motion.repeatability)) if self.motion.repeatability > 0 else 0.0
            self._error = rep - 0.5 * self.motion.backlash * self._direction
            self._commanded = float(target)
            err = self._error
        return super().command_move(float(target) + err, speed, accel)

    def set_position(self, position: float) -> None:
        """Teleport the load to ``position`` exactly (twin set-up; clears the positioning error)."""
        with self._err_lock:
            self._commanded = float(position)
            self._error = 0.0
            self._direction = 0
        super().set_position(position)

    def encoder_position(self) -> float:
        """What the motor encoder reads: the physical position minus the unseen error."""
        with self._err_lock:
            err = self._error
        return self.position() - err

    def commanded(self) -> float:
        with self._err_lock:
            return self._commanded

    def positioning_error(self) -> float:
        with self._err_lock:
            return self._error


class VirtualStage:
    """All axes of the scene's rig. ``clock``: SimClock for the pure twin, time.monotonic for
    the device emulators (which drive ``plant(name)`` directly)."""

    def __init__(self, scene: Scene, clock: Callable[[], float] = time.monotonic, *, seed: int | None = None,
                 positions: Mapping[str, float] | None = None) -> None:
        self.scene = scene
        self.chain: KinematicChain = scene.rig.chain
        self.T_world_base: Pose = scene.rig.T_world_base
        self.T_ee_cam: Pose = scene.T_ee_cam
        self.clock = clock
        start = {**scene.poses.reference, **(positions or {})}
        seqs = np.random.SeedSequence(seed).spawn(len(self.chain.joints))
        self._plants: dict[str, StagePlant] = {
            j.name: StagePlant(j.name, scene.rig.motion[j.name], np.random.default_rng(s), start[j.name], clock)
            for j, s in zip(self.chain.joints, seqs)}

    @property
    def names(self) -> list[str]:
        return self.chain.names

    def plant(self, axis_name: str) -> StagePlant:
        try:
            return self._plants[axis_name]
        except KeyError:
            raise KinematicsError(f"no axis named {axis_name!r} (axes: {', '.join(self.names)})") from None

    def positions(self) -> dict[str, float]:
        """Physical axis positions (SI)."""
        return {n: p.position() for n, p in self._plants.items()}

    def encoder_positions(self) -> dict[str, float]:
        """Axis positions as the encoders report them (SI)."""
        return {n: p.encoder_position() for n, p in self._plants.items()}

    def command(self, positions: Mapping[str, float]) -> float:
        """Check all targets against the limits (drivers.errors.LimitError before anything
        moves), start every axis that must move, and return the time until the slowest is in
        position (profile + settle)."""
        full = {n: self._plants[n].commanded() for n in self.names}
        for n in positions:
            if n not in self._plants:
                raise KinematicsError(f"no axis named {n!r} (axes: {', '.join(self.names)})", axis=n)
        full.update({n: float(v) for n, v in positions.items()})
        self.chain.check_limits(full)
        # An axis already commanded to its target is left alone: no new error, no settle time.
        moving = [n for n in positions if abs(full[n] - self._plants[n].commanded()) > _SAME_TARGET_TOL]
        return max((self._plants[n].command_move(full[n]) for n in moving), default=0.0)

    def teleport(self, positions: Mapping[str, float]) -> None:
        """Set axes to exact positions without motion (twin set-up); limits checked first."""
        full = {**self.encoder_positions(), **positions}
        self.chain.check_limits(full)
        for n, v in positions.items():
            self.plant(n).set_position(float(v))

    def stop(self) -> None:
        for p in self._plants.values():
            p.stop()

    def in_position(self) -> bool:
        return all(p.in_position() for p in self._plants.values())

    def T_base_ee(self) -> Pose:
        """True end-effector pose from the physical positions."""
        return self.chain.forward(self.positions())

    def T_world_cam(self) -> Pose:
        """True camera pose: T_world_base @ T_base_ee(physical q) @ T_ee_cam."""
        return self.T_world_base @ self.T_base_ee() @ self.T_ee_cam

