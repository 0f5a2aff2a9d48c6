"""Fusion of plane poses and the joint refinement, on exact multi-plane geometry."""
import numpy as np
import pytest

from acr.estimation.errors import DegenerateGeometryError
from acr.estimation.fusion import (PlaneCorrespondences, Seed, assign_to_planes, find_plane, fuse_plane_poses,
                              plane_transfer_errors, rank_seeds, refine_joint, spread)
from acr.estimation.geometry import direction_error_deg, rotation_error_deg, rotvec_to_R
from acr.estimation.homography_pose import decompose_homography, plane_homography
from acr.estimation.types import PlanePose

F = 1000.0
K = np.array([[F, 0, 400], [0, F, 300], [0, 0, 1]])
PLANES = [(np.array([0, 0, 1.0]), 3.0), (np.array([0.64, 0, 0.77]), 3.1), (np.array([0, 1.0, -0.05]), 0.6)]


def _corr(R, t, rng, noise_px=0.0, count=150):
    out, truth = [], []
    for n, d in PLANES:
        n = n / np.linalg.norm(n)
        x = np.c_[rng.uniform(-0.35, 0.35, (count, 2)), np.ones(count)]
        x = x[(x @ n) > 0.1]
        X = x * (d / (x @ n))[:, None]
        Xc = X @ R.T + t
        xc = Xc[:, :2] / Xc[:, 2:3] + rng.normal(0, noise_px / F, (X.shape[0], 2))
        out.append(PlaneCorrespondences(x[:, :2], xc, np.zeros(3)))
        truth.append((n, d))
    return out, truth


def _pose(R, t=np.zeros(3), n_inliers=100, sp=0.5):
    return PlanePose(1, 1, R, t, t, np.array([0, 0, 1.0]), n_inliers, sp, 0.0)


def test_fusion_rejects_the_plane_whose_rotation_disagrees():
    R = rotvec_to_R(np.radians([0.5, 1.0, -0.2]))
    jitter = [rotvec_to_R(np.radians(v)) for v in ([0.02, 0, 0], [0, -0.03, 0], [0, 0, 0.01])]
    planes = [_pose(J @ R) for J in jitter] + [_pose(rotvec_to_R(np.radians([3.0, 0, 0])) @ R, n_inliers=250)]
    fused = fuse_plane_poses(planes)
    assert [p.weight > 0 for p in fused.planes] == [True, True, True, False]
    assert "from the consensus" in fused.planes[3].rejected_reason
    assert rotation_error_deg(fused.R_cur_ref, R) < 0.03


def test_fusion_weights_are_inliers_times_spread():
    R = np.eye(3)
    fused = fuse_plane_poses([_pose(R, n_inliers=100, sp=0.5), _pose(R, n_inliers=40, sp=0.25)])
    assert [p.weight for p in fused.planes] == [50.0, 10.0]


def test_spread_counts_the_grid_cells_covered():
    pts = np.array([[10.0, 10.0], [790.0, 590.0]])
    assert spread(pts, None, 800, 600) == pytest.approx(2 / 64)
    cells = np.zeros((8, 8), bool)
    cells[0, 0] = cells[7, 7] = True
    assert spread(pts, cells, 800, 600) == 1.0


def test_joint_refinement_recovers_rotation_and_translation_direction():
    rng = np.random.default_rng(0)
    R = rotvec_to_R(np.radians([0.7, -1.2, 0.3]))
    t = np.array([0.08, 0.01, 0.03])
    corr, _ = _corr(R, t, rng, noise_px=0.3)
    R0 = rotvec_to_R(np.radians([0.3, 0.2, -0.2])) @ R            # 0.4 deg off
    t0 = t / np.linalg.norm(t) + np.array([0.1, -0.1, 0.05])
    res = refine_joint(R0, t0 / np.linalg.norm(t0), corr, F, 1.0)
    assert not res.pure_rotation
    assert rotation_error_deg(res.R_cur_ref, R) < 0.03
    assert direction_error_deg(res.t_cur_ref, t) < 1.0
    assert np.linalg.norm(res.t_cur_ref) == pytest.approx(1.0, abs=1e-6)


