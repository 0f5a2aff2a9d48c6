"""Twin-only truth shared by the pure twin (TwinRig) and the emulated rig (EmulatedRig):
lighting-epoch checks, seeded stage disturbances and the true remaining camera error.

Frames: ``world`` (scene), ``base`` (rig base), ``ee`` (end effector), ``cam`` (camera).
"""
from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from estimation.geometry import Pose, rotvec_to_R

from drivers.errors import LimitError
from drivers.kinematics import KinematicChain
from .scene import EPOCHS, Scene, SceneError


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
