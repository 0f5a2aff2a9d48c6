"""What only a simulated rig knows: the true camera pose, and the twin's controls.

A rig offers it through ``Rig.ground_truth()`` (drivers/rig.py): the digital twin and the
emulated rig return their GroundTruth, hardware returns None. Truth is measured and reported
(the remaining error of an inspection), never used to decide anything.

Frames: ``world`` is the scene frame, ``cam`` the camera (OpenCV); T_world_cam maps camera
points to the world (X_world = R X_cam + t).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from acr.estimation.geometry import Pose


@dataclass(frozen=True)
class Disturbance:
    """An applied seeded stage disturbance: M = T_ee_ref_ee_new (the new end-effector pose in the
    reference end-effector frame), and its size."""

    seed: int
    M: Pose

    @property
    def translation_m(self) -> float:
        return float(np.linalg.norm(self.M.t))

    @property
    def rotation_rad(self) -> float:
        return float(self.M.rotation_angle())


class GroundTruth(Protocol):
    """The simulated rig's truth and controls (twin/truth.py implements it for both twin rigs)."""

    def T_world_cam(self) -> Pose:
        """The true camera pose now (camera -> world)."""
        ...

    def error_to(self, T_world_cam_ref: Pose) -> tuple[float, float]:
        """(translation m, rotation rad) of T_cam_ref_cam = T_world_cam_ref^-1 T_world_cam."""
        ...

    def set_lighting_epoch(self, epoch: str) -> None:
        """Switch the scene's light ("reference" or "inspection"); an error names the epochs."""
        ...

    def disturb(self, seed: int) -> Disturbance:
        """Move the stage to the reference pose disturbed by a seeded random motion of the
        scene's declared size (else the twin's default size)."""
        ...

    def go_to_start(self) -> None:
        """Move the stage to the scene's start of inspection (its start pose or perturbation)."""
        ...


def pose_error(T_world_cam_ref: Pose, T_world_cam: Pose) -> tuple[float, float]:
    """(translation m, rotation rad) of T_cam_ref_cam = T_world_cam_ref^-1 T_world_cam."""
    d = T_world_cam_ref.inverse() @ T_world_cam
    return float(np.linalg.norm(d.t)), float(d.rotation_angle())
