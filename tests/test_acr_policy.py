"""ACR policies (estimation/acr_policy.py) on a geometric point rig: no images, exact projections
with pixel noise, an unknown hand-eye X = T_ee_cam. Pins the frame convention (a sign error never
converges), i2ACR's iteration count, 5pt-ACR's bisection and the stop/divergence rules."""
from __future__ import annotations

import math

import numpy as np
import pytest

from acr.daemon.config_schema import validated
from acr.daemon.errors import ConfigError
from acr.estimation.acr_policy import (
    FivePointACRPolicy, I2ACRConfig, I2ACRPolicy, Observation, Verdict, pure_translation_depth,
)
from acr.estimation.policies import make_policy
from acr.estimation.errors import InputError
from acr.estimation.geometry import Pose, rotvec_to_R

K = np.array([[1600.0, 0, 960], [0, 1600.0, 640], [0, 0, 1]])


class PointRig:
    """World points on a wall 3-5 m away; the camera rides on the ee through X = T_ee_cam."""

    def __init__(self, rng, X: Pose, noise_px=0.3):
        self.rng = rng
        self.noise = noise_px
        n = 1500
        self.P_w = np.column_stack([rng.uniform(-2.5, 2.5, n), rng.uniform(-1.7, 1.7, n), rng.uniform(3.5, 4.5, n)])
        self.X = X
        self.T_w_ee = X.inverse()                  # camera at the world origin = reference
        self.T_w_camref = self.T_w_ee @ X

    @property
    def T_w_cam(self) -> Pose:
        return self.T_w_ee @ self.X

    def project(self, T_w_cam: Pose):
        P_c = T_w_cam.inverse().apply(self.P_w)
        q = (P_c @ K.T)[:, :2] / (P_c @ K.T)[:, 2:]
        return q + self.rng.normal(0, self.noise, q.shape)

    def move(self, T_ee_new: Pose):
        self.T_w_ee = self.T_w_ee @ T_ee_new

    def true_T_cur_ref(self) -> Pose:
        return self.T_w_cam.inverse() @ self.T_w_camref

    def observation(self, index, rot_noise_rad=0.0, dir_noise_rad=0.0) -> Observation:
        T = self.true_T_cur_ref()
        R = rotvec_to_R(self.rng.normal(0, rot_noise_rad, 3)) @ T.R
        t = T.t / max(np.linalg.norm(T.t), 1e-15)
        t = rotvec_to_R(self.rng.normal(0, dir_noise_rad, 3)) @ t
        idx = np.arange(len(self.P_w))
        return Observation(index, R, t, self.project(self.T_w_camref), self.project(self.T_w_cam), idx, K)

    def errors(self):
        T = self.true_T_cur_ref()
        return np.linalg.norm(T.t), math.degrees(T.rotation_angle())


def ref_depth(rig: PointRig, aux_t_ee=(0.0, 0.04, 0.0)):
    """The reference's own aux pair: a known 40 mm stage translation."""
    T_w_aux = rig.T_w_camref.inverse().inverse()  # copy
    T_w_aux = (rig.T_w_ee @ Pose(np.eye(3), np.asarray(aux_t_ee))) @ rig.X
    depth, t_dir = pure_translation_depth(rig.project(rig.T_w_camref), rig.project(T_w_aux),
                                          np.arange(len(rig.P_w)), K, float(np.linalg.norm(aux_t_ee)), "ref-aux")
    return depth, t_dir, T_w_aux


def hand_eye(rng, deg=3.0, mm=80.0):
    axis = rng.normal(size=3)
    t = rng.normal(size=3)
    return Pose(rotvec_to_R(axis / np.linalg.norm(axis) * math.radians(deg)), t / np.linalg.norm(t) * mm * 1e-3)


def run(policy, rig, disturbance: Pose, max_steps=40, **noise):
    rig.move(disturbance)
    for i in range(max_steps):
        d = policy.decide(rig.observation(i, **noise))
        if d.stop:
            return i, d
        rig.move(d.T_ee_new)
    raise AssertionError("policy never stopped")


