"""Absolute scale (estimation/scale.py): arrow solver vs the dense SVD oracle, known scale
recovered through Eqs. 13-15, outlier robustness, and the sign of the translation direction."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from acr.estimation.errors import DegenerateGeometryError, InputError, TooFewFeaturesError
from acr.estimation.geometry import rotvec_to_R
from acr.estimation.scale import (
    iteration_scale, metric_pose_from_reference_depth, metric_pose_pnp, reference_depth, scale_from_reference_depth,
    solve_depth_scale, sparse_depth,
    translation_direction_pure,
)

K = np.array([[1600.0, 0, 960], [0, 1600.0, 640], [0, 0, 1]])


def synth(n, rng, *, S=0.08, noise_px=0.0, outliers=0.0, R=None, t=(0.6, 0.2, 0.1)):
    """Points 3-5 m in front of camera a; X_b = R X_a + t_dir S."""
    X = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1.3, 1.3, n), rng.uniform(3, 5, n)])
    R = rotvec_to_R([0.01, -0.02, 0.005]) if R is None else R
    t = np.asarray(t, float) / np.linalg.norm(t)
    Xb = X @ R.T + t * S
    pa = X @ K.T
    pa = pa[:, :2] / pa[:, 2:]
    pb = Xb @ K.T
    pb = pb[:, :2] / pb[:, 2:]
    pa = pa + rng.normal(0, noise_px, pa.shape) if noise_px else pa
    pb = pb + rng.normal(0, noise_px, pb.shape) if noise_px else pb
    bad = rng.random(n) < outliers
    pb[bad] = rng.uniform([0, 0], [1920, 1280], (int(bad.sum()), 2))
    return pa, pb, R, t, X[:, 2], Xb[:, 2]


def _y(r):
    return np.concatenate([r.d_a, r.d_b, [r.s]])


@pytest.mark.parametrize("noise_px", [0.0, 0.5])
def test_arrow_solver_agrees_with_dense_oracle(noise_px):
    rng = np.random.default_rng(3)
    pa, pb, R, t, _, _ = synth(150, rng, noise_px=noise_px)
    fast = solve_depth_scale(pa, pb, K, R, t, max_epipolar_px=None)
    dense = solve_depth_scale(pa, pb, K, R, t, method="dense", max_epipolar_px=None)
    rel = np.max(np.abs(_y(fast) - _y(dense))) / np.max(np.abs(_y(dense)))
    assert rel < 1e-8
    assert fast.residual == pytest.approx(dense.residual, rel=1e-4, abs=1e-9)


def test_known_scale_gives_exact_depths_without_noise():
    rng = np.random.default_rng(4)
    pa, pb, R, t, Da, Db = synth(300, rng, S=0.1)
    r = solve_depth_scale(pa, pb, K, R, t)
    D_a, D_b = sparse_depth(r, 0.1)
    np.testing.assert_allclose(D_a, Da, rtol=1e-9)
    np.testing.assert_allclose(D_b, Db, rtol=1e-9)
    est = iteration_scale(r, Da)
    assert est.S == pytest.approx(0.1, rel=1e-9)


def test_scale_within_half_percent_with_noise_and_outliers():
    rng = np.random.default_rng(5)
    pa, pb, R, t, Da, _ = synth(3000, rng, S=0.06, noise_px=0.5, outliers=0.2)
    r = solve_depth_scale(pa, pb, K, R, t)
    est = iteration_scale(r, Da)
    assert abs(est.S / 0.06 - 1) < 0.005
    assert est.n_used > 2000
    # The fixed-depth route agrees.
    alt = scale_from_reference_depth(pa, pb, K, R, t, Da)
    assert abs(alt.S / 0.06 - 1) < 0.005


def test_reversed_direction_gives_negative_scale():
    rng = np.random.default_rng(6)
    pa, pb, R, t, Da, _ = synth(200, rng, S=0.05)
    r = solve_depth_scale(pa, pb, K, R, -t)
    assert np.all(r.d_a[r.used] > 0)
    assert iteration_scale(r, Da).S == pytest.approx(-0.05, rel=1e-6)


def test_reference_depth_chain_eq13_eq14():
    """Paper's route: (I0, I_init) with a known 40 mm translation gives D0; (ref, I0) gives D_ref."""
    rng = np.random.default_rng(7)
    X_ref = np.column_stack([rng.uniform(-2, 2, 400), rng.uniform(-1.3, 1.3, 400), rng.uniform(3, 5, 400)])
    R_0_ref = rotvec_to_R([0.02, 0.03, -0.01])
    t_0_ref = np.array([0.05, -0.02, 0.03])
    X0 = X_ref @ R_0_ref.T + t_0_ref
    t_init = np.array([0.0, 0.04, 0.0])             # X_init = X0 + t_init (pure translation)
    Xi = X0 + t_init
    proj = lambda X: (X @ K.T)[:, :2] / (X @ K.T)[:, 2:]
    r0 = solve_depth_scale(proj(X0), proj(Xi), K, np.eye(3), t_init)
    D0, _ = sparse_depth(r0, 0.04)
    # Keypoint identities: I0 keypoints are a shuffled subset seen in both pairs (L <= J).
    idx0 = rng.permutation(400)
    sub = np.arange(0, 400, 2)
    r_ref = solve_depth_scale(proj(X_ref)[sub], proj(X0)[sub], K, R_0_ref, t_0_ref)
    ref_idx, D_ref = reference_depth(r_ref, sub, idx0[sub], idx0, D0)
    np.testing.assert_array_equal(ref_idx, sub)
    np.testing.assert_allclose(D_ref, X_ref[sub, 2], rtol=1e-8)


