"""Issue 9 items 5 and 6: OpenCV failures as typed errors, steps the rig must not take, and the
uncertainty of the remaining motion behind "converged" (estimation/errors.py,
estimation/pose_uncertainty.py, estimation/acr_policy.py). Oracles: the known true pose of a
synthetic point rig, and Monte-Carlo spreads of the fit under known noise."""
from __future__ import annotations

import math

import numpy as np
import pytest

from acr.estimation.acr_policy import MAX_REESTIMATES, I2ACRConfig, I2ACRPolicy, Verdict
from acr.estimation.baselines import five_point
from acr.estimation.camera_model import Intrinsics
from acr.estimation.errors import EstimationError, NumericalError
from acr.estimation.geometry import Pose, rotvec_to_R
from acr.estimation.pose_uncertainty import metric_pose_covariance
from acr.estimation.scale import metric_pose_from_reference_depth
from acr.estimation.types import Features
from test_acr_policy import K, PointRig, ref_depth


def _features(points: np.ndarray, desc: np.ndarray) -> Features:
    n = len(points)
    z = np.ones(n, np.float32)
    return Features(points, points, desc, z * 4, z * 0, z, 1920, 1280, "rootsift")


def test_five_point_on_identical_images_is_a_typed_numerical_error():
    """cv2.findEssentialMat's solvePoly assertion (5pt-ACR on a converged cave wall, issue 9)."""
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0], [1920, 1280], (60, 2))
    desc = rng.random((60, 128)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    f = _features(pts, desc)
    intr = Intrinsics(K, 1920, 1280)
    with pytest.raises(NumericalError, match=r"5pt: OpenCV failed on this data .*solvePoly") as info:
        five_point(f, f, intr)
    assert "\n" not in str(info.value) and isinstance(info.value, EstimationError)


def _observation(rig: PointRig, index: int = 0):
    return rig.observation(index)


def test_implausible_step_is_refused_then_the_policy_stops_safely():
    """A 400 mm camera error (issue 9's dim arcade: 407 mm commanded for 45 mm) is never
    commanded; after MAX_REESTIMATES fresh estimates the policy stops with FAILED and says why.
    The same policy commands a 100 mm step."""
    rng = np.random.default_rng(3)
    rig = PointRig(rng, Pose.identity(), noise_px=0.2)
    policy = I2ACRPolicy()
    policy.set_depth(ref_depth(rig)[0])
    rig.move(Pose(np.eye(3), [0.4, 0.0, 0.0]))
    decisions = [policy.decide(_observation(rig, i)) for i in range(MAX_REESTIMATES + 1)]
    assert all(d.T_ee_new is None for d in decisions)
    assert [d.stop for d in decisions] == [False] * MAX_REESTIMATES + [True]
    assert decisions[-1].verdict == Verdict.FAILED
    assert "beyond the largest plausible (max_step 150 mm" in decisions[-1].reason
    assert decisions[0].scale_m == pytest.approx(0.4, rel=0.02)
    rig = PointRig(rng, Pose.identity(), noise_px=0.2)
    policy = I2ACRPolicy(I2ACRConfig(max_step_m=0.5))
    policy.set_depth(ref_depth(rig)[0])
    rig.move(Pose(np.eye(3), [0.4, 0.0, 0.0]))
    d = policy.decide(_observation(rig))
    assert d.T_ee_new is not None and np.linalg.norm(d.T_ee_new.t) == pytest.approx(0.4, rel=0.02)


def test_failed_estimates_count_with_refusals_and_a_motion_resets_them():
    policy = I2ACRPolicy()
    d1 = policy.failed_estimate(0, "NumericalError: x")
    assert d1.reestimate and "fresh capture" in d1.reason
    d2 = policy.failed_estimate(1, "NumericalError: x")
    d3 = policy.failed_estimate(2, "NumericalError: x")
    assert not d2.stop and d3.stop and d3.verdict == Verdict.FAILED and "3 iterations in a row" in d3.reason
    rng = np.random.default_rng(4)
    rig = PointRig(rng, Pose.identity(), noise_px=0.2)
    policy = I2ACRPolicy()
    policy.set_depth(ref_depth(rig)[0])
    policy.failed_estimate(0, "x")
    policy.failed_estimate(1, "x")
    rig.move(Pose(rotvec_to_R([0, 0.02, 0]), [0.03, 0.0, 0.0]))
    assert policy.decide(_observation(rig, 2)).T_ee_new is not None
    assert not policy.failed_estimate(3, "x").stop      # the count starts again after a motion


def test_covariance_matches_the_monte_carlo_spread_of_the_metric_fit():
    """Random keypoint noise only (0.5 px): the fit's sigma equals the spread of the estimates
    over 40 noise draws within 35 % (the jackknife term adds little without a systematic error)."""
    rng = np.random.default_rng(7)
    rig = PointRig(rng, Pose.identity(), noise_px=0.5)
    rig.P_w = rig.P_w[:300]
    depth = ref_depth(rig)[0]
    rig.move(Pose(rotvec_to_R([0.0, 0.001, 0.0]), [0.002, 0.0, 0.0]))
    T = rig.true_T_cur_ref()
    ts, sig = [], []
    for i in range(40):
        o = _observation(rig, i)
        D = depth.lookup(o.ref_idx)
        R, t, _ = metric_pose_from_reference_depth(o.pts_ref, o.pts_cur, K, D, T.R, T.t)
        ts.append(t)
        sig.append(metric_pose_covariance(o.pts_ref, o.pts_cur, K, D, R, t).sigma_translation_m)
    spread = float(np.sqrt(np.trace(np.cov(np.array(ts).T))))
    assert np.median(sig) == pytest.approx(spread, rel=0.35)


def test_a_region_of_shifted_keypoints_withholds_convergence():
    """The estimate is below the stop threshold, but a third of the image (keypoints shifted
    2 px by a light change, say) disagrees with the rest: the jackknife over image blocks
    widens the displacement's sigma and the policy does not say "converged"; without the
    shift it does. Oracle: the true remaining motion (0.2 mm / 0.002 deg)."""
    rng = np.random.default_rng(8)
    rig = PointRig(rng, Pose.identity(), noise_px=0.1)
    depth = ref_depth(rig)[0]
    rig.move(Pose(rotvec_to_R([0.0, math.radians(0.002), 0.0]), [0.0002, 0.0, 0.0]))
    o = _observation(rig)
    policy = I2ACRPolicy()
    policy.set_depth(depth)
    clean = policy.decide(o)
    assert clean.verdict == Verdict.CONVERGED, clean.reason
    assert clean.uncertainty.displacement_sigma_px < 0.05
    left = o.pts_ref[:, 0] < np.quantile(o.pts_ref[:, 0], 1 / 3)
    shifted = o.pts_cur.copy()
    shifted[left] += [0.0, 1.5]     # within the fit's 2 px inlier gate
    from dataclasses import replace
    policy = I2ACRPolicy()
    policy.set_depth(depth)
    d = policy.decide(replace(o, pts_cur=shifted))
    assert d.verdict != Verdict.CONVERGED, d.reason
    assert d.uncertainty.displacement_sigma_px > 3 * clean.uncertainty.displacement_sigma_px
    assert d.uncertainty.displacement_px + 2.0 * d.uncertainty.displacement_sigma_px > 0.35


def test_step_support_rule_in_image_pixels():
    """Hand-computed: 2 sigma must stay below max(d, 2 px) of the predicted displacement d (a
    step significant against its own uncertainty; issue 17)."""
    from acr.estimation.acr_policy import MotionUncertainty

    policy = I2ACRPolicy()
    ok = MotionUncertainty(0.01, 0.001, 4.0, 1.99, 100)          # 2 sigma 3.98 < max(4, 2)
    assert policy.step_refused(0.02, 0.01, ok) == ""
    bad = MotionUncertainty(0.01, 0.001, 4.0, 2.01, 100)         # 4.02 > 4
    assert "not supported by its uncertainty" in policy.step_refused(0.02, 0.01, bad)
    big = MotionUncertainty(0.01, 0.001, 40.0, 19.9, 100)        # 39.8 < 40
    assert policy.step_refused(0.1, 0.05, big) == ""
    assert policy.step_refused(0.02, 0.01, None) == ""                  # the bound alone applies
    assert "beyond the largest plausible" in policy.step_refused(0.2, 0.01, None)
    assert "beyond the largest plausible" in policy.step_refused(0.02, math.radians(11.0), ok)