def test_joint_refinement_keeps_a_pure_rotation_at_zero_translation():
    rng = np.random.default_rng(1)
    R = rotvec_to_R(np.radians([0.01, -0.02, 0.005]))
    corr, _ = _corr(R, np.zeros(3), rng, noise_px=0.3)
    res = refine_joint(np.eye(3), np.array([1.0, 0, 0]), corr, F, 1.0)
    assert res.pure_rotation and np.all(res.t_cur_ref == 0)
    assert rotation_error_deg(res.R_cur_ref, R) < 0.003
    assert res.delta_chi2 < res.threshold_chi2


def _decomposition_seeds(seed: int = 2):
    rng = np.random.default_rng(seed)
    R = rotvec_to_R(np.radians([0.5, 1.5, 0.0]))
    t = np.array([0.1, 0.0, 0.02])
    corr, truth = _corr(R, t, rng, noise_px=0.5)
    n, d = truth[0]
    pr = corr[0].x_ref @ K[:2, :2].T + K[:2, 2]
    pc = corr[0].x_cur @ K[:2, :2].T + K[:2, 2]
    hyps = decompose_homography(plane_homography(K, R, t, n, d), K, pr, pc)
    assert len(hyps) == 4
    seeds = [Seed(h.R_cur_ref, h.t_over_d / np.linalg.norm(h.t_over_d), str(i)) for i, h in enumerate(hyps)]
    err = [rotation_error_deg(h.R_cur_ref, R) + direction_error_deg(h.t_over_d, t) for h in hyps]
    return R, t, corr, seeds, err


def test_every_decomposition_of_a_small_motion_refines_to_the_truth():
    """On three planes and a small motion the short refinement brings all four decompositions of
    plane 0 to the same minimum (their costs tie); whichever wins, the pose is the true one."""
    R, t, corr, seeds, err = _decomposition_seeds()
    assert sorted(err)[1] > 1.0                       # the other decompositions are far off
    ranking = rank_seeds(seeds, corr, F, 1.0)
    assert max(ranking.costs) - min(ranking.costs) < 1e-9 * min(ranking.costs)
    best = ranking.refined[ranking.best]
    assert rotation_error_deg(best.R_cur_ref, R) < 0.05
    assert direction_error_deg(best.t_cur_ref, t) < 1.0


@pytest.mark.parametrize("true_first", [True, False])
def test_seed_ranking_prefers_the_true_decomposition_over_seeds_it_cannot_rescue(true_first):
    """Seeds 90 and 120 deg off stay in their own basin (cost orders of magnitude above): the
    ranking must pick the true decomposition, wherever it sits in the list."""
    R, t, corr, seeds, err = _decomposition_seeds()
    true_seed = seeds[int(np.argmin(err))]
    wrong = [Seed(rotvec_to_R(np.radians(rv)) @ R, np.array([0.0, 1.0, 0.0]), f"wrong {rv}")
             for rv in ([0.0, 90.0, 0.0], [120.0, 30.0, 0.0])]
    order = [true_seed, *wrong] if true_first else [*wrong, true_seed]
    ti = 0 if true_first else len(wrong)
    ranking = rank_seeds(order, corr, F, 1.0)
    assert ranking.best == ti
    assert min(c for i, c in enumerate(ranking.costs) if i != ti) > 5.0 * ranking.costs[ti]
    best = ranking.refined[ranking.best]
    assert rotation_error_deg(best.R_cur_ref, R) < 0.05
    assert direction_error_deg(best.t_cur_ref, t) < 1.0


def test_fusion_of_nothing_is_a_typed_error():
    with pytest.raises(DegenerateGeometryError, match="no plane pose"):
        fuse_plane_poses([])


