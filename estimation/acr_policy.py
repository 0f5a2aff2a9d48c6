"""ACR policies: from one relative-pose estimate to the next end-effector motion (pure logic).

Frames: the estimate is T_cur_ref (X_cur = R X_ref + t_dir S). The camera must move so that its
new pose is the reference one: T_cur_new = [R | S t_dir] (docs/METHOD.md "Frames and the hand motion").
With the hand-eye X = T_ee_cam, the end-effector motion is T_ee_new = X T_cur_new X^-1; the
policies take X = I (the paper's X~ = I) and keep every commanded motion with its estimate in a
history, so an online hand-eye learner can replace ``hand_eye()`` later.
"""
from __future__ import annotations

import abc
import math
from dataclasses import dataclass, replace

import numpy as np

from .depth import ReferenceDepth
from .errors import DegenerateGeometryError, InputError, numerical_errors, TooFewFeaturesError
from .final_stage import FinalStageResult
from .geometry import Pose, R_to_rotvec, rotvec_to_R
from .pose_uncertainty import metric_pose_covariance
from .scale import (
    ScaleEstimate, iteration_scale, metric_pose_pnp, metric_pose_with_fallback, scale_from_reference_depth, solve_depth_scale, sparse_depth,
    translation_direction_pure,
)

# i2ACR stop rule on the *estimated* remaining motion (our defaults; the paper stops when S is
# "small enough"): 0.5 mm is ~0.2 px of parallax at 4 m and f = 1600 px, 0.02 deg ~ 0.5 px.
I2ACR_STOP_TRANSLATION_M = 0.5e-3
I2ACR_STOP_ROTATION_RAD = math.radians(0.02)
# ... unless ``stop_image_px`` is set (default): then the loop stops when the estimated motion
# moves the matched reference keypoints (at their metric depth) by less than this on average:
# the AFD this motion would leave, whatever the resolution. Measured on the twin at 1920x1280
# (benchmarks/table1.py, 3 scenes): 0.2 px took 3-4 motions for final AFD 0.13-0.36 px; 0.35 px
# took 2-3 motions for AFD 0.20-0.36 px (the residual is then set by the stage's backlash and
# repeatability, ~0.005 deg, and by the estimate under a changed light, not by the threshold).
I2ACR_STOP_IMAGE_PX = 0.35
I2ACR_MAX_ITERATIONS = 10
# Divergence guard: the remaining error (translation + rotation x scene depth) grew this much
# over the best seen, this many estimates in a row; or a step larger than the rig could need.
DIVERGENCE_GROWTH = 1.5
DIVERGENCE_PATIENCE = 2
# ... counted only above this remaining error (m, translation + rotation x scene depth): near the
# noise floor (~0.5 mm at 2.8 m on the twin, stage backlash) estimates fluctuate by 1.5x and the
# guard tripped on a converging run (table1 site2-varied).
DIVERGENCE_FLOOR_M = 5e-3
# ... and for the final stage's estimates, judged on their predicted image displacement: counted
# only above this (px at any width; the twin's final steps wander 0.1-0.5 px near the goal).
DIVERGENCE_FLOOR_PX = 2.0
# The largest camera step i2ACR commands (config [policy] max_step_mm / max_step_deg): 3x the
# largest disturbance the rig is expected to see (40-50 mm and 3 deg between inspections on the
# benchmark sites; hand-eye offsets up to 100 mm turn 3 deg into ~5 mm more). A larger step is
# an estimate gone wrong, not a disturbance: refused (docs/METHOD.md, "Step limits").
MAX_STEP_TRANSLATION_M = 0.15
MAX_STEP_ROTATION_RAD = math.radians(10.0)
# "converged" means: the evidence bounds the TRUE image displacement of the reference surface
# below stop_image_px (the change map's need, which is a bound on the true displacement).
# The bound (MotionUncertainty.bound_px) is the estimated displacement plus this many sigmas of
# the fit's covariance (estimation/pose_uncertainty.py; our choice: ~98 % one-sided for a
# Gaussian), plus two measured disagreements the covariance cannot see: homography pose vs PnP
# on the reference depth, and the part of the displacement the last step does not explain.
STOP_CONFIDENCE_SIGMAS = 2.0
# The loop stops as not converged ("at the floor of its evidence") once, this many estimates in
# a row, the part of the bound that a motion cannot remove (everything but the estimated
# displacement) is above stop_image_px and either at least the estimated displacement (a motion
# would move the camera by less than the estimates resolve) or a small last step left more than
# stop_image_px unexplained (the estimates err by more than the steps they command); no motion
# is commanded from such an estimate.
# On the tune half's cave wall (50 matches under a 3 m side light) the steps after the third
# were a random walk of 0.8-1.6 px true displacement up to the iteration cap
# (benchmarks/table1.py --split tune). Our choice.
FLOOR_PATIENCE = 2
# A step is commanded only if the 2-sigma uncertainty of the image displacement it predicts is
# below this fraction of that displacement, or below the floor (px): a step whose whole
# uncertainty moves the image by a pixel or two is harmless however relative, the next iteration
# measures it again. Judged in the image, not in metres: far from the wall a translation and a
# rotation that move the image alike are barely told apart (the synthetic rig near convergence:
# 2 sigma 8.5 mm for a 0.8 mm step, yet 0.4 px in the image). Any estimate significant against
# its own uncertainty (2 sigma below it) is acted on: a stricter fraction refuses real remaining
# motions and ends the loop short of the goal (docs/METHOD.md, "Step limits"); the inspection
# returns to its best pose if a step made things worse (daemon/inspection.py).
STEP_SUPPORT_FRACTION = 1.0
STEP_SIGMA_FLOOR_PX = 2.0
# The share of a commanded step's image displacement that the rig may leave undone with the
# hand-eye unknown (X = I for i2ACR; 2-10 deg / 50-150 mm on the benchmark): the first steps on the
# tune half left 0.04-0.52 of it (benchmarks/table1.py --split tune, 640x427). A displacement
# measured after a step beyond this share of the step's own is the estimates' error, not the rig's.
EXECUTION_FRACTION = 0.5
# ... judged for the evidence floor only after steps up to this displacement (px): a first step
# from a 40 mm / 3 deg start (8-15 px at 640x427 on the tune half) with a hand-eye of 10 deg can
# leave more than EXECUTION_FRACTION undone; the second steps there were 0.4-4.7 px. Our choice.
EFFECT_STEP_MAX_PX = 2.0
# The hand-over to the dense final stage (px at 1920 px width): a coarse estimate predicting at
# most this displacement has the final stage measure the same image, and after a coarse step
# whose remainder (EXECUTION_FRACTION of it) is within it the next image goes to the final
# stage first. Its range (final_stage.MAX_FIELD_PX, 24 px) leaves room for the hand-eye's share;
# tune/cloister_corner at 1920 (hand-eye drawn 2-10 deg) was left 13.7 px by its first step.
FINAL_HANDOVER_PX = 16.0
# After a step that left more image displacement than it set out to remove, the next step is
# shortened to this share (our choice: halving keeps the loop contracting while the next
# estimate shows whether the last one was wild).
WORSE_GAIN = 0.5
# Samples of the pose's covariance used to propagate it to the predicted image displacement.
UNCERTAINTY_SAMPLES = 64
# Iterations in a row without a motion (a failed estimate, or a step refused as implausible or
# unsupported, each followed by a fresh capture) before a policy stops safely. A fresh image
# changes only the sensor noise and small vibrations, so more retries rarely help (our choice).
MAX_REESTIMATES = 2
# Below this step the homogeneous system (Eq. 15) is biased upward: the parallax filter keeps
# points whose parallax is mostly noise (point-rig test: 1.4 mm estimated for 0.48 mm true, with
# 0.3 px noise at 4 m); the fixed-depth route stays unbiased there (our measurement).
AUTO_SWITCH_M = 5e-3
# A PnP pose for a large step is used only if this share of the pose's inliers reprojects within
# PNP_INLIER_PX (our choice: below it the reference depth or the matches are in doubt).
PNP_MIN_INLIER_FRACTION = 0.5
# 5pt-ACR, as flybirdtian/ACR_Python CameraRelocation/ACRBisection.py does it (docs/METHOD.md).
FIVEPT_INIT_S_M = 30e-3
FIVEPT_INIT_ANGLE_BOUND_RAD = math.radians(5.0)
FIVEPT_STOP_S_M = 0.5e-3
FIVEPT_STOP_ANGLE_RAD = math.radians(0.1)
FIVEPT_MAX_STEPS = 30
FIVEPT_FLIP_DOT = -1e-6            # their test: np.dot(t, lastT) < -1e-6


