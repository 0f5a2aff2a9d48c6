"""Hand-eye estimator (estimation/hand_eye.py) on synthetic pairs with a known X = T_ee_cam."""
from __future__ import annotations

import math

import numpy as np
import pytest

from acr.estimation.errors import DegenerateGeometryError
from acr.estimation.geometry import Pose, R_to_rotvec, rotvec_to_R
from acr.estimation.hand_eye import (
    ROTATION_SIGMA_RAD, TRANSLATION_DIR_SIGMA_RAD, TRANSLATION_SIGMA_M, MotionPair, TranslationPair,
    calibrate_opencv, estimate_hand_eye, remount, usable_hand_eye,
)

X_TRUE = Pose(rotvec_to_R(np.radians([6.0, -5.0, 3.0])), np.array([0.09, -0.12, 0.06]))   # 8.4 deg, 161 mm


def _rot_err_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    return math.degrees(float(np.linalg.norm(R_to_rotvec(R_est @ R_true.T))))


def _noisy_rotation(R: np.ndarray, sigma: float, rng) -> np.ndarray:
    return rotvec_to_R(rng.normal(0.0, sigma, 3)) @ R


def synthetic_pairs(X: Pose, rng, n_motions: int, noise: float = 1.0, step_m: float = 0.04,
                    step_deg: float = 3.0) -> tuple[list[TranslationPair], list[MotionPair]]:
    """One aux translation (40 mm along ee x) and n steps of ~step_m / step_deg about random
    axes, the camera side observed with the estimator's nominal noise times ``noise``."""
    t_aux = np.array([0.04, 0.0, 0.0])
    d_cam = X.R.T @ t_aux / 0.04
    d_cam = _noisy_rotation(np.eye(3), noise * TRANSLATION_DIR_SIGMA_RAD / math.sqrt(2), rng) @ d_cam
    translations = [TranslationPair(t_aux, d_cam)]
    motions = []
    for _ in range(n_motions):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        t = rng.normal(size=3)
        B = Pose(rotvec_to_R(axis * math.radians(step_deg)), t / np.linalg.norm(t) * step_m)
        A = X.inverse() @ B @ X
        A_obs = Pose(_noisy_rotation(A.R, noise * ROTATION_SIGMA_RAD / math.sqrt(3), rng),
                     A.t + rng.normal(0.0, noise * TRANSLATION_SIGMA_M / math.sqrt(3), 3))
        motions.append(MotionPair(B, A_obs))
    return translations, motions


def test_one_translation_and_one_step_give_the_rotation():
    """Aux translation + one 3 deg step (20 seeds): rotation of an 8.4 deg X within 2.5 deg on
    every seed, 1 deg on average (a 3 deg rotation with 0.04 deg noise fixes its axis to ~0.8
    deg), and the reported sigma covers the error (< 3 sigma)."""
    errs, usable = [], 0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        tr, mo = synthetic_pairs(X_TRUE, rng, 1)
        est = estimate_hand_eye(tr, mo)
        err = _rot_err_deg(est.X.R, X_TRUE.R)
        errs.append(err)
        assert err < 2.5, (seed, err)
        assert err < 3 * math.degrees(est.sigma_rot_rad), (seed, err, math.degrees(est.sigma_rot_rad))
        usable += usable_hand_eye(est)[0]
    assert float(np.mean(errs)) < 1.0
    assert usable >= 17            # the rest: a step axis close to the aux direction, refused


def test_three_steps_give_the_translation():
    """Three steps about non-parallel axes: t_X (161 mm) within 20 mm, rotation within 1 deg."""
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        tr, mo = synthetic_pairs(X_TRUE, rng, 3)
        est = estimate_hand_eye(tr, mo)
        assert _rot_err_deg(est.X.R, X_TRUE.R) < 1.0
        assert float(np.linalg.norm(est.X.t - X_TRUE.t)) < 20e-3, (seed, est.X.t)
        assert float(np.linalg.norm(est.X.t - X_TRUE.t)) < 4 * est.sigma_t_m


def test_a_translation_alone_does_not_determine_the_rotation():
    """One pure translation fixes R_X on one direction only: refused, with the reason."""
    tr, _ = synthetic_pairs(X_TRUE, np.random.default_rng(0), 0)
    est = estimate_hand_eye(tr, [])
    ok, why = usable_hand_eye(est)
    assert not ok and "known only to" in why
    with pytest.raises(DegenerateGeometryError):
        estimate_hand_eye([], [])


def test_robust_to_one_bad_step():
    """Four steps, one with its camera rotation 2 deg off (a wrong estimate): rotation within
    1 deg (plain least squares: 3.9 deg; without the bad step 0.2 deg)."""
    rng = np.random.default_rng(7)
    tr, mo = synthetic_pairs(X_TRUE, rng, 4)
    bad = mo[1]
    mo[1] = MotionPair(bad.B, Pose(rotvec_to_R(np.radians([2.0, 0.0, 0.0])) @ bad.A.R, bad.A.t))
    est = estimate_hand_eye(tr, mo)
    assert _rot_err_deg(est.X.R, X_TRUE.R) < 1.0
    assert max(est.residuals) == est.residuals[2]          # the bad pair stands out (aux pair is index 0)


def test_remount_flips_on_a_changed_x():
    """X learned once, then pairs of the same mount (consistent, 7 seeds) and of a camera
    remounted by 5 deg / 30 mm (remounted), each judged from one aux translation + two steps
    (with the nominal pair noise, changes below ~4 deg are not separable after two steps)."""
    stored = estimate_hand_eye(*synthetic_pairs(X_TRUE, np.random.default_rng(1), 4))
    for seed in range(2, 9):
        v = remount(stored, estimate_hand_eye(*synthetic_pairs(X_TRUE, np.random.default_rng(seed), 2)))
        assert not v.remounted, v.reason
    X_new = Pose(rotvec_to_R(np.radians([0.0, 5.0, 0.0])) @ X_TRUE.R, X_TRUE.t + np.array([0.03, 0.0, 0.0]))
    moved = estimate_hand_eye(*synthetic_pairs(X_new, np.random.default_rng(3), 2))
    v = remount(stored, moved)
    assert v.remounted and "rotation changed by" in v.reason, v.reason
    assert abs(math.degrees(v.rotation_change_rad) - 5.0) < 1.5


def test_prior_carries_the_unobserved_part():
    """With a stored estimate as prior, one aux translation alone keeps the stored rotation
    usable and as good as the stored one (within 0.05 deg of its error)."""
    stored = estimate_hand_eye(*synthetic_pairs(X_TRUE, np.random.default_rng(4), 4))
    tr, _ = synthetic_pairs(X_TRUE, np.random.default_rng(5), 0)
    est = estimate_hand_eye(tr, [], prior=stored)
    assert usable_hand_eye(est)[0]
    assert _rot_err_deg(est.X.R, X_TRUE.R) < _rot_err_deg(stored.X.R, X_TRUE.R) + 0.05


def test_opencv_wrapper_on_exact_pairs():
    """cv2.calibrateHandEye through the station chaining recovers X from 3 exact steps."""
    _, mo = synthetic_pairs(X_TRUE, np.random.default_rng(6), 3, noise=0.0, step_deg=8.0)
    X = calibrate_opencv(mo)
    assert _rot_err_deg(X.R, X_TRUE.R) < 1e-3
    assert float(np.linalg.norm(X.t - X_TRUE.t)) < 1e-4
