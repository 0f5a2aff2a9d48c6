"""Hand-eye X = T_ee_cam from the motion pairs of an inspection (pure computation).

Frames: X = T_ee_cam maps camera points to end-effector points. A hand motion B = T_ee_old_ee_new
(the new ee pose in the old ee frame, as commanded) and the camera motion it causes
A = T_cam_old_cam_new satisfy B = X A X^-1 (docs/METHOD.md "Frames and the hand motion"), i.e.

    R_B = R_X R_A R_X^T          (so rotvec(R_B) = R_X rotvec(R_A))
    t_B = R_X t_A + (I - R_B) t_X

A pure stage translation (the reference's aux pair, the paper's init step) is a pair with
R_B = I: it fixes R_X on one direction (R_X t_A = t_B) whatever t_X, and its camera-side
translation is known only as a direction. Rotation is thus observable from one translation pair
and one rotating step; t_X only through (I - R_B), i.e. in proportion to the rotations made,
which is also exactly how much a wrong t_X costs a hand motion (B = X A X^-1 has t_X only as
(I - R_B) t_X).

The estimator is a robust least squares on all pairs (scipy), with a weak prior on X (identity
and 0.5 m unless a previous inspection's estimate is handed in), so an unobserved component of
t_X stays at the prior instead of being invented. The covariance from the Jacobian gives the
uncertainty; ``usable_hand_eye`` decides from it whether the estimate may drive the next motion
and says why not. ``remount`` compares a stored estimate with the one learned from the current
pairs alone. ``calibrate_opencv`` wraps cv2.calibrateHandEye on the same pairs, for the benchmark
(benchmarks/hand_eye_bench.py measures both).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares

from .errors import DegenerateGeometryError, InputError
from .geometry import Pose, R_to_rotvec, rotvec_to_R

# Noise of one pair (1 sigma), measured on the twin's tune scenes at 640x427 under the inspection
# light (against the true camera motions): the reference's aux direction (40 mm at ~3 m) 0.2 deg,
# almost all of it along the optical axis; a step's rotation 0.05 deg on the first (3 deg) step,
# 0.01 deg later; its metric translation 3.1 mm on a 46 mm first step, 0.7 mm on a 9 mm one.
TRANSLATION_DIR_SIGMA_RAD = math.radians(0.3)
# ... except along the optical axis, where a lateral translation's direction is weak (the focus of
# expansion lies far outside the image): 0.2 deg at 3 m, 1.7 deg on a 9 m facade (tune scenes).
TRANSLATION_DIR_AXIAL_SIGMA_RAD = math.radians(3.0)
ROTATION_SIGMA_RAD = math.radians(0.04)
TRANSLATION_SIGMA_M = 0.5e-3
TRANSLATION_SIGMA_FRACTION = 0.06
# The prior when nothing was learned before (our choice): a camera is mounted within ~30 deg
# and ~0.5 m of the flange on any rig this controller drives.
PRIOR_ROTATION_SIGMA_RAD = math.radians(30.0)
PRIOR_TRANSLATION_SIGMA_M = 0.5
# Robust loss (Cauchy) in units of the pairs' sigmas: a pair far beyond ~3 sigma stops pulling (with a
# handful of pairs, one step 2 deg wrong pulled R_X by 3.9 deg in plain least squares, 0.9 deg with
# soft L1, 0.8 deg with Cauchy (0.2 deg without that step; tests/test_hand_eye.py).
ROBUST_SCALE = 3.0
# An estimate drives a motion only if its rotation is known (1 sigma, largest direction) to
# USE_MAX_ROTATION_SIGMA_RAD, or to USE_SIGMA_FRACTION of its own angle (at least 2 sigma away from
# X = I, so more likely better than i2ACR's X = I) within USE_CAP_ROTATION_SIGMA_RAD. A rotation
# error e makes a step of length L miss by ~e L, X = I by |R_X| L (2-10 deg on the rigs of issue
# 11); one 3 deg step fixes its axis to ~0.04/3 rad ~ 0.8 deg, so after the first step sigma is
# 0.8-2.5 deg (synthetic, tests) and the relative rule is what admits it (our choice).
USE_MAX_ROTATION_SIGMA_RAD = math.radians(0.5)
USE_SIGMA_FRACTION = 0.5
USE_CAP_ROTATION_SIGMA_RAD = math.radians(3.0)
# ... and only if the pairs agree with it (RMS of their residuals, in sigmas) and it is a mount
# the prior allows (within 2 prior sigmas): on a site where the estimates themselves were off by
# 10-15 mm per step (tune/palace_wings, 9 m away) the fit put t_X at 1.3 m with residuals ~10 sigma.
USE_MAX_RMS = 3.0
USE_MAX_PRIOR_SIGMAS = 2.0
# Remount: the stored and the newly learned rotation differ by more than this Mahalanobis
# distance under both covariances (chi-square, 3 dof, p = 1e-4 if the covariances were exact;
# they are not: the twin's pairs were up to ~2x noisier than assumed) and by more than the floor
# (a remount moves a camera by more than that); translation likewise where t_X is known.
REMOUNT_CHI2 = 21.1
REMOUNT_MIN_ROTATION_RAD = math.radians(0.5)
REMOUNT_MIN_TRANSLATION_M = 10e-3
# A remount on translation alone is judged only where t_X is known to this (1 sigma).
REMOUNT_MAX_TRANSLATION_SIGMA_M = 5e-3


@dataclass(frozen=True)
class TranslationPair:
    """A pure stage translation: ``t_ee_m`` the hand translation (ee frame, metres) and
    ``t_cam_dir`` the direction of the camera's translation in the old camera frame (t of
    A = T_cam_old_cam_new, any length). R_X t_cam_dir is parallel to t_ee_m."""

    t_ee_m: np.ndarray
    t_cam_dir: np.ndarray
    sigma_rad: float = TRANSLATION_DIR_SIGMA_RAD                 # camera x and y components
    sigma_axial_rad: float = TRANSLATION_DIR_AXIAL_SIGMA_RAD     # the optical-axis component


@dataclass(frozen=True)
class MotionPair:
    """One executed step: ``B`` = T_ee_old_ee_new commanded, ``A`` = T_cam_old_cam_new observed
    with metric translation. B = X A X^-1."""

    B: Pose
    A: Pose
    sigma_rot_rad: float = ROTATION_SIGMA_RAD
    sigma_t_m: float = TRANSLATION_SIGMA_M


@dataclass(frozen=True)
class HandEyeEstimate:
    """X = T_ee_cam with its uncertainty. ``cov``: 6x6 on (rotation perturbation, t_X) with
    R_X = exp(d) R_hat; ``sigma_rot_rad``/``sigma_t_m``: the largest 1-sigma of each block.
    ``rms``: RMS of the data residuals in sigmas (1 = the pairs are as noisy as assumed)."""

    X: Pose
    cov: np.ndarray
    n_translation_pairs: int
    n_motion_pairs: int
    rms: float
    method: str = "lsq"
    residuals: tuple[float, ...] = field(default=())     # per pair, in sigmas (RMS of its rows)

    @property
    def sigma_rot_rad(self) -> float:
        return float(math.sqrt(max(np.linalg.eigvalsh(self.cov[:3, :3]).max(), 0.0)))

    @property
    def sigma_t_m(self) -> float:
        return float(math.sqrt(max(np.linalg.eigvalsh(self.cov[3:, 3:]).max(), 0.0)))

    def to_dict(self) -> dict:
        return {"X": self.X.to_dict(), "cov": np.asarray(self.cov).tolist(),
                "n_translation_pairs": self.n_translation_pairs, "n_motion_pairs": self.n_motion_pairs,
                "rms": float(self.rms), "method": self.method,
                "sigma_rot_deg": math.degrees(self.sigma_rot_rad), "sigma_t_mm": self.sigma_t_m * 1e3,
                "rotvec_deg": np.degrees(self.X.rotvec()).tolist(), "t_mm": (self.X.t * 1e3).tolist()}

    @staticmethod
    def from_dict(d: dict) -> "HandEyeEstimate":
        """Inverse of ``to_dict``; InputError naming the field when it is malformed."""
        try:
            cov = np.asarray(d["cov"], dtype=np.float64)
            est = HandEyeEstimate(Pose.from_dict(d["X"]), cov, int(d["n_translation_pairs"]),
                                  int(d["n_motion_pairs"]), float(d["rms"]), str(d.get("method", "lsq")))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"hand-eye estimate: malformed field ({exc})") from None
        if cov.shape != (6, 6) or not np.all(np.isfinite(cov)) or not np.all(np.isfinite(est.X.matrix())):
            raise InputError("hand-eye estimate: X and a finite 6x6 cov required")
        if np.abs(est.X.R.T @ est.X.R - np.eye(3)).max() > 1e-6 or np.linalg.det(est.X.R) < 0:
            raise InputError("hand-eye estimate: X's R is not a rotation")
        return est


def prior_from(estimate: HandEyeEstimate | None) -> tuple[Pose, np.ndarray]:
    """(X, 6x6 cov) of the prior: a stored estimate's, else identity with the wide default."""
    if estimate is not None:
        return estimate.X, np.asarray(estimate.cov, dtype=np.float64)
    return Pose.identity(), np.diag([PRIOR_ROTATION_SIGMA_RAD ** 2] * 3 + [PRIOR_TRANSLATION_SIGMA_M ** 2] * 3)


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-12:
        raise InputError(f"hand-eye: {what} must be a finite non-zero 3-vector")
    return v / n