class Verdict:
    """Why a policy stopped (values of daemon.records.Outcome, kept here free of the daemon)."""

    CONVERGED = "converged"
    NOT_CONVERGED = "not_converged"
    DIVERGED = "diverged"
    FAILED = "failed"


@dataclass(frozen=True)
class Observation:
    """One estimate handed to a policy.

    ``R_cur_ref``/``t_dir_cur_ref``: T_cur_ref with a unit (or zero) translation direction;
    ``pts_ref``/``pts_cur``: (P,2) undistorted full-resolution pixels of the inlier
    correspondences; ``ref_idx``: their reference keypoint indices (identities kept across pairs).
    """

    index: int
    R_cur_ref: np.ndarray
    t_dir_cur_ref: np.ndarray
    pts_ref: np.ndarray
    pts_cur: np.ndarray
    ref_idx: np.ndarray
    K: np.ndarray
    pure_rotation: bool = False


@dataclass(frozen=True)
class MotionUncertainty:
    """Uncertainty of an estimated remaining motion T_cur_ref (metric): RMS lengths of its
    translation (m) and rotation (rad) errors, and the image displacement (px, full resolution)
    it predicts for the reference's keypoints with depth, with that displacement's sigma from
    the fit's covariance. Two checks the covariance cannot make (px; nan: not made):
    ``cross_check_px``, the image shift between two independent estimates of the same motion
    (inf: the second found none); ``effect_gap_px``, the part of this displacement that the last
    commanded step should have removed (0 when there was no step or it did);
    ``displacement_bound_px``: ``bound_px`` at the policy's confidence, as the stop rule judged it;
    ``light_floor_px``: the shift a new light shares over every measurement of the final stage
    (estimation/final_stage.py; nan for the coarse stage, whose floor the cross-check shows);
    ``stage``: "coarse" (i2PE keypoints) or "final" (the dense final stage)."""

    sigma_translation_m: float
    sigma_rotation_rad: float
    displacement_px: float
    displacement_sigma_px: float
    n_points: int
    cross_check_px: float = math.nan
    effect_gap_px: float = math.nan
    displacement_bound_px: float = math.nan
    light_floor_px: float = math.nan
    stage: str = "coarse"

    def floor_px(self, sigmas: float) -> float:
        """What a motion cannot remove from the bound: ``sigmas`` of the covariance plus the
        two measured disagreements (each counted when made)."""
        extra = sum(x for x in (self.cross_check_px, self.effect_gap_px, self.light_floor_px) if not math.isnan(x))
        return sigmas * self.displacement_sigma_px + extra

    def bound_px(self, sigmas: float) -> float:
        """Upper bound of the true image displacement the evidence supports (px)."""
        return self.displacement_px + self.floor_px(sigmas)