def test_reference_depth_from_aux_pair_is_metric():
    rng = np.random.default_rng(1)
    rig = PointRig(rng, hand_eye(rng))
    depth, t_dir, T_w_aux = ref_depth(rig)
    true_t = (T_w_aux.inverse() @ rig.T_w_camref).t           # X_aux = X_ref + t
    assert np.degrees(np.arccos(np.clip(t_dir @ true_t / np.linalg.norm(true_t), -1, 1))) < 1.0
    P_c = rig.T_w_camref.inverse().apply(rig.P_w)
    rel = depth.depth / P_c[depth.idx, 2] - 1
    assert np.median(np.abs(rel)) < 0.03
    assert len(depth.idx) > 1000


def test_i2acr_converges_in_few_iterations_with_unknown_hand_eye():
    rng = np.random.default_rng(2)
    iters = []
    for k in range(5):
        rig = PointRig(rng, hand_eye(rng, deg=3.0, mm=80.0))
        # Disturbances of N(0, 50 mm) per axis reach 172 mm: above the default largest step.
        policy = I2ACRPolicy(I2ACRConfig(max_step_m=0.3))
        policy.set_depth(ref_depth(rig)[0])
        disturbance = Pose(rotvec_to_R(rng.normal(0, 0.04, 3)), rng.normal(0, 0.05, 3))
        n, d = run(policy, rig, disturbance, rot_noise_rad=math.radians(0.003), dir_noise_rad=math.radians(0.05))
        assert d.verdict == Verdict.CONVERGED, d.reason
        mm, deg = rig.errors()
        assert mm * 1e3 < 1.0 and deg < 0.03
        iters.append(n)
    assert np.mean(iters) <= 4.0       # motions; the stopping estimate is not a motion
    assert max(iters) <= 5


def test_sign_error_is_caught_one_step_moves_to_reference_without_hand_eye():
    """With X = I and exact estimates, one full i2ACR step lands on the reference."""
    rng = np.random.default_rng(3)
    rig = PointRig(rng, Pose.identity(), noise_px=0.0)
    policy = I2ACRPolicy()
    policy.set_depth(ref_depth(rig)[0])
    rig.move(Pose(rotvec_to_R([0.02, -0.03, 0.01]), [0.04, -0.02, 0.03]))
    before_mm, _ = rig.errors()
    d = policy.decide(rig.observation(0))
    assert d.camera_motion.t == pytest.approx(rig.true_T_cur_ref().t, abs=1e-6)
    rig.move(d.T_ee_new)
    mm, deg = rig.errors()
    assert before_mm > 0.04 and mm < 1e-5 and deg < 1e-6
    # The inverse motion (the paper's Eq. 3 applied to our T_cur_ref) moves away instead.
    rig2 = PointRig(np.random.default_rng(3), Pose.identity(), noise_px=0.0)
    rig2.move(Pose(rotvec_to_R([0.02, -0.03, 0.01]), [0.04, -0.02, 0.03]))
    rig2.move(d.camera_motion.inverse())
    assert rig2.errors()[0] > 1.9 * before_mm


def test_fivept_bisection_converges_slowly():
    rng = np.random.default_rng(4)
    rig = PointRig(rng, hand_eye(rng, deg=3.0, mm=80.0))
    policy = FivePointACRPolicy()
    n, d = run(policy, rig, Pose(rotvec_to_R([0.03, 0.02, -0.02]), [0.06, -0.03, 0.04]))
    assert d.verdict == Verdict.CONVERGED, d.reason
    assert 8 <= n <= 30                   # six halvings at least: 30 mm -> < 0.5 mm
    assert policy.S < 0.5e-3
    mm, deg = rig.errors()
    assert mm * 1e3 < 2.0 and deg < 0.1


