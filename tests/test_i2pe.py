"""i2PE end to end on rendered planar scenes with exact ground truth (tests/planar_scene.py)."""
from dataclasses import replace

import numpy as np
import pytest

from acr.daemon.config_schema import validated
from acr.daemon.errors import ConfigError
from acr.estimation.errors import InputError
from acr.estimation.features import FeatureConfig, extract_features
from acr.estimation.geometry import direction_error_deg, rotation_error_deg, rotvec_to_R
from acr.estimation.i2pe import PoseConfig, PosePrior, estimate_pose
from acr.estimation.types import View
from planar_scene import building, default_intrinsics, light_from, render

INTR = default_intrinsics(640, 427)
SCENE = building(0)
LIGHT_REF = light_from(0, 60)
# Error bounds (the tests that cite them): 1.5 x the worst error over n = 8 render-noise seed pairs
# of the same pair (the test's own pair is one of them), rounded up; benchmarks/tolerances.py
# measures them. The method's scatter, not the test's one draw, sets them: a bound below it would
# fail on an innocent change of noise; one far above it would not see a regression.


def _pair(R, t, light=LIGHT_REF, gain=1.0, gamma=1.0, planes=True):
    a, la = render(SCENE, INTR, np.eye(3), np.zeros(3), LIGHT_REF, seed=1)
    b, lb = render(SCENE, INTR, R, t, light, gain=gain, gamma=gamma, seed=2)
    fa, fb = extract_features(a, INTR), extract_features(b, INTR)
    return View(a, fa, planes=la if planes else None), View(b, fb, planes=lb if planes else None)


@pytest.fixture(scope="module")
def moved():
    R = rotvec_to_R(np.radians([0.6, -1.2, 0.3]))
    t = np.array([0.08, 0.01, 0.03])
    return R, t, _pair(R, t)


def test_motion_under_the_same_light_is_recovered(moved):
    R, t, (ref, cur) = moved
    pose = estimate_pose(ref, cur, INTR)
    assert pose.planes >= 3
    assert not pose.pure_rotation
    assert rotation_error_deg(pose.R_cur_ref, R) < 0.015      # worst of 8 seeds 0.010 deg
    assert direction_error_deg(pose.t_cur_ref, t) < 0.4       # worst of 8 seeds 0.25 deg
    assert np.linalg.norm(pose.t_cur_ref) == pytest.approx(1.0)


def test_inliers_keep_keypoint_identities(moved):
    R, t, (ref, cur) = moved
    pose = estimate_pose(ref, cur, INTR)
    assert len(pose.inlier_ref_idx) == len(pose.inlier_cur_idx) > 100
    # identities: the same reference keypoint is never paired twice
    assert len(np.unique(pose.inlier_ref_idx)) == len(pose.inlier_ref_idx)
    assert pose.inlier_ref_idx.max() < len(ref.features) and pose.inlier_cur_idx.max() < len(cur.features)


def test_baselines_answer_on_the_same_pair(moved):
    R, t, (ref, cur) = moved
    for method, bound_deg in (("5pt", 0.8), ("deh", 0.55)):    # worst of 8 seeds 0.53, 0.36 deg
        pose = estimate_pose(ref, cur, INTR, method=method)
        assert pose.method == method and pose.planes == 0
        assert rotation_error_deg(pose.R_cur_ref, R) < bound_deg


def test_pure_rotation_reads_zero_translation():
    R = rotvec_to_R(np.radians([0.02, -0.03, 0.01]))
    ref, cur = _pair(R, np.zeros(3))
    pose = estimate_pose(ref, cur, INTR)
    assert pose.pure_rotation and np.all(pose.t_cur_ref == 0)
    assert rotation_error_deg(pose.R_cur_ref, R) < 0.007      # worst of 8 seeds 0.0045 deg


LIT_R = rotvec_to_R(np.radians([0.3, 0.8, 0.0]))
LIT_T = np.array([0.05, 0.0, 0.02])