@dataclass(frozen=True)
class Decision:
    """A policy's answer: a motion T_ee_new (new ee pose in the current ee frame), a stop, or
    neither (T_ee_new None and stop False): no motion, estimate again from a fresh capture."""

    T_ee_new: Pose | None
    scale_m: float                      # S_i used (metres); the guess for 5pt-ACR
    stop: bool
    verdict: str = ""                   # a Verdict value when stop
    reason: str = ""
    camera_motion: Pose | None = None   # T_cur_new before the hand-eye mapping
    uncertainty: MotionUncertainty | None = None
    measure_final: bool = False         # no motion: the final stage is to measure this image
    fallback: "Decision | None" = None  # with measure_final: the decision if the final stage gives no pose

    @property
    def reestimate(self) -> bool:
        return self.T_ee_new is None and not self.stop


@dataclass(frozen=True)
class HistoryEntry:
    """A commanded motion with the estimate that produced it (for hand-eye learning)."""

    observation: Observation
    decision: Decision


@numerical_errors("depth")
def pure_translation_depth(pts_a: np.ndarray, pts_b: np.ndarray, idx_a: np.ndarray, K: np.ndarray,
                           translation_m: float, source: str) -> tuple[ReferenceDepth, np.ndarray]:
    """Depth of view a's keypoints from a pure stage translation a -> b of known length.

    R_b_a = I (a translation of the stage is a translation of the camera whatever the hand-eye,
    paper 3.3.4), t_dir estimated from the images, S = |t_B| (Eq. 13). Returns the depth map and
    t_dir_b_a in the camera frame.
    """
    t_dir, inl = translation_direction_pure(pts_a, pts_b, K)
    ratios = solve_depth_scale(np.asarray(pts_a)[inl], np.asarray(pts_b)[inl], K, np.eye(3), t_dir)
    D_a, _ = sparse_depth(ratios, translation_m)
    idx = np.asarray(idx_a, dtype=np.int64)[inl]
    ok = np.isfinite(D_a) & (D_a > 0)
    if int(ok.sum()) < 3:
        raise TooFewFeaturesError(f"i2acr: {int(ok.sum())} points with depth from the {source} pair")
    return ReferenceDepth(np.asarray(pts_a, dtype=np.float64)[inl][ok], D_a[ok], source=source, idx=idx[ok]), t_dir


class ACRPolicy(abc.ABC):
    """Decides the next motion from an estimate. One instance per inspection (keeps history)."""

    name: str = ""

    max_reestimates: int = MAX_REESTIMATES

    def __init__(self) -> None:
        self.history: list[HistoryEntry] = []
        self._no_motion = 0

    def hand_eye(self) -> Pose:
        """T_ee_cam used to map camera motions to hand motions; identity until learned."""
        return Pose.identity()

    def learn_hand_eye(self) -> None:
        """Hook for online hand-eye learning from ``self.history`` (not implemented: X = I)."""

    def add_translation_pair(self, t_ee_m: np.ndarray, t_cam_dir: np.ndarray) -> None:
        """Hook: a pure stage translation t_ee_m (ee frame, metres) and the direction of the
        camera translation it caused (old camera frame), for hand-eye learners; ignored here."""

    def seed_hand_eye(self, estimate) -> None:
        """Hook: a hand-eye estimate (estimation.hand_eye.HandEyeEstimate) kept from an earlier
        inspection or a calibration of this rig; ignored by policies that take X = I."""

    def hand_eye_state(self) -> dict | None:
        """The hand-eye behind the latest motion (JSON-ready), None for policies with X = I."""
        return None

    def hand_eye_report(self) -> dict | None:
        """For the result: which X the run used and what it learned; None when X = I throughout."""
        return None

    def observe_metric_pose(self, obs: Observation, T_cur_ref: Pose) -> None:
        """Hook: the metric T_cur_ref of ``obs`` before the stop rule (hand-eye learners pair it
        with the previous step, estimation/hand_eye_policy.py)."""

    def camera_to_hand(self, T_cur_new: Pose) -> Pose:
        """B = X A X^-1: camera motion T_cur_new to end-effector motion T_ee_new."""
        X = self.hand_eye()
        return X @ T_cur_new @ X.inverse()

    @property
    def needs_depth(self) -> bool:
        return False

    @numerical_errors("policy")
    def decide(self, obs: Observation) -> Decision:
        return self._account(obs, self._decide(obs))

    def _account(self, obs: Observation, decision: Decision) -> Decision:
        """The bookkeeping of every decision: history of motions, the count without one."""
        if decision.T_ee_new is not None:
            self._no_motion = 0
            self.history.append(HistoryEntry(obs, decision))
            self.learn_hand_eye()
        elif decision.reestimate and not decision.measure_final:
            decision = self._without_motion(decision)
        return decision

    def failed_estimate(self, index: int, reason: str) -> Decision:
        """Iteration ``index`` produced no estimate (a typed estimation error, ``reason``):
        estimate again from a fresh capture, or stop safely (Verdict.FAILED) after
        ``max_reestimates`` iterations in a row without a motion."""
        return self._without_motion(Decision(None, math.nan, False, "", f"estimate failed: {reason}"))

    def _without_motion(self, decision: Decision) -> Decision:
        self._no_motion += 1
        if self._no_motion > self.max_reestimates:
            return replace(decision, stop=True, verdict=Verdict.FAILED,
                           reason=f"stopped safely, {self._no_motion} iterations in a row without a safe motion; "
                                  + decision.reason)
        return replace(decision, reason=decision.reason + "; estimating again from a fresh capture")

    @abc.abstractmethod
    def _decide(self, obs: Observation) -> Decision: ...