def test_fivept_halves_on_flip_and_caps_rotation():
    p = FivePointACRPolicy()
    obs = lambda i, t, rv: Observation(i, rotvec_to_R(rv), np.asarray(t, float), np.zeros((0, 2)),
                                       np.zeros((0, 2)), np.zeros(0, np.int64), K)
    d0 = p.decide(obs(0, [1, 0, 0], [0, math.radians(8), 0]))
    assert d0.scale_m == pytest.approx(0.03)
    assert math.degrees(d0.T_ee_new.rotation_angle()) == pytest.approx(5.0)
    d1 = p.decide(obs(1, [-1, 0, 0], [0, -math.radians(8), 0]))
    assert d1.scale_m == pytest.approx(0.015)
    assert math.degrees(d1.T_ee_new.rotation_angle()) == pytest.approx(2.5)
    np.testing.assert_allclose(d1.T_ee_new.t, [-0.015, 0, 0])


def test_i2acr_iteration_cap_and_divergence():
    rng = np.random.default_rng(5)
    rig = PointRig(rng, Pose.identity(), noise_px=0.0)
    policy = I2ACRPolicy(I2ACRConfig(max_iterations=1))
    policy.set_depth(ref_depth(rig)[0])
    rig.move(Pose(np.eye(3), [0.05, 0.0, 0.0]))
    assert not policy.decide(rig.observation(0)).stop
    rig.move(Pose(np.eye(3), [0.05, 0.0, 0.0]))   # ignore the command: error persists
    d = policy.decide(rig.observation(1))
    assert d.stop and d.verdict == Verdict.NOT_CONVERGED
    # An ever-growing error trips the guard.
    rig = PointRig(rng, Pose.identity(), noise_px=0.0)
    policy = I2ACRPolicy()
    policy.set_depth(ref_depth(rig)[0])
    verdicts = []
    for i in range(4):
        rig.move(Pose(np.eye(3), [0.05 * 2 ** i, 0.0, 0.0]))
        verdicts.append(policy.decide(rig.observation(i)).verdict)
    assert Verdict.DIVERGED in verdicts


def test_bad_config_and_method_are_typed_errors():
    with pytest.raises(ConfigError, match=r"^\[policy\] option 'scale_route' = 'guess': not one of auto, eq15"):
        validated("policy", {"scale_route": "guess"})
    with pytest.raises(InputError, match="unknown ACR method"):
        make_policy("bisect")
    with pytest.raises(InputError, match="reference depth"):
        I2ACRPolicy().decide(Observation(0, np.eye(3), np.array([1.0, 0, 0]), np.zeros((3, 2)),
                                         np.zeros((3, 2)), np.arange(3), K))


def test_divergence_guard_ignores_growth_near_the_noise_floor():
    """Remaining errors of 0.6 -> 1.2 -> 2.4 mm (estimate noise near convergence) are not divergence."""
    rng = np.random.default_rng(6)
    rig = PointRig(rng, Pose.identity(), noise_px=0.0)
    policy = I2ACRPolicy(I2ACRConfig(stop_image_px=0.01))
    policy.set_depth(ref_depth(rig)[0])
    verdicts = []
    for i, mm in enumerate((0.6, 1.2, 2.4)):
        rig.T_w_ee = rig.T_w_camref @ Pose(np.eye(3), [mm * 1e-3, 0.0, 0.0])
        verdicts.append(policy.decide(rig.observation(i)).verdict)
    # (the rig ignores the commands, so the evidence floor may end it as not converged)
    assert Verdict.DIVERGED not in verdicts and Verdict.CONVERGED not in verdicts, verdicts