def test_lighting_change_plane_restriction_beats_the_five_point_baseline():
    ref, cur = _pair(LIT_R, LIT_T, light=light_from(120, 40), gain=0.8, gamma=1.2)
    err = rotation_error_deg(estimate_pose(ref, cur, INTR).R_cur_ref, LIT_R)
    err_5pt = rotation_error_deg(estimate_pose(ref, cur, INTR, method="5pt").R_cur_ref, LIT_R)
    assert err < 0.2                    # this pair 0.074 deg; worst of 8 seeds 0.13 deg
    assert err < err_5pt / 5.0          # this pair: 0.074 vs 0.70 deg


def test_lighting_change_with_the_fallback_plane_source():
    ref, cur = _pair(LIT_R, LIT_T, light=light_from(120, 40), gain=0.8, gamma=1.2, planes=False)
    pose = estimate_pose(ref, cur, INTR)
    assert pose.diagnostics["plane_source"] == "fallback"
    err_5pt = rotation_error_deg(estimate_pose(ref, cur, INTR, method="5pt").R_cur_ref, LIT_R)
    # this pair 0.15 vs 0.70 deg; i2pe's worst of 8 seeds 0.26 deg
    assert rotation_error_deg(pose.R_cur_ref, LIT_R) < min(0.4, err_5pt / 2.0)


def test_bad_input_is_a_typed_error(moved):
    _, _, (ref, cur) = moved
    with pytest.raises(InputError, match="unknown method 'sift'"):
        estimate_pose(ref, cur, INTR, method="sift")
    with pytest.raises(InputError, match="does not match intrinsics"):
        estimate_pose(ref, cur, default_intrinsics(800, 600))
    with pytest.raises(ConfigError, match=r"^\[estimation.pose\] option 'plane_source' = 'magic': not one of auto"):
        validated("estimation.pose", {"plane_source": "magic"})


def test_aux_pair_gives_each_plane_its_normal(moved):
    R, t, (ref, cur) = moved
    b = np.array([0.05, 0.0, 0.0])
    aux_img, aux_lab = render(SCENE, INTR, np.eye(3), -b, LIGHT_REF, seed=3)     # X_aux = X_ref - b
    ref_aux = View(ref.image, ref.features, aux=View(aux_img, extract_features(aux_img, INTR)), aux_baseline=b,
                   planes=ref.planes)
    pose = estimate_pose(ref_aux, cur, INTR)
    assert pose.diagnostics["aux_normals"] >= 3
    assert rotation_error_deg(pose.R_cur_ref, R) < 0.015      # worst of 8 seeds 0.010 deg


def test_no_model_retries_with_normalised_features():
    from acr.estimation.errors import TooFewFeaturesError
    from acr.estimation.i2pe import _nearest_keypoint

    ref, cur = _pair(LIT_R, LIT_T, light=light_from(120, 40), gain=0.8, gamma=1.2)
    # The current image at 1/8 of its contrast: 40 keypoints, no homography, no rotation.
    dim = np.clip(30 + cur.image.astype(np.float32) / 8, 0, 255).astype(np.uint8)
    dim_view = View(dim, extract_features(dim, INTR, FeatureConfig(supply_per_cell=0)), planes=cur.planes)
    with pytest.raises(TooFewFeaturesError):
        estimate_pose(ref, dim_view, INTR, config=PoseConfig(retry_normalise="none"))
    pose = estimate_pose(ref, dim_view, INTR)
    assert "renormalised" in pose.diagnostics
    assert rotation_error_deg(pose.R_cur_ref, LIT_R) < 0.15          # measured 0.069
    # inliers index the caller's features (mapped back from the renormalised ones)
    assert len(pose.inlier_ref_idx) == len(pose.inlier_cur_idx) >= 4
    assert pose.inlier_cur_idx.max() < len(dim_view.features) and pose.inlier_ref_idx.max() < len(ref.features)
    kp = np.array([[10.0, 10.0], [50.0, 50.0]])
    assert list(_nearest_keypoint(kp, np.array([[10.5, 10.0], [30.0, 30.0]]))) == [0, -1]
    with pytest.raises(ConfigError, match=r"^\[estimation.pose\] option 'retry_normalise' = 'gamma': not one of"):
        validated("estimation.pose", {"retry_normalise": "gamma"})