@dataclass(frozen=True)
class I2ACRConfig:
    """``scale_route``: "eq15" (paper, robust median; "fixed-depth" only when the homogeneous
    system is degenerate), "fixed-depth" always, or "auto" (default: Eq. 15, switching to
    fixed-depth when Eq. 15 says the step is below AUTO_SWITCH_M). ``metric_refine``: below
    AUTO_SWITCH_M (or when the estimator reports a pure rotation) refine the whole metric pose
    by reprojecting the reference depth (scale.metric_pose_from_reference_depth).
    ``pnp_large_steps``: above AUTO_SWITCH_M the step comes from RANSAC PnP on the reference
    depth (scale.metric_pose_pnp) when it explains at least PNP_MIN_INLIER_FRACTION of the
    pose's inliers (our addition; A/B in the commit that added it, on the benchmarks/table1.py
    scenes at 640x427: first-step error after a 40 mm / 3 deg disturbance under a varied
    light 34.5 -> 3.2 mm on the worst site, mean final error 2.39 -> 2.00 mm; at 1920x1280 the
    same worst case 34.1 -> 3.9 mm and one motion fewer there, mean motions 2.25 either way, mean
    final error 0.69 -> 0.90 mm, within the spread of the stop rule's ~1 mm floor).
    ``max_step_m``/``max_step_rad``: a larger camera step is never commanded (re-estimated, then
    the policy stops safely). ``stop_confidence_sigmas``: "converged" needs the stop threshold
    to hold this many sigmas above the estimated remaining motion (0: the estimate alone).
    ``final_stage``: near the goal the dense final stage measures (``decide_final``) and only
    its bound, light floor included, may say "converged"; False: the coarse loop alone."""

    stop_translation_m: float = I2ACR_STOP_TRANSLATION_M
    stop_rotation_rad: float = I2ACR_STOP_ROTATION_RAD
    stop_image_px: float | None = I2ACR_STOP_IMAGE_PX
    max_iterations: int = I2ACR_MAX_ITERATIONS
    scale_route: str = "auto"
    init_translation_m: tuple[float, float, float] = (0.0, 0.04, 0.0)
    metric_refine: bool = True
    pnp_large_steps: bool = True
    max_step_m: float = MAX_STEP_TRANSLATION_M
    max_step_rad: float = MAX_STEP_ROTATION_RAD
    stop_confidence_sigmas: float = STOP_CONFIDENCE_SIGMAS
    final_stage: bool = True

    def __post_init__(self) -> None:
        # the config schema bounds what [policy] sets (daemon/config_schema.py); these are not in it
        assert self.stop_confidence_sigmas >= 0 and (self.stop_image_px is None or self.stop_image_px > 0), \
            "i2acr: stop_confidence_sigmas >= 0, stop_image_px > 0"