def test_pnp_cross_check_corrects_a_wrong_translation_direction_on_a_large_step():
    """Regression (twin, varied light): the decomposition's translation direction came out wrong on
    the first, large step and the depths gave a negative S; the PnP cross-check on the reference
    depth must still command the true camera motion."""
    rng = np.random.default_rng(13)
    rig = PointRig(rng, Pose.identity(), noise_px=0.2)
    depth = ref_depth(rig)[0]
    rig.move(Pose(rotvec_to_R([0.02, -0.03, 0.01]), [0.03, -0.02, 0.02]))
    obs = rig.observation(0)
    wrong = Observation(obs.index, obs.R_cur_ref, rotvec_to_R([0.0, 0.9, 0.0]) @ -obs.t_dir_cur_ref,
                        obs.pts_ref, obs.pts_cur, obs.ref_idx, obs.K)
    for pnp, ok in ((False, False), (True, True)):
        policy = I2ACRPolicy(I2ACRConfig(pnp_large_steps=pnp))
        policy.set_depth(depth)
        d = policy.decide(wrong)
        err_m = np.linalg.norm(d.camera_motion.t - rig.true_T_cur_ref().t)
        assert bool(err_m < 2e-3) is ok, (pnp, err_m, d.reason)
    assert "PnP on reference depth" in d.reason


def true_px(rig: PointRig) -> float:
    """Oracle: the true image displacement of the wall's points between the reference and now."""
    P_r, P_c = rig.T_w_camref.inverse().apply(rig.P_w), rig.T_w_cam.inverse().apply(rig.P_w)
    q_r, q_c = (P_r @ K.T)[:, :2] / (P_r @ K.T)[:, 2:], (P_c @ K.T)[:, :2] / (P_c @ K.T)[:, 2:]
    return float(np.mean(np.linalg.norm(q_c - q_r, axis=1)))


def biased_observation(rig: PointRig, index: int, shift_px: np.ndarray) -> Observation:
    """Every current keypoint shifted by the same ``shift_px`` (a light change moving the SIFT
    positions alike), with the homography rotation that sees the same shift: one image's bias,
    invisible to the covariance and to the cross-check."""
    o = rig.observation(index)
    bias = rotvec_to_R([-shift_px[1] / K[1, 1], shift_px[0] / K[0, 0], 0.0])
    return Observation(index, bias @ o.R_cur_ref, o.t_dir_cur_ref, o.pts_ref, o.pts_cur + shift_px, o.ref_idx, K)


def test_convergence_needs_the_homography_pose_and_pnp_to_agree():
    """The keypoints say "at the reference" (all shifted onto it), the plane homographies see the
    true 0.05 deg left: the fit alone is below the stop (bound of the covariance 0.0x px), the
    true displacement is 1.4 px (oracle). The two estimates disagree by that much, so no
    "converged"; with a consistent homography the same fit does converge."""
    rng = np.random.default_rng(21)
    rig = PointRig(rng, Pose.identity(), noise_px=0.1)
    depth = ref_depth(rig)[0]
    rig.move(Pose(rotvec_to_R([0.0, math.radians(0.05), 0.0]), [0.0, 0.0, 0.0]))
    assert true_px(rig) > 1.0
    o = rig.observation(0)
    fooled = Observation(0, rig.true_T_cur_ref().R, np.zeros(3), o.pts_ref, rig.project(rig.T_w_camref), o.ref_idx,
                         K, pure_rotation=True)
    policy = I2ACRPolicy()
    policy.set_depth(depth)
    d = policy.decide(fooled)
    u = d.uncertainty
    assert u.displacement_px + 2.0 * u.displacement_sigma_px < 0.35    # the covariance alone would say converged
    assert d.verdict != Verdict.CONVERGED, d.reason
    assert d.uncertainty.cross_check_px > 1.0
    assert d.T_ee_new is None and not d.stop        # a step below the evidence floor is not commanded
    consistent = Observation(0, np.eye(3), np.zeros(3), o.pts_ref, fooled.pts_cur, o.ref_idx, K, pure_rotation=True)
    policy = I2ACRPolicy()
    policy.set_depth(depth)
    d = policy.decide(consistent)
    assert d.verdict == Verdict.CONVERGED, d.reason
    assert d.uncertainty.displacement_bound_px < 0.35