def test_pure_translation_direction_and_sign():
    rng = np.random.default_rng(8)
    t_true = np.array([0.3, -0.9, 0.1])
    pa, pb, _, t, _, _ = synth(500, rng, S=0.05, noise_px=0.5, outliers=0.2, R=np.eye(3), t=t_true)
    t_est, inl = translation_direction_pure(pa, pb, K)
    assert np.degrees(np.arccos(np.clip(t_est @ t, -1, 1))) < 1.0
    assert 0.7 * 500 < inl.sum() < 0.85 * 500


def test_bad_inputs_are_typed_errors():
    rng = np.random.default_rng(9)
    pa, pb, R, t, _, _ = synth(10, rng)
    with pytest.raises(InputError, match="shape"):
        solve_depth_scale(pa, pb[:5], K, R, t)
    with pytest.raises(DegenerateGeometryError, match="zero"):
        solve_depth_scale(pa, pb, K, R, np.zeros(3))
    r = solve_depth_scale(pa, pb, K, R, t)
    with pytest.raises(InputError, match="positive"):
        sparse_depth(r, -1.0)


def test_metric_pose_from_reference_depth_near_convergence():
    """A 0.8 mm, 0.01 deg remaining motion: no translation direction given (pure-rotation start),
    2% depth noise, 0.3 px pixel noise; LM on the reprojection recovers the metric T_cur_ref."""
    rng = np.random.default_rng(10)
    R = rotvec_to_R(np.radians([0.006, -0.008, 0.002]))
    t = np.array([0.5e-3, -0.6e-3, 0.2e-3])
    pa, pb, R, t_dir, Da, _ = synth(2000, rng, S=float(np.linalg.norm(t)), noise_px=0.3, R=R, t=t)
    D_noisy = Da * (1 + rng.normal(0, 0.02, Da.shape))
    R_est, t_est, n = metric_pose_from_reference_depth(pa, pb, K, D_noisy, np.eye(3), np.zeros(3))
    assert n > 1900
    # Far points make a small translation and a small rotation nearly interchangeable (0.2 mm at
    # 4 m is 0.08 px): what must be right is the motion of the image, and the order of t.
    assert np.linalg.norm(t_est - t) < 0.35e-3
    X = np.column_stack([(pa - K[:2, 2]) / K[0, 0], np.ones(len(pa))]) * Da[:, None]
    proj = lambda R_, t_: (X @ R_.T + t_) @ K.T
    q_est, q_true = proj(R_est, t_est), proj(R, t)
    diff = q_est[:, :2] / q_est[:, 2:] - q_true[:, :2] / q_true[:, 2:]
    assert np.mean(np.linalg.norm(diff, axis=1)) < 0.05


def test_metric_pose_pnp_recovers_a_large_step_without_any_direction():
    """A 40 mm, 3 deg step (the first ACR iteration) with 1% depth noise, 0.3 px noise and 25%
    outliers: RANSAC PnP on the reference depth gets the metric T_cur_ref with no direction given."""
    rng = np.random.default_rng(11)
    R = rotvec_to_R(np.radians([1.5, -2.0, 1.2]))
    t = np.array([0.025, -0.028, 0.012])
    pa, pb, R, _, Da, _ = synth(1500, rng, S=float(np.linalg.norm(t)), noise_px=0.3, outliers=0.25, R=R, t=t)
    R_est, t_est, n = metric_pose_pnp(pa, pb, K, Da * (1 + rng.normal(0, 0.01, Da.shape)))
    assert 0.65 * 1500 < n < 0.8 * 1500          # the inliers, not the outliers
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(R_est @ R.T)[0])) < 0.02
    assert np.linalg.norm(t_est - t) < 0.8e-3    # < 2% of the step


def test_metric_pose_pnp_refuses_without_depth():
    rng = np.random.default_rng(12)
    pa, pb, *_ = synth(50, rng)
    with pytest.raises(TooFewFeaturesError):
        metric_pose_pnp(pa, pb, K, np.full(50, np.nan))