class I2ACRPolicy(ACRPolicy):
    """i2ACR (paper section 3.3): exact scale S_i from the reference depth, full step each time."""

    name = "i2acr"

    def __init__(self, config: I2ACRConfig = I2ACRConfig()) -> None:
        super().__init__()
        self.config = config
        self.depth: ReferenceDepth | None = None
        self._best_err = math.inf
        self._grew = 0
        self._last_step_px: float | None = None     # predicted displacement of the last commanded step
        self._at_floor = 0
        self._final_next = False                    # measure the next image by the final stage first
        self.final_stage_attached = False           # a caller runs the final stage (attach_final_stage)
        self.last_estimate: Pose | None = None      # the metric T_cur_ref behind the last step
        self._coarse_cache: tuple[Observation, tuple] | None = None

    @property
    def needs_depth(self) -> bool:
        return True

    def initialization_motion(self) -> Pose:
        """The known stage translation t_B_init (T_ee_new, pure translation)."""
        return Pose(np.eye(3), np.asarray(self.config.init_translation_m, dtype=np.float64))

    def set_depth(self, depth: ReferenceDepth) -> None:
        self.depth = depth

    def _surface(self, obs: Observation) -> tuple[np.ndarray, np.ndarray]:
        """(N,3) reference-frame points (metres) and their (N,2) reference pixels on which a
        remaining motion is judged: every reference point with depth (the whole reference image,
        not only this pair's inliers, as the true image displacement is measured)."""
        if self.depth is None:
            return np.zeros((0, 3)), np.zeros((0, 2))
        q, D = self.depth.pts, self.depth.depth
        ok = np.isfinite(D) & (D > 0)
        q = q[ok]
        X = np.column_stack([q, np.ones(len(q))]) @ np.linalg.inv(np.asarray(obs.K, dtype=np.float64)).T * D[ok][:, None]
        return X, q

    def displacement_between_px(self, obs: Observation, a: tuple[np.ndarray, np.ndarray],
                                b: tuple[np.ndarray, np.ndarray] | None = None,
                                surface: tuple[np.ndarray, np.ndarray] | None = None) -> float:
        """Mean image shift (px) of the reference surface (``_surface``, or ``surface`` when the
        caller already has it) between two poses T_cur_ref a = (R, t_m) and b (default: the
        identity, i.e. the reference itself): with b None, the AFD that the remaining motion a
        amounts to; inf without depth."""
        X, q = self._surface(obs) if surface is None else surface
        if not len(X):
            return math.inf
        K = np.asarray(obs.K, dtype=np.float64)

        def project(R, t):
            x = (X @ np.asarray(R, dtype=np.float64).T + np.asarray(t, dtype=np.float64).reshape(3)) @ K.T
            return x[:, :2] / x[:, 2:]

        qa = project(*a)
        qb = q if b is None else project(*b)
        return float(np.mean(np.linalg.norm(qa - qb, axis=1)))

    def predicted_displacement_px(self, obs: Observation, R: np.ndarray, t_m: np.ndarray) -> float:
        """Mean image motion (px) of the reference surface under T_cur_ref = [R | t_m]: the
        AFD that this remaining motion amounts to."""
        return self.displacement_between_px(obs, (R, t_m))

    def uncertainty(self, obs: Observation, R: np.ndarray, t_m: np.ndarray) -> MotionUncertainty | None:
        """Uncertainty of the remaining motion T_cur_ref = [R | t_m] from the reprojection fit of
        the reference's metric points (estimation/pose_uncertainty.py), propagated to the
        predicted image displacement by sampling; None when too few points carry depth."""
        if self.depth is None:
            return None
        try:
            cov = metric_pose_covariance(obs.pts_ref, obs.pts_cur, obs.K, self.depth.lookup(obs.ref_idx), R, t_m)
        except (TooFewFeaturesError, DegenerateGeometryError):
            return None
        surface = self._surface(obs)                 # back-projected once for all the samples
        d = self.displacement_between_px(obs, (R, t_m), surface=surface)
        ds = [self.displacement_between_px(obs, (Rs, ts), surface=surface) for Rs, ts in
              cov.samples(R, t_m, UNCERTAINTY_SAMPLES, seed=obs.index)]
        # The spread of the samples around the estimate (not their own mean): a displacement
        # is a length, so its samples are biased upward near zero and that is uncertainty too.
        sd = float(np.sqrt(np.mean((np.asarray(ds) - d) ** 2)))
        return MotionUncertainty(cov.sigma_translation_m, cov.sigma_rotation_rad, d, sd, cov.n_points)

    def homography_pose(self, obs: Observation) -> tuple[np.ndarray, np.ndarray] | None:
        """The pose estimator's own T_cur_ref (rotation and direction from the plane homographies)
        made metric with the fixed-depth scale (well posed however small the step), or None."""
        if obs.pure_rotation or float(np.linalg.norm(obs.t_dir_cur_ref)) < 1e-12:
            return np.asarray(obs.R_cur_ref, dtype=np.float64), np.zeros(3)
        try:
            est = scale_from_reference_depth(obs.pts_ref, obs.pts_cur, obs.K, obs.R_cur_ref, obs.t_dir_cur_ref,
                                             self.depth.lookup(obs.ref_idx))
        except (TooFewFeaturesError, DegenerateGeometryError):
            return None
        return np.asarray(obs.R_cur_ref, dtype=np.float64), est.S * np.asarray(obs.t_dir_cur_ref, dtype=np.float64)

    def evidence(self, obs: Observation, R: np.ndarray, t_m: np.ndarray, unc: MotionUncertainty,
                 pnp: tuple[np.ndarray, np.ndarray] | None) -> MotionUncertainty:
        """``unc`` with the two checks that do not rest on the fit's own covariance: the image
        shift between the homography pose (``homography_pose``) and RANSAC PnP on the reference
        depth (``pnp``, computed here when None), and the part of the current displacement that
        the last commanded step's prediction does not explain (the step was to leave at most
        EXECUTION_FRACTION of its displacement)."""
        if pnp is None:
            try:
                R_p, t_p, _ = metric_pose_pnp(obs.pts_ref, obs.pts_cur, obs.K, self.depth.lookup(obs.ref_idx))
                pnp = (R_p, t_p)
            except (TooFewFeaturesError, DegenerateGeometryError):
                pnp = None
        hom = self.homography_pose(obs)
        cross = math.inf if pnp is None or hom is None else self.displacement_between_px(obs, hom, pnp)
        gap = 0.0 if self._last_step_px is None else \
            max(0.0, unc.displacement_px - EXECUTION_FRACTION * self._last_step_px)
        unc = replace(unc, cross_check_px=cross, effect_gap_px=gap)
        return replace(unc, displacement_bound_px=unc.bound_px(self.config.stop_confidence_sigmas))

    def converged(self, obs: Observation, R: np.ndarray, t_m: np.ndarray,
                  unc: MotionUncertainty | None = None) -> tuple[bool, str]:
        """Whether the evidence puts the remaining motion [R | t_m] (T_cur_ref, metres) below the
        stop thresholds: with ``stop_image_px``, the bound of its true image displacement
        (MotionUncertainty.bound_px at ``stop_confidence_sigmas``); and a note saying why."""
        k = self.config.stop_confidence_sigmas
        if unc is None and k > 0:
            return False, ", no uncertainty for the remaining motion: convergence not supported"
        px = self.config.stop_image_px
        if px is None:
            S, theta = float(np.linalg.norm(t_m)), float(np.linalg.norm(R_to_rotvec(R)))
            sS, sT = (0.0, 0.0) if unc is None else (unc.sigma_translation_m, unc.sigma_rotation_rad)
            return S + k * sS < self.config.stop_translation_m and theta + k * sT < self.config.stop_rotation_rad, \
                f", sigma {sS * 1e3:.3f} mm / {math.degrees(sT):.4f} deg"
        if unc is None:
            d = self.predicted_displacement_px(obs, R, t_m)
            return d < px, f", predicted displacement {d:.3f} px"
        return unc.bound_px(k) < px, \
            f", predicted displacement {unc.displacement_px:.3f} +- {unc.displacement_sigma_px:.3f} px" \
            f", homography vs PnP {unc.cross_check_px:.3f} px, last step unexplained {unc.effect_gap_px:.3f} px" \
            f", bound {unc.bound_px(k):.3f} px"

    def evidence_floor(self, unc: MotionUncertainty | None) -> str:
        """Why the estimates cannot show convergence here ("" if they may): the part of the bound
        a motion cannot remove is above stop_image_px, and either at least the estimated
        displacement (a step would move the camera by less than the estimates resolve) or a
        small last step (EFFECT_STEP_MAX_PX) left more than stop_image_px unexplained (the
        estimates err by more than the steps they command) (FLOOR_PATIENCE)."""
        px = self.config.stop_image_px
        if unc is None or px is None:
            return ""
        floor = unc.floor_px(self.config.stop_confidence_sigmas)
        if floor < px:
            return ""
        if floor >= unc.displacement_px:
            return f"uncertainty {floor:.3f} px above the stop {px:.2f} px and the estimated {unc.displacement_px:.3f} px"
        if unc.effect_gap_px >= px and self._last_step_px is not None and self._last_step_px <= EFFECT_STEP_MAX_PX:
            return (f"the last step ({self._last_step_px:.3f} px) left {unc.effect_gap_px:.3f} px unexplained, "
                    f"above the stop {px:.2f} px")
        return ""

    def step_refused(self, S: float, theta: float, unc: MotionUncertainty | None) -> str:
        """Why a camera step of S metres and theta radians must not be commanded ("" if it may):
        beyond the configured largest plausible step, or not supported by its own uncertainty.
        Without an uncertainty (fewer than 8 points with reference depth fit the pose) the bound
        alone applies: the rotation still comes from every plane's matches, and the next
        iteration measures again (tune/limestone_below at 640 px: 3 points with depth, a 33.9 mm
        / 3.00 deg step for a true 38.4 mm / 3.00 deg)."""
        c = self.config
        if abs(S) > c.max_step_m or theta > c.max_step_rad:
            return (f"step {abs(S) * 1e3:.1f} mm / {math.degrees(theta):.2f} deg beyond the largest plausible "
                    f"(max_step {c.max_step_m * 1e3:.0f} mm / {math.degrees(c.max_step_rad):.1f} deg)")
        if unc is None:
            return ""
        if 2 * unc.displacement_sigma_px > max(STEP_SUPPORT_FRACTION * unc.displacement_px, STEP_SIGMA_FLOOR_PX):
            return (f"step not supported by its uncertainty (image displacement {unc.displacement_px:.2f} px, "
                    f"2 sigma {2 * unc.displacement_sigma_px:.2f} px)")
        return ""

    def scale(self, obs: Observation) -> tuple[ScaleEstimate, str]:
        if self.depth is None:
            raise InputError("i2acr: no reference depth; run the initialization first")
        if obs.pure_rotation or float(np.linalg.norm(obs.t_dir_cur_ref)) < 1e-12:
            return ScaleEstimate(0.0, len(obs.ref_idx), 0.0), "pure rotation"
        D_ref = self.depth.lookup(obs.ref_idx)
        if self.config.scale_route in ("eq15", "auto"):
            try:
                ratios = solve_depth_scale(obs.pts_ref, obs.pts_cur, obs.K, obs.R_cur_ref, obs.t_dir_cur_ref)
                est = iteration_scale(ratios, D_ref)
                if self.config.scale_route == "eq15" or abs(est.S) >= AUTO_SWITCH_M:
                    return est, "eq15"
            except (TooFewFeaturesError, DegenerateGeometryError):
                pass    # tiny motion: no parallax left for the homogeneous system
        return scale_from_reference_depth(obs.pts_ref, obs.pts_cur, obs.K, obs.R_cur_ref, obs.t_dir_cur_ref,
                                          D_ref), "fixed-depth"

    def _pnp_cross_check(self, obs: Observation, R: np.ndarray, t_m: np.ndarray, S: float,
                         route: str) -> tuple[np.ndarray, np.ndarray, float, str]:
        """For a large step, the metric pose from RANSAC PnP on the reference depth replaces the
        decomposition's (R, S t) when it explains at least as many inliers: it has no two-fold
        ambiguity and needs no translation direction (under a changed light the decomposition's
        direction was seen reversed, the depths then giving a negative S)."""
        try:
            R_p, t_p, n = metric_pose_pnp(obs.pts_ref, obs.pts_cur, obs.K, self.depth.lookup(obs.ref_idx))
        except (TooFewFeaturesError, DegenerateGeometryError):
            return R, t_m, S, route + ", PnP found nothing"
        if n < PNP_MIN_INLIER_FRACTION * len(obs.ref_idx):
            return R, t_m, S, route + f", PnP refused ({n} inliers)"
        return R_p, t_p, float(np.linalg.norm(t_p)), route + f" -> PnP on reference depth ({n} pts)"

    def coarse_pose(self, obs: Observation) -> tuple[np.ndarray, np.ndarray, float, str, int]:
        """The metric remaining motion T_cur_ref = (R, t_m) of a coarse (keypoint) estimate, with
        S = |t_m|, the route taken and the points used; changes no state. A scale that fails
        (too few points, no parallax: far sites) falls back to RANSAC PnP on the reference depth."""
        if self._coarse_cache is not None and self._coarse_cache[0] is obs:
            return self._coarse_cache[1]
        try:
            est, route = self.scale(obs)
        except (TooFewFeaturesError, DegenerateGeometryError) as exc:
            R_p, t_p, n = metric_pose_pnp(obs.pts_ref, obs.pts_cur, obs.K, self.depth.lookup(obs.ref_idx))
            out = (R_p, t_p, float(np.linalg.norm(t_p)), f"scale failed ({exc}) -> PnP on reference depth", n)
            self._coarse_cache = (obs, out)
            return out
        S = est.S
        if S < 0:       # the depths say the direction is reversed: S t_dir stays right
            route += ", direction reversed by depth"
        R = np.asarray(obs.R_cur_ref, dtype=np.float64)
        t_m = S * np.asarray(obs.t_dir_cur_ref, dtype=np.float64)
        if self.config.metric_refine and abs(S) < AUTO_SWITCH_M:
            R, t_m, n, how = metric_pose_with_fallback(obs.pts_ref, obs.pts_cur, obs.K,
                                                       self.depth.lookup(obs.ref_idx), R, t_m)
            S = float(np.linalg.norm(t_m))
            route += f" + {how} ({n} pts)"
        elif self.config.pnp_large_steps:
            R, t_m, S, route = self._pnp_cross_check(obs, R, t_m, S, route)
        out = (R, t_m, S, route, est.n_used)
        self._coarse_cache = (obs, out)
        return out

    def coarse_displacement_px(self, obs: Observation) -> float:
        """The image displacement (px) a coarse estimate's remaining motion predicts (no state
        changed): what the hand-over to the final stage is judged on."""
        R, t_m, *_ = self.coarse_pose(obs)
        return self.predicted_displacement_px(obs, R, t_m)

    def _decide(self, obs: Observation) -> Decision:
        R, t_m, S, route, n_used = self.coarse_pose(obs)
        self.observe_metric_pose(obs, Pose(R, t_m))
        theta = float(np.linalg.norm(R_to_rotvec(R)))
        unc = self.uncertainty(obs, R, t_m)
        if unc is not None:
            unc = self.evidence(obs, R, t_m, unc, (R, t_m) if "-> PnP" in route else None)
        note = f"S={S * 1e3:.3f} mm ({route}, {n_used} pts), rotation {math.degrees(theta):.4f} deg"
        return self._judge(obs, R, t_m, S, unc, note)

    def attach_final_stage(self) -> None:
        """The caller runs the final stage on the images (daemon/inspection.py does when
        ``config.final_stage``): from now on coarse estimates hand over to it (``measure_final``)
        instead of stopping; a caller without images never attaches and keeps the coarse loop."""
        self.final_stage_attached = self.config.final_stage

    def wants_final_stage(self) -> bool:
        """Whether the next image should be measured by the final stage first: its last
        measurement commanded the last step, or a coarse step small enough that what it leaves
        (EXECUTION_FRACTION of it) is within FINAL_HANDOVER_PX."""
        return self.final_stage_attached and self._final_next

    @numerical_errors("policy")
    def decide_final(self, index: int, fs: FinalStageResult, K: np.ndarray) -> Decision:
        """The decision from a final-stage measurement (estimation/final_stage.py, verdict
        MEASURED): its T_cur_ref (metric) is the remaining motion, its bound adds the light
        floor it stands on to its covariance; the same stop rule, floor, refusals and
        divergence guard as a coarse estimate."""
        R, t_m = np.asarray(fs.T_cur_ref.R), np.asarray(fs.T_cur_ref.t)
        S = float(np.linalg.norm(t_m))
        inl = np.asarray(fs.inliers, dtype=bool)
        obs = Observation(index, R, t_m / S if S > 0 else np.zeros(3), fs.pts_ref[inl],
                          fs.pts_ref[inl] + fs.displacement[inl], np.full(int(inl.sum()), -1, np.int64),
                          np.asarray(K, dtype=np.float64))
        self.observe_metric_pose(obs, fs.T_cur_ref)
        cov = np.asarray(fs.covariance)
        # No effect-gap term: the final stage measures the displacement itself, so what the last
        # step left undone (the unknown hand-eye's share, the stage's repeatability) is in the
        # measurement, not an error of it; its error is the covariance and the light floor
        # (validation/cloister_vault at 1920: estimated 0.22 px for a true 0.21 px, the gap 0.08).
        unc = MotionUncertainty(float(np.sqrt(max(np.trace(cov[3:, 3:]), 0.0))),
                                float(np.sqrt(max(np.trace(cov[:3, :3]), 0.0))), fs.displacement_px,
                                fs.displacement_sigma_px, fs.n_inliers, light_floor_px=fs.floor_px, stage="final")
        unc = replace(unc, displacement_bound_px=unc.bound_px(self.config.stop_confidence_sigmas))
        note = (f"final stage: S={S * 1e3:.3f} mm, rotation {math.degrees(float(np.linalg.norm(R_to_rotvec(R)))):.4f} deg, "
                f"measured field {fs.measured_px:.3f} px, light floor {fs.floor_px:.3f} px, {fs.reason}")
        decision = self._account(obs, self._judge(obs, R, t_m, S, unc, note))
        self._final_next = decision.T_ee_new is not None or decision.reestimate
        return decision

    def final_stage_failed(self, decision: Decision, reason: str) -> Decision:
        """The final stage gave no pose (``reason``) where a coarse ``decision`` handed over to
        it: what the coarse estimate decided alone (its ``fallback``), counted as any decision."""
        self._final_next = False
        fb = decision.fallback or Decision(None, math.nan, False, "", "")
        fb = replace(fb, reason=f"final stage: {reason}; " + fb.reason)
        return self._without_motion(fb) if fb.reestimate else fb

    def _judge(self, obs: Observation, R: np.ndarray, t_m: np.ndarray, S: float,
               unc: MotionUncertainty | None, note: str) -> Decision:
        """Stop rule, divergence guard, evidence floor and step refusals for the metric remaining
        motion (R, t_m) (T_cur_ref) of either stage. With the final stage attached, a coarse
        estimate that commands no motion (below the stop, at its floor, refused, diverging)
        hands over to it (``measure_final``), keeping what it would have decided alone as the
        ``fallback`` (a coarse "converged" falls back to not converged: only the final stage
        may say converged)."""
        plain = self._judge_plain(obs, R, t_m, S, unc, note)
        if not self.final_stage_attached or (unc is not None and unc.stage == "final") or plain.T_ee_new is not None:
            return plain
        fallback = plain
        if plain.verdict == Verdict.CONVERGED:
            fallback = replace(plain, verdict=Verdict.NOT_CONVERGED,
                               reason="the coarse estimate is below the stop but the final stage could not confirm it; "
                                      + plain.reason)
        return replace(plain, stop=False, verdict="", measure_final=True, fallback=fallback,
                       reason="the final stage measures; coarse: " + plain.reason)

    def _judge_plain(self, obs: Observation, R: np.ndarray, t_m: np.ndarray, S: float,
                     unc: MotionUncertainty | None, note: str) -> Decision:
        theta = float(np.linalg.norm(R_to_rotvec(R)))
        coarse = unc is None or unc.stage != "final"
        done, why = self.converged(obs, R, t_m, unc)
        note += why
        if done:
            return Decision(None, S, True, Verdict.CONVERGED, "the evidence puts the remaining motion below the stop; " + note,
                            uncertainty=unc)
        depth_scale = float(np.median(self.depth.depth)) if self.depth is not None else 1.0
        err = abs(S) + theta * depth_scale
        floor_err = DIVERGENCE_FLOOR_M
        if not coarse:
            # the final stage is judged in the image, as its stop rule: at 11 m its metric
            # translation is barely observed (validation/townhall_wings: S 1.5 -> 6.4 -> 8.6 mm
            # while the true displacement stayed 0.19-0.28 px), metres "grew" near the goal
            err, floor_err = unc.displacement_px * DIVERGENCE_FLOOR_M / DIVERGENCE_FLOOR_PX, DIVERGENCE_FLOOR_M
        if err > DIVERGENCE_GROWTH * self._best_err and err > floor_err:
            self._grew += 1
            if self._grew >= DIVERGENCE_PATIENCE:
                return Decision(None, S, True, Verdict.DIVERGED, "remaining error grew twice in a row; " + note,
                                uncertainty=unc)
        else:
            self._grew = 0
        self._best_err = min(self._best_err, err)
        floor = self.evidence_floor(unc)
        if floor and obs.index < self.config.max_iterations:
            # A step the evidence cannot tell from zero (or from noise) is not commanded: a fresh
            # capture shows whether the floor holds, FLOOR_PATIENCE of them end the loop.
            self._at_floor += 1
            if self._at_floor >= FLOOR_PATIENCE:
                return Decision(None, S, True, Verdict.NOT_CONVERGED,
                                f"at the floor of the evidence {self._at_floor} estimates in a row ({floor}); " + note,
                                uncertainty=unc)
            return Decision(None, S, False, "", f"{floor}, not commanded; " + note, uncertainty=unc)
        self._at_floor = 0
        refused = self.step_refused(S, theta, unc)
        if refused:
            return Decision(None, S, False, "", f"{refused}, not commanded; " + note, uncertainty=unc)
        if obs.index >= self.config.max_iterations:
            return Decision(None, S, True, Verdict.NOT_CONVERGED, "iteration cap reached; " + note, uncertainty=unc)
        A = Pose(R, t_m)
        if unc is not None and self._last_step_px is not None and unc.displacement_px > self._last_step_px:
            # the last step made it worse (a wild estimate, or the hand-eye's share): measure
            # again after a shorter step rather than repeat the same full one
            A = Pose(rotvec_to_R(WORSE_GAIN * R_to_rotvec(R)), WORSE_GAIN * t_m)
            note += f"; the last step left more than it moved, gain {WORSE_GAIN:g}"
        self._last_step_px = None if unc is None else unc.displacement_px
        self.last_estimate = Pose(R, t_m)           # E_i behind this step (with a gain, A != E_i)
        self._final_next = not coarse or (
            unc is not None and EXECUTION_FRACTION * unc.displacement_px <= self.handover_px(obs))
        return Decision(self.camera_to_hand(A), S, False, "", note, A, unc)

    def handover_px(self, obs: Observation) -> float:
        """FINAL_HANDOVER_PX at this camera's width (it is stated at 1920 px)."""
        width = 2.0 * float(np.asarray(obs.K)[0, 2]) + 1.0
        return FINAL_HANDOVER_PX * width / 1920.0


