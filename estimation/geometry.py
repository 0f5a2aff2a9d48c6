"""Rigid-body geometry as plain functions and one small value type.

Convention: a ``Pose`` named ``T_a_b`` maps points from frame b into frame a:
X_a = R @ X_b + t. Composition: T_a_c = T_a_b @ T_b_c (``T_a_b.compose(T_b_c)``).
All units are metres and radians.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _as_R(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"rotation must be 3x3, got shape {R.shape}")
    return R


@dataclass(frozen=True)
class Pose:
    """Rigid transform T_a_b (X_a = R X_b + t); the frames live in the variable name."""

    R: np.ndarray
    t: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", _as_R(self.R).copy())
        t = np.asarray(self.t, dtype=np.float64).reshape(3).copy()
        object.__setattr__(self, "t", t)

    @staticmethod
    def identity() -> "Pose":
        return Pose(np.eye(3), np.zeros(3))

    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t
        return T

    def inverse(self) -> "Pose":
        """T_b_a from T_a_b."""
        Rt = self.R.T
        return Pose(Rt, -Rt @ self.t)

    def compose(self, other: "Pose") -> "Pose":
        """T_a_c = T_a_b.compose(T_b_c)."""
        return Pose(self.R @ other.R, self.R @ other.t + self.t)

    def __matmul__(self, other: "Pose") -> "Pose":
        return self.compose(other)

    def apply(self, X_b: np.ndarray) -> np.ndarray:
        """Map Nx3 (or 3,) points from frame b into frame a."""
        X_b = np.asarray(X_b, dtype=np.float64)
        return X_b @ self.R.T + self.t

    def rotation_angle(self) -> float:
        """Rotation angle in radians."""
        return rotation_angle(self.R)

    def rotvec(self) -> np.ndarray:
        return R_to_rotvec(self.R)

    def to_dict(self) -> dict:
        return {"R": self.R.tolist(), "t": self.t.tolist()}

    @staticmethod
    def from_dict(d: dict) -> "Pose":
        return Pose(np.asarray(d["R"], dtype=np.float64), np.asarray(d["t"], dtype=np.float64))


def skew(v: np.ndarray) -> np.ndarray:
    x, y, z = np.asarray(v, dtype=np.float64).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def rotvec_to_R(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: axis-angle vector (radians) to rotation matrix."""
    w = np.asarray(rotvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(w))
    if theta < 1e-12:
        return np.eye(3) + skew(w)
    k = skew(w / theta)
    return np.eye(3) + np.sin(theta) * k + (1.0 - np.cos(theta)) * (k @ k)


def R_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Inverse of rotvec_to_R, stable near 0 and pi."""
    R = _as_R(R)
    cos_theta = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    theta = float(np.arccos(cos_theta))
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-7:
        return 0.5 * w
    if np.pi - theta < 1e-5:
        # Near pi the antisymmetric part vanishes; take the axis from the symmetric part.
        B = (R + np.eye(3)) / 2.0
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        i = int(np.argmax(axis))
        axis = B[:, i] / np.sqrt(max(B[i, i], 1e-300))
        return axis / np.linalg.norm(axis) * theta
    return w * (theta / (2.0 * np.sin(theta)))


def rotation_angle(R: np.ndarray) -> float:
    """Angle of a rotation matrix, radians, in [0, pi]."""
    return float(np.linalg.norm(R_to_rotvec(R)))


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Angle of R_est R_true^T in degrees (the metric of the paper's Table 2)."""
    return float(np.degrees(rotation_angle(_as_R(R_est) @ _as_R(R_true).T)))


def direction_error_deg(t_est: np.ndarray, t_true: np.ndarray) -> float:
    """Angle between two translation directions, degrees. Zero vectors give nan."""
    a = np.asarray(t_est, dtype=np.float64).reshape(3)
    b = np.asarray(t_true, dtype=np.float64).reshape(3)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-15 or nb < 1e-15:
        return float("nan")
    c = np.clip(a @ b / (na * nb), -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD projection onto SO(3))."""
    U, _, Vt = np.linalg.svd(_as_R(R))
    D = np.diag([1.0, 1.0, np.linalg.det(U @ Vt)])
    return U @ D @ Vt