def test_rotation_ransac_answers_when_no_sample_explains_itself():
    # Two matches whose angular separation differs (no rotation maps one pair onto the other):
    # every sample scores 0 inliers, which once divided by log(1) (OverflowError from i2pe's
    # coarse path on a rendered pair with 2 loose matches).
    from acr.estimation.homography_pose import rotation_ransac
    x_ref = np.array([[-0.2, 0.0], [0.2, 0.0]])
    x_cur = np.array([[-0.05, 0.0], [0.05, 0.0]])
    fit = rotation_ransac(x_ref, x_cur, 1e-3)
    assert fit.inliers.sum() == 0


def test_reassignment_regroups_the_matches_of_the_fallback_planes(moved):
    R, t, (ref, cur) = moved
    bare = (View(ref.image, ref.features), View(cur.image, cur.features))     # fallback planes
    pose = estimate_pose(*bare, INTR)
    off = estimate_pose(*bare, INTR, config=PoseConfig(reassign_rounds=0))
    assert "reassigned_planes" in pose.diagnostics and "reassigned_planes" not in off.diagnostics
    assert pose.diagnostics["reassigned_planes"] >= 3
    # Every correspondence of the matches is weighed: at least as many inliers as before.
    assert pose.inlier_ref_idx.size >= off.inlier_ref_idx.size
    assert rotation_error_deg(pose.R_cur_ref, R) < 0.05       # worst of 8 seeds 0.030 deg
    assert direction_error_deg(pose.t_cur_ref, t) < 0.6       # worst of 8 seeds 0.37 deg


def _repetitive(period: int = 12):
    """The building with every plane's albedo one tile of ``period`` texels repeated (brick,
    coffers): a plain ratio test rejects most matches, each keypoint has look-alikes nearby."""
    def tiled(p):
        tile = p.albedo[:period, :period]
        n = p.albedo.shape[0] // period + 1
        return replace(p, albedo=np.ascontiguousarray(np.tile(tile, (n, n))[:p.albedo.shape[0], :p.albedo.shape[1]]),
                       height=p.height * 0.2)
    return [tiled(p) for p in SCENE]


def test_a_prior_guides_matching_to_what_the_ratio_test_loses():
    scene = _repetitive()
    R, t = rotvec_to_R(np.radians([0.3, -0.6, 0.2])), np.array([0.04, 0.01, 0.02])
    a, la = render(scene, INTR, np.eye(3), np.zeros(3), LIGHT_REF, seed=1)
    b, lb = render(scene, INTR, R, t, LIGHT_REF, seed=2)
    ref, cur = View(a, extract_features(a, INTR), planes=la), View(b, extract_features(b, INTR), planes=lb)
    plain = estimate_pose(ref, cur, INTR)
    # A first estimate off by 0.1 deg and 5 mm, 6 px search radius (the scene is 3 m away).
    prior = PosePrior.from_pose(rotvec_to_R(np.radians([0.1, 0.0, 0.0])) @ R, t + [0.005, 0, 0], 3.0, INTR.K, 6.0)
    guided = estimate_pose(ref, cur, INTR, prior=prior)
    assert "plain_matches" not in guided.diagnostics           # enough guided: no exhaustive matching
    assert guided.n_matches > 2.5 * plain.n_matches, (plain.n_matches, guided.n_matches)   # measured 1091 -> 3683
    assert rotation_error_deg(guided.R_cur_ref, R) < 0.05 and direction_error_deg(guided.t_cur_ref, t) < 2.0
    # A wrong prior (40 px off) finds few: the plain matches are made and kept, the pose stands.
    shift = np.array([[1, 0, 40.0], [0, 1, 0], [0, 0, 1]])
    wrong = estimate_pose(ref, cur, INTR, prior=PosePrior(shift @ prior.H_cur_ref, 6.0))
    assert wrong.diagnostics["plain_matches"] == plain.n_matches
    assert wrong.n_matches < 1.2 * plain.n_matches
    assert rotation_error_deg(wrong.R_cur_ref, R) < 0.05
    with pytest.raises(InputError, match="radius_px"):
        PosePrior(np.eye(3), 0.0)
    with pytest.raises(InputError, match="H_cur_ref"):
        PosePrior(np.zeros((3, 3)), 5.0)