@dataclass(frozen=True)
class FivePointACRConfig:
    init_S_m: float = FIVEPT_INIT_S_M
    init_angle_bound_rad: float = FIVEPT_INIT_ANGLE_BOUND_RAD
    stop_S_m: float = FIVEPT_STOP_S_M
    stop_angle_rad: float = FIVEPT_STOP_ANGLE_RAD
    max_steps: int = FIVEPT_MAX_STEPS


class FivePointACRPolicy(ACRPolicy):
    """5pt-ACR bisection (Tian et al.): guessed S halved on direction flips, rotation bounded."""

    name = "5pt-acr"

    def __init__(self, config: FivePointACRConfig = FivePointACRConfig()) -> None:
        super().__init__()
        self.config = config
        self.S = config.init_S_m
        self.angle_bound = config.init_angle_bound_rad
        self._last_t: np.ndarray | None = None
        self._last_axis: np.ndarray | None = None

    def _decide(self, obs: Observation) -> Decision:
        t = np.asarray(obs.t_dir_cur_ref, dtype=np.float64)
        rv = R_to_rotvec(obs.R_cur_ref)
        theta = float(np.linalg.norm(rv))
        axis = rv / theta if theta > 0 else np.zeros(3)
        if self._last_t is not None and float(t @ self._last_t) < FIVEPT_FLIP_DOT:
            self.S /= 2.0
        if self._last_axis is not None and float(axis @ self._last_axis) < FIVEPT_FLIP_DOT:
            self.angle_bound = max(self.angle_bound / 2.0, self.config.stop_angle_rad)
        self._last_t, self._last_axis = t, axis
        note = f"S guess {self.S * 1e3:.3f} mm, bound {math.degrees(self.angle_bound):.3f} deg, " \
               f"rotation {math.degrees(theta):.4f} deg"
        if self.S < self.config.stop_S_m and theta < self.config.stop_angle_rad:
            return Decision(None, self.S, True, Verdict.CONVERGED, "guessed step and rotation below the stop; " + note)
        if obs.index >= self.config.max_steps:
            return Decision(None, self.S, True, Verdict.NOT_CONVERGED, "step cap reached; " + note)
        R = rotvec_to_R(axis * min(theta, self.angle_bound))
        A = Pose(R, t * self.S)
        return Decision(self.camera_to_hand(A), self.S, False, "", note, A)