def _pair_sigma_t(p: MotionPair) -> float:
    return p.sigma_t_m + TRANSLATION_SIGMA_FRACTION * float(np.linalg.norm(p.A.t))


class _Rows:
    """The pairs as stacked constants (computed once per estimate, not per residual call)."""

    def __init__(self, translations: list[TranslationPair], motions: list[MotionPair]) -> None:
        self.n_t, self.n_m = len(translations), len(motions)
        self.d_cam = np.array([_unit(p.t_cam_dir, "t_cam_dir") for p in translations]).reshape(-1, 3)
        self.d_ee = np.array([_unit(p.t_ee_m, "t_ee_m") for p in translations]).reshape(-1, 3)
        self.w_t = np.array([[1.0 / p.sigma_rad, 1.0 / p.sigma_rad, 1.0 / p.sigma_axial_rad]
                             for p in translations]).reshape(-1, 3)
        self.rv_A = np.array([R_to_rotvec(p.A.R) for p in motions]).reshape(-1, 3)
        self.rv_B = np.array([R_to_rotvec(p.B.R) for p in motions]).reshape(-1, 3)
        self.w_rot = np.array([1.0 / p.sigma_rot_rad for p in motions])
        self.t_A = np.array([p.A.t for p in motions]).reshape(-1, 3)
        self.t_B = np.array([p.B.t for p in motions]).reshape(-1, 3)
        self.I_RB = np.array([np.eye(3) - p.B.R for p in motions]).reshape(-1, 3, 3)
        self.w_tr = np.array([1.0 / _pair_sigma_t(p) for p in motions])

    def blocks(self, R_X: np.ndarray, t_X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Residuals in sigmas: translation pairs (n_t,3), motion rotations and translations (n_m,3)."""
        r_t = (self.d_ee @ R_X - self.d_cam) * self.w_t          # camera frame: R_X^T d_ee - d_cam
        r_rot = (self.rv_A @ R_X.T - self.rv_B) * self.w_rot[:, None]
        r_tr = (self.t_A @ R_X.T + self.I_RB @ t_X - self.t_B) * self.w_tr[:, None]
        return r_t, r_rot, r_tr

    def per_pair(self, R_X: np.ndarray, t_X: np.ndarray) -> tuple[float, ...]:
        r_t, r_rot, r_tr = self.blocks(R_X, t_X)
        m = np.concatenate([r_rot, r_tr], axis=1)
        return tuple(float(np.sqrt(np.mean(r ** 2))) for r in list(r_t) + list(m))


def estimate_hand_eye(translations: list[TranslationPair], motions: list[MotionPair],
                      prior: HandEyeEstimate | None = None) -> HandEyeEstimate:
    """X = T_ee_cam from the pairs (robust least squares around the prior, see the module doc).

    Raises InputError on malformed pairs, DegenerateGeometryError when there are no pairs.
    """
    if not translations and not motions:
        raise DegenerateGeometryError("hand-eye: no motion pairs")
    X0, P0 = prior_from(prior)
    try:
        W0 = np.linalg.cholesky(np.linalg.inv(P0)).T        # W0^T W0 = P0^-1
    except np.linalg.LinAlgError:
        raise InputError("hand-eye: the prior's covariance is not positive definite") from None

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return rotvec_to_R(x[:3]) @ X0.R, X0.t + x[3:]

    rows = _Rows(translations, motions)

    def fun(x: np.ndarray) -> np.ndarray:
        R_X, t_X = unpack(x)
        return np.concatenate([b.ravel() for b in rows.blocks(R_X, t_X)] + [W0 @ x])

    sol = least_squares(fun, np.zeros(6), loss="cauchy", f_scale=ROBUST_SCALE, method="trf")
    R_X, t_X = unpack(sol.x)
    data = np.concatenate([b.ravel() for b in rows.blocks(R_X, t_X)])
    J = sol.jac
    try:
        cov = np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        raise DegenerateGeometryError("hand-eye: singular normal matrix") from None
    # The pairs noisier than assumed: widen the covariance (never narrow it below the model's).
    dof = len(data) - 6
    rms = float(np.sqrt(np.mean(data ** 2)))
    if dof > 0:
        cov = cov * max(1.0, float(data @ data) / dof)
    return HandEyeEstimate(Pose(R_X, t_X), 0.5 * (cov + cov.T), len(translations), len(motions), rms,
                           residuals=rows.per_pair(R_X, t_X))


def consistent_hand_eye(est: HandEyeEstimate) -> tuple[bool, str]:
    """Whether the pairs agree with ``est`` and it is a plausible mount (worth keeping as the next
    inspection's prior even while too uncertain to drive a motion), and why (not)."""
    if est.rms > USE_MAX_RMS:
        return False, f"the pairs disagree with the hand-eye fit (residual RMS {est.rms:.1f} sigma, limit {USE_MAX_RMS:.1f})"
    angle, dist = est.X.rotation_angle(), float(np.linalg.norm(est.X.t))
    if angle > USE_MAX_PRIOR_SIGMAS * PRIOR_ROTATION_SIGMA_RAD or dist > USE_MAX_PRIOR_SIGMAS * PRIOR_TRANSLATION_SIGMA_M:
        return False, f"implausible hand-eye ({math.degrees(angle):.1f} deg, {dist * 1e3:.0f} mm)"
    return True, "consistent"


def usable_hand_eye(est: HandEyeEstimate | None) -> tuple[bool, str]:
    """Whether ``est`` may map the next camera motion to a hand motion, and why (not)."""
    if est is None:
        return False, "no hand-eye estimate yet"
    s = est.sigma_rot_rad
    limit = min(max(USE_MAX_ROTATION_SIGMA_RAD, USE_SIGMA_FRACTION * est.X.rotation_angle()), USE_CAP_ROTATION_SIGMA_RAD)
    if s > limit:
        return False, (f"hand-eye rotation known only to {math.degrees(s):.2f} deg "
                       f"(limit {math.degrees(limit):.2f} deg for an estimate of {math.degrees(est.X.rotation_angle()):.1f} deg)")
    ok, why = consistent_hand_eye(est)
    if not ok:
        return False, why
    return True, f"hand-eye rotation known to {math.degrees(s):.3f} deg, translation to {est.sigma_t_m * 1e3:.1f} mm"


@dataclass(frozen=True)
class RemountVerdict:
    """Whether the stored X and the one learned from this inspection's pairs disagree."""

    remounted: bool
    rotation_change_rad: float
    translation_change_m: float
    reason: str


def remount(stored: HandEyeEstimate, fresh: HandEyeEstimate) -> RemountVerdict:
    """Compare a stored X with one learned without it (``fresh``: no prior from ``stored``).

    A change counts when its Mahalanobis distance under both covariances exceeds REMOUNT_CHI2
    and it exceeds the floor; translation only where both know t_X to
    REMOUNT_MAX_TRANSLATION_SIGMA_M. Refuses (remounted False, reason says so) while the fresh
    rotation is not yet determined.
    """
    dr = R_to_rotvec(fresh.X.R @ stored.X.R.T)
    dt = fresh.X.t - stored.X.t
    dR, dT = float(np.linalg.norm(dr)), float(np.linalg.norm(dt))
    if fresh.sigma_rot_rad > USE_CAP_ROTATION_SIGMA_RAD:
        return RemountVerdict(False, dR, dT, "not judged: this inspection's pairs do not determine the rotation yet")
    m2_rot = float(dr @ np.linalg.solve(fresh.cov[:3, :3] + stored.cov[:3, :3], dr))
    if m2_rot > REMOUNT_CHI2 and dR > REMOUNT_MIN_ROTATION_RAD:
        return RemountVerdict(True, dR, dT, f"hand-eye rotation changed by {math.degrees(dR):.2f} deg "
                              f"(Mahalanobis {math.sqrt(m2_rot):.1f})")
    if max(fresh.sigma_t_m, stored.sigma_t_m) <= REMOUNT_MAX_TRANSLATION_SIGMA_M:
        m2_t = float(dt @ np.linalg.solve(fresh.cov[3:, 3:] + stored.cov[3:, 3:], dt))
        if m2_t > REMOUNT_CHI2 and dT > REMOUNT_MIN_TRANSLATION_M:
            return RemountVerdict(True, dR, dT, f"hand-eye translation changed by {dT * 1e3:.1f} mm "
                                  f"(Mahalanobis {math.sqrt(m2_t):.1f})")
    return RemountVerdict(False, dR, dT, f"consistent: rotation {math.degrees(dR):.2f} deg, "
                          f"translation {dT * 1e3:.1f} mm apart")


def motion_pairs_to_stations(motions: list[MotionPair]) -> tuple[list[Pose], list[Pose]]:
    """Chain consecutive pairs into absolute stations for cv2: T_base_ee_k (base = ee_0) and
    T_cam_k_target (target = cam_0). Pairs must be consecutive (one inspection's steps)."""
    T_base_ee, T_cam_target = [Pose.identity()], [Pose.identity()]
    for p in motions:
        T_base_ee.append(T_base_ee[-1] @ p.B)
        T_cam_target.append(p.A.inverse() @ T_cam_target[-1])
    return T_base_ee, T_cam_target


def calibrate_opencv(motions: list[MotionPair], method: int = cv2.CALIB_HAND_EYE_PARK) -> Pose:
    """cv2.calibrateHandEye on consecutive motion pairs (it needs >= 2 with non-parallel axes and
    cannot use pure translations). Returns X = T_ee_cam (OpenCV's cam2gripper)."""
    if len(motions) < 2:
        raise DegenerateGeometryError(f"cv2.calibrateHandEye: {len(motions)} motion pairs, needs 2")
    T_base_ee, T_cam_target = motion_pairs_to_stations(motions)
    R, t = cv2.calibrateHandEye([p.R for p in T_base_ee], [p.t.reshape(3, 1) for p in T_base_ee],
                                [p.R for p in T_cam_target], [p.t.reshape(3, 1) for p in T_cam_target],
                                method=method)
    if R is None or not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
        raise DegenerateGeometryError("cv2.calibrateHandEye returned no solution")
    return Pose(np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64).reshape(3))
