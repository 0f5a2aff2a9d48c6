"""Twin-only truth shared by the pure twin (TwinRig) and the emulated rig (EmulatedRig):
lighting-epoch checks, seeded stage disturbances, the true remaining camera error, and
``TwinTruth``, the drivers/truth.py GroundTruth both rigs return from ``ground_truth()``.

Frames: ``world`` (scene), ``base`` (rig base), ``ee`` (end effector), ``cam`` (camera).
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from acr.estimation.geometry import Pose, rotvec_to_R

from acr.drivers.errors import LimitError
from acr.drivers.kinematics import KinematicChain
from acr.drivers.truth import Disturbance, pose_error
from .scene import EPOCHS, Perturbation, Scene, SceneError

# The disturbance when the scene declares none: a few centimetres and degrees, like a rig nudged
# between monthly visits, inside the default travel limits (the CI scene declares 40 mm / 3 deg).
DEFAULT_DISTURBANCE = Perturbation(seed=0, translation_m=0.02, rotation_rad=math.radians(2.0))


def check_epoch(scene: Scene, epoch: str) -> str:
    """The epoch name if the scene defines it, else SceneError naming the choices."""
    if epoch not in EPOCHS:
        raise SceneError(f"{scene.name}: unknown epoch {epoch!r} (expected one of {', '.join(EPOCHS)})")
    return epoch


def random_disturbance(seed: int, translation_m: float, rotation_rad: float) -> Pose:
    """A seeded end-effector motion M = T_ee_ref_ee_new with |t| = translation_m and rotation
    angle rotation_rad, about and along uniformly random directions."""
    rng = np.random.default_rng(seed)

    def unit() -> np.ndarray:
        v = rng.standard_normal(3)
        return v / np.linalg.norm(v)

    return Pose(rotvec_to_R(unit() * rotation_rad), unit() * translation_m)


def disturbed_positions(chain: KinematicChain, reference: Mapping[str, float], M: Pose, *,
                        seed: int, device: str) -> dict[str, float]:
    """Axis positions of the reference end-effector pose moved by M (T_ee_ref_ee_new);
    LimitError if the chain cannot produce it."""
    res = chain.inverse(chain.forward(dict(reference)) @ M, initial=dict(reference))
    if res.residual is not None:
        raise LimitError(f"disturbance (seed {seed}) not reachable by the chain", device=device)
    return dict(res.positions)


def camera_error(T_world_cam_ref: Pose, T_world_cam: Pose) -> tuple[float, float]:
    """(translation mm, rotation deg) of T_cam_ref_cam = T_world_cam_ref^-1 T_world_cam."""
    d = T_world_cam_ref.inverse() @ T_world_cam
    return float(np.linalg.norm(d.t) * 1e3), math.degrees(d.rotation_angle())


def disturbance_size(scene: Scene) -> Perturbation:
    """The scene's declared perturbation, else DEFAULT_DISTURBANCE."""
    return scene.poses.perturbation or DEFAULT_DISTURBANCE


class TwinTruth:
    """GroundTruth (drivers/truth.py) of a twin rig: ``rig`` is a TwinRig or an EmulatedRig
    (``scene``, ``stage.T_world_cam()``, ``set_epoch``, ``disturb``, ``go_to_start_pose``)."""

    def __init__(self, rig) -> None:
        self._rig = rig

    def T_world_cam(self) -> Pose:
        return self._rig.stage.T_world_cam()

    def error_to(self, T_world_cam_ref: Pose) -> tuple[float, float]:
        return pose_error(T_world_cam_ref, self._rig.stage.T_world_cam())

    def set_lighting_epoch(self, epoch: str) -> None:
        self._rig.set_epoch(epoch)

    def disturb(self, seed: int) -> Disturbance:
        size = disturbance_size(self._rig.scene)
        return Disturbance(seed, self._rig.disturb(seed, translation_m=size.translation_m,
                                                   rotation_rad=size.rotation_rad))

    def go_to_start(self) -> None:
        self._rig.go_to_start_pose()