def test_no_converged_verdict_while_each_image_carries_its_own_bias():
    """Each image's keypoints carry a fresh 0.5 px global bias (consistent with its homography, so
    no single image shows it): the loop follows a random walk of ~0.5-1 px true displacement.
    A stop rule on the fit alone says "converged" here with 0.76 px left (oracle; seed 30); the
    step-effect check must withhold it, and the evidence floor must stop the walk before the cap."""
    rng = np.random.default_rng(30)
    rig = PointRig(rng, hand_eye(rng, deg=3.0, mm=80.0), noise_px=0.1)
    policy = I2ACRPolicy()
    policy.set_depth(ref_depth(rig)[0])
    rig.move(Pose(rotvec_to_R([0.0, 0.003, 0.001]), [0.004, -0.002, 0.001]))
    for i in range(I2ACRConfig().max_iterations + 1):
        shift = rng.normal(0.0, 0.5, 2)
        d = policy.decide(biased_observation(rig, i, shift))
        if d.stop:
            break
        if d.T_ee_new is not None:
            rig.move(d.T_ee_new)
    assert d.stop
    assert d.verdict != Verdict.CONVERGED or true_px(rig) < 0.35, (true_px(rig), d.reason)
    assert i < I2ACRConfig().max_iterations, d.reason
    assert "floor of the evidence" in d.reason


# -- the final stage's decisions (issue 17): a FinalStageResult handed to decide_final --------------
def _final_result(rig: PointRig, T_cur_ref: Pose, sigma_px: float, floor_px: float):
    """A MEASURED final-stage result whose pose is T_cur_ref, with the given displacement sigma
    and light floor (the field as the rig would measure it)."""
    from acr.estimation.final_stage import FinalStageResult, FinalVerdict, predicted_displacement_px

    P_c = rig.T_w_camref.inverse().apply(rig.P_w)
    q = (P_c @ K.T)[:, :2] / (P_c @ K.T)[:, 2:]
    Q = (P_c @ T_cur_ref.R.T + T_cur_ref.t) @ K.T
    d = Q[:, :2] / Q[:, 2:] - q
    return FinalStageResult(FinalVerdict.MEASURED, "test", T_cur_ref, np.eye(6) * 1e-12, q, d, np.zeros(len(q)),
                            np.ones(len(q), bool), predicted_displacement_px(P_c, T_cur_ref.R, T_cur_ref.t, K),
                            sigma_px, float(np.median(np.linalg.norm(d, axis=1))), 0.05, floor_px)


def _attached(rig: PointRig, **kw) -> I2ACRPolicy:
    policy = I2ACRPolicy(I2ACRConfig(**kw))
    policy.set_depth(ref_depth(rig)[0])
    policy.attach_final_stage()
    return policy


def test_coarse_estimate_never_says_converged_once_the_final_stage_is_attached():
    rng = np.random.default_rng(21)
    rig = PointRig(rng, Pose.identity(), noise_px=0.0)
    rig.move(Pose(np.eye(3), [2e-5, 0.0, 0.0]))          # ~0.01 px: the coarse bound is below the stop
    policy = _attached(rig)
    d = policy.decide(rig.observation(0))
    assert not d.stop and d.measure_final and d.T_ee_new is None
    plain = I2ACRPolicy()                                # the mechanism off: the coarse loop of issue 9
    plain.set_depth(ref_depth(rig)[0])
    assert plain.decide(rig.observation(0)).verdict == Verdict.CONVERGED