def test_a_consensus_no_plane_agrees_with_is_not_trusted():
    R = rotvec_to_R(np.radians([0.5, 1.0, -0.2]))
    planes = [_pose(R), _pose(rotvec_to_R(np.radians([0.02, 0, 0])) @ R)]
    fused = fuse_plane_poses(planes, consensus_R=rotvec_to_R(np.radians([5.0, 0, 0])) @ R)
    assert not fused.consensus_used
    assert rotation_error_deg(fused.R_cur_ref, R) < 0.03
    assert all(p.weight > 0 for p in fused.planes)


def _m_of(n, d, t):
    """m = n / d scaled for a unit t (G = R + t_unit m^T)."""
    return n / np.linalg.norm(n) / d * np.linalg.norm(t)


def test_reassignment_puts_each_point_on_its_own_plane_and_refuses_outliers():
    rng = np.random.default_rng(4)
    R = rotvec_to_R(np.radians([0.5, -1.0, 0.2]))
    t = np.array([0.06, 0.0, 0.02])
    corr, truth = _corr(R, t, rng, noise_px=0.2)
    tu = t / np.linalg.norm(t)
    ms = [_m_of(n, d, t) for n, d in truth]
    xr = np.concatenate([c.x_ref for c in corr])
    xc = np.concatenate([c.x_cur for c in corr])
    xc[:20] += rng.uniform(0.01, 0.03, (20, 2))                     # 10-30 px off: wrong matches
    lab = assign_to_planes(plane_transfer_errors(R, tu, ms, xr, xc, F), 1.5)
    truth_lab = np.repeat(np.arange(3), [c.x_ref.shape[0] for c in corr])
    assert np.all(lab[:20] == -1)
    assert np.mean(lab[20:] == truth_lab[20:]) > 0.97


def test_find_plane_recovers_a_plane_no_region_held():
    rng = np.random.default_rng(5)
    R = rotvec_to_R(np.radians([0.3, 0.8, -0.1]))
    t = np.array([-0.05, 0.02, 0.01])
    corr, truth = _corr(R, t, rng, noise_px=0.2)
    tu = t / np.linalg.norm(t)
    # Plane 1 mixed with random matches (40 %): the search must find it and refuse the rest.
    c = corr[1]
    junk = rng.uniform(-0.3, 0.3, (c.x_ref.shape[0] * 2 // 3, 2))
    xr = np.r_[c.x_ref, junk]
    xc = np.r_[c.x_cur, junk + rng.uniform(-0.02, 0.02, junk.shape)]
    m, inl = find_plane(R, tu, xr, xc, F, 1.0, 15)
    n_true = c.x_ref.shape[0]
    assert inl[:n_true].mean() > 0.95 and inl[n_true:].mean() < 0.05
    m_true = _m_of(*truth[1], t)
    assert np.linalg.norm(m - m_true) < 0.02 * np.linalg.norm(m_true)
    assert find_plane(R, tu, junk, junk + rng.uniform(-0.02, 0.02, junk.shape), F, 1.0, 15) is None


def test_seed_screening_keeps_the_true_seed_and_ranks_only_the_kept():
    """With keep = 1 of three seeds the short screening must already put the true decomposition
    first; the others are not refined in full and keep an infinite cost."""
    R, t, corr, seeds, err = _decomposition_seeds()
    true_seed = seeds[int(np.argmin(err))]
    wrong = [Seed(rotvec_to_R(np.radians(rv)) @ R, np.array([0.0, 1.0, 0.0]), f"wrong {rv}")
             for rv in ([0.0, 90.0, 0.0], [120.0, 30.0, 0.0])]
    full = rank_seeds([*wrong, true_seed], corr, F, 1.0)
    kept = rank_seeds([*wrong, true_seed], corr, F, 1.0, keep=1)
    assert kept.best == full.best == 2
    assert np.isinf(kept.costs[0]) and np.isinf(kept.costs[1]) and kept.costs[2] == full.costs[2]
    assert np.allclose(kept.refined[2].R_cur_ref, full.refined[2].R_cur_ref, atol=1e-12)
