"""Homography decomposition and hypothesis selection against exact synthetic geometry."""
import numpy as np
import pytest

from acr.estimation.errors import TooFewFeaturesError
from acr.estimation.geometry import direction_error_deg, rotation_error_deg, rotvec_to_R
from acr.estimation.homography_pose import (decompose_homography, fit_homography, plane_homography,
                                        select_hypothesis, transfer_error_px)

K = np.array([[900.0, 0, 320], [0, 900.0, 240], [0, 0, 1]])


def _plane_points(n, d, rng, count=80, spread=0.12):
    """Pixels of points on n^T X = d seen by the ref camera."""
    x = np.c_[rng.uniform(-spread, spread, (count, 2)), np.ones(count)]
    X = x * (d / (x @ n))[:, None]
    return X


def _project(X):
    x = X @ K.T
    return x[:, :2] / x[:, 2:3]


def _scene(rng):
    R = rotvec_to_R(np.radians([0.8, -1.5, 0.4]))
    t = np.array([0.1, 0.02, -0.03])
    n = np.array([0.2, -0.1, 1.0])
    n /= np.linalg.norm(n)
    d = 3.0
    X = _plane_points(n, d, rng)
    return R, t, n, d, _project(X), _project(X @ R.T + t)


def test_decomposition_contains_the_true_pose_and_consensus_selects_it():
    rng = np.random.default_rng(0)
    R, t, n, d, pr, pc = _scene(rng)
    H = plane_homography(K, R, t, n, d)
    assert np.max(transfer_error_px(H, pr, pc)) < 1e-9
    hyps = decompose_homography(H, K, pr, pc)
    assert len(hyps) == 4 and sum(h.visible for h in hyps) == 2
    sel = select_hypothesis(hyps, consensus_R=R)
    assert sel.index is not None, sel.reason
    h = hyps[sel.index]
    assert rotation_error_deg(h.R_cur_ref, R) < 1e-6
    np.testing.assert_allclose(h.t_over_d, t / d, atol=1e-9)
    np.testing.assert_allclose(h.normal_ref, n, atol=1e-9)


def test_aux_normal_prior_selects_the_true_pose():
    rng = np.random.default_rng(1)
    R, t, n, d, pr, pc = _scene(rng)
    hyps = decompose_homography(plane_homography(K, R, t, n, d), K, pr, pc)
    noisy_normal = n + np.array([0.03, -0.02, 0.0])
    sel = select_hypothesis(hyps, prior_normal_ref=noisy_normal)
    assert sel.index is not None and "aux-pair normal" in sel.reason
    assert rotation_error_deg(hyps[sel.index].R_cur_ref, R) < 1e-6


def test_selection_refuses_two_equal_decompositions_without_evidence():
    rng = np.random.default_rng(2)
    R, t, n, d, pr, pc = _scene(rng)
    hyps = decompose_homography(plane_homography(K, R, t, n, d), K, pr, pc)
    sel = select_hypothesis(hyps)
    assert sel.index is None and sel.ambiguous
    assert "equally" in sel.reason


def test_pure_rotation_gives_zero_translation():
    rng = np.random.default_rng(3)
    R = rotvec_to_R(np.radians([0.02, -0.03, 0.01]))
    X = _plane_points(np.array([0, 0, 1.0]), 3.0, rng)
    pr, pc = _project(X), _project(X @ R.T)
    H = K @ R @ np.linalg.inv(K)
    hyps = decompose_homography(H, K, pr, pc)
    assert len(hyps) == 1 and hyps[0].pure_rotation
    assert np.all(hyps[0].t_over_d == 0)
    assert rotation_error_deg(hyps[0].R_cur_ref, R) < 1e-7
    sel = select_hypothesis(hyps)
    assert sel.index == 0


def test_robust_fit_ignores_outliers_and_recovers_the_plane_pose():
    rng = np.random.default_rng(4)
    R, t, n, d, pr, pc = _scene(rng)
    pc_noisy = pc + rng.normal(0, 0.2, pc.shape)
    pc_noisy[:20] += rng.uniform(-80, 80, (20, 2))       # 25% gross outliers
    fit = fit_homography(pr, pc_noisy, 2.0)
    assert not fit.inliers[:20].any() and fit.inliers[20:].mean() > 0.95
    hyps = decompose_homography(fit.H_cur_ref, K, pr[fit.inliers], pc_noisy[fit.inliers])
    best = min((h for h in hyps if h.visible), key=lambda h: rotation_error_deg(h.R_cur_ref, R))
    assert rotation_error_deg(best.R_cur_ref, R) < 0.3
    assert direction_error_deg(best.t_over_d, t) < 15.0


def test_too_few_matches_is_a_typed_error():
    with pytest.raises(TooFewFeaturesError, match="need >= 8"):
        fit_homography(np.zeros((5, 2)), np.zeros((5, 2)), 2.0)


def test_rotation_ransac_finds_a_pure_rotation_among_95_percent_outliers():
    from acr.estimation.homography_pose import rotation_ransac

    rng = np.random.default_rng(5)
    R = rotvec_to_R(np.radians([0.5, -1.0, 0.3]))
    x = np.c_[rng.uniform(-0.3, 0.3, (600, 2)), np.ones(600)]
    y = x @ R.T
    xc = y[:, :2] / y[:, 2:3] + rng.normal(0, 0.2 / 900, (600, 2))
    xc[30:] = rng.uniform(-0.3, 0.3, (570, 2))                  # 95% outliers
    fit = rotation_ransac(x[:, :2], xc, 2.0 / 900)
    assert fit.inliers[:30].all() and fit.inliers[30:].sum() <= 3
    assert rotation_error_deg(fit.R_cur_ref, R) < 0.02


def test_aux_pair_homography_gives_the_plane_normal():
    from acr.estimation.homography_pose import normal_from_aux

    n = np.array([0.3, -0.1, 1.0])
    n /= np.linalg.norm(n)
    b = np.array([0.05, 0.0, 0.0])                   # aux camera 50 mm to the right
    H = plane_homography(K, np.eye(3), -b, n, 2.5)   # X_aux = X_ref - b
    est = normal_from_aux(3.7 * H, K, b)             # any scale of H
    np.testing.assert_allclose(est, n, atol=1e-9)
    assert normal_from_aux(H, K, np.zeros(3)) is None