def test_final_stage_bound_includes_the_light_floor():
    """0.10 px estimated, sigma 0.01: converged over a 0.1 px light floor, not over a 0.3 px one
    (bound 0.42 > 0.35), and with the floor left out (nan) it would have said converged."""
    rng = np.random.default_rng(22)
    rig = PointRig(rng, Pose.identity(), noise_px=0.0)
    T = Pose(rotvec_to_R([0.0, 1.0e-4 * 0.5, 0.0]), np.zeros(3))
    fs = _final_result(rig, T, 0.01, 0.1)
    assert 0.05 < fs.displacement_px < 0.15
    assert _attached(rig).decide_final(0, fs, K).verdict == Verdict.CONVERGED
    high = _attached(rig).decide_final(0, _final_result(rig, T, 0.01, 0.3), K)
    assert high.verdict != Verdict.CONVERGED and high.uncertainty.displacement_bound_px > 0.35
    none = _attached(rig).decide_final(0, _final_result(rig, T, 0.01, math.nan), K)
    assert none.verdict == Verdict.CONVERGED           # what the floor prevents above


def test_final_stage_acts_on_a_significant_estimate_above_the_floor():
    """2.65 +- 0.2 px over a 0.3 px floor (issue 17: refused as 'at the floor of the evidence' by
    the old rule): significant against its own uncertainty, so a step is commanded; a 0.2 px
    estimate under 2 x 0.15 + 0.3 px of uncertainty is measured again, then ends not converged."""
    rng = np.random.default_rng(23)
    rig = PointRig(rng, Pose.identity(), noise_px=0.0)
    T = Pose(rotvec_to_R([0.0, 2.65 / 1600.0, 0.0]), np.zeros(3))
    d = _attached(rig).decide_final(0, _final_result(rig, T, 0.2, 0.3), K)
    assert d.T_ee_new is not None and not d.stop
    assert d.camera_motion.rotation_angle() == pytest.approx(T.rotation_angle(), rel=1e-6)
    policy = _attached(rig)
    small = _final_result(rig, Pose(rotvec_to_R([0.0, 0.2 / 1600.0, 0.0]), np.zeros(3)), 0.15, 0.3)
    first, second = policy.decide_final(0, small, K), policy.decide_final(1, small, K)
    assert first.reestimate and not first.stop
    assert second.stop and second.verdict == Verdict.NOT_CONVERGED and "floor" in second.reason


def test_significant_estimate_is_acted_on_not_refused(monkeypatch):
    """Issue 17's site: 2.65 +- 1.09 px (41 mm left) was refused and the loop ended; it is
    significant at 2 sigma, so a step is commanded. With the old support rule (2 sigma below
    half the displacement) it is refused."""
    import acr.estimation.acr_policy as ap

    rng = np.random.default_rng(24)
    rig = PointRig(rng, Pose.identity(), noise_px=0.0)
    fs = _final_result(rig, Pose(rotvec_to_R([0.0, 2.65 / 1600.0, 0.0]), np.zeros(3)), 1.09, 0.3)
    assert _attached(rig).decide_final(0, fs, K).T_ee_new is not None
    monkeypatch.setattr(ap, "STEP_SUPPORT_FRACTION", 0.5)
    d = _attached(rig).decide_final(0, fs, K)
    assert d.T_ee_new is None and "not supported" in d.reason


def test_final_stage_divergence_is_judged_in_the_image():
    """Far site, near the goal: the final stage's metric translation wanders (1.5 -> 6.4 -> 8.6 mm
    at 11 m) while the image displacement stays ~0.3 px: not divergence. Judged in metres (the
    coarse rule) it would be."""
    rng = np.random.default_rng(25)
    rig = PointRig(rng, Pose.identity(), noise_px=0.0)
    policy = _attached(rig)
    verdicts = []
    for i, mm in enumerate((1.5, 6.4, 8.6)):
        # a translation along the optical axis: millimetres that barely move the image
        T = Pose(np.eye(3), np.array([0.0, 0.0, mm * 1e-3]))
        fs = _final_result(rig, T, 0.05, 0.1)
        assert fs.displacement_px < 2.0
        verdicts.append(policy.decide_final(i, fs, K).verdict)
    assert Verdict.DIVERGED not in verdicts, verdicts
