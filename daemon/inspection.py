"""The one inspection procedure, shared by ``acr sim`` and the daemon, against drivers/rig.py's Rig.

``capture_reference``: capture the reference, make the known stage translation, capture the aux
image under the same light, move back, then features, planes and the reference's metric depth
from its own aux pair. ``run_inspection``: the ACR loop (capture, estimate T_cur_ref, ask the
policy, move) until the policy stops, with one IterationRecord per estimate. Far from the goal
the coarse estimate (i2PE keypoints) measures; near it the dense final stage
(estimation/final_stage.py, ``_estimate``), which alone may end the loop "converged"; a loop
that does not converge returns to the axis positions of its best estimate (``_return_to_best``).

Frames: estimates are T_cur_ref (X_cur = R X_ref + t); motions are T_ee_new (new ee pose in the
current ee frame, drivers/rig.py). Free of daemon state-machine concerns: errors become an
Outcome.FAILED result with the reason and the rig stopped; the caller maps the rest.

Twin truth: when the rig has a ground truth (``Rig.ground_truth()``, drivers/truth.py) the
true camera pose at the reference image is kept in ``ReferenceData.meta["true_T_world_cam"]``
and the records' true_error_mm/deg are measured against it; truth never decides anything.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from acr.drivers.errors import DriverError, MotionAborted, NotSupportedError
from acr.drivers.rig import Frame, Rig
from acr.estimation.acr_policy import (
    ACRPolicy, Decision, I2ACRPolicy, Observation, Verdict, pure_translation_depth,
)
from acr.estimation.changes import ChangeConfig, ChangeResult, detect_changes, plane_warps_from_matches
from acr.estimation.changes import Registration, RegistrationMethod
from acr.estimation.changes import register as register_pair
from acr.estimation.changes.align import DenseWarp, dense_warp_homography, depth_warp
from acr.estimation.changes.exposure import clipped_fraction, fuse_exposures
from acr.estimation.changes.regions import depth_from_sparse
from acr.estimation.errors import EstimationError, TooFewFeaturesError, numerical_errors
from acr.estimation.features import FeatureConfig, MatchConfig, extract_features, match_features
from acr.estimation.depth import ReferenceDepth
from acr.estimation.final_stage import FinalStageConfig, FinalStageResult, FinalVerdict, run_final_stage
from acr.estimation.geometry import Pose
from acr.estimation.i2pe import PoseConfig, estimate_pose
from acr.estimation.metrics import afd
from acr.estimation.planes import PlaneConfig, TwoViewPlaneSource
from acr.estimation.planes.base import erode
from acr.estimation.survey import DEFAULT_MAX_BASELINE_M, DEFAULT_VIEWS, SurveyConfig, SurveyView, build_survey
from acr.estimation.scale import reference_depth, solve_depth_scale
from acr.estimation.types import Features, RelativePose, View

from .errors import InspectionAborted
from .observer import InspectionObserver, IterationContext
from .records import InspectionResult, IterationRecord, Outcome, ReferenceData
from .survey_capture import capture_survey

log = logging.getLogger(__name__)

# The reference's aux translation (ee frame, metres): 40 mm sideways gives ~16 px of parallax at
# 4 m with f = 1600 px, enough for 2-3% depth per point and well under 0.1% for the median.
DEFAULT_AUX_TRANSLATION_M = (0.04, 0.0, 0.0)
# Same light, small known translation: a strict ratio keeps the depth pair clean.
AUX_MATCH = MatchConfig(ratio=0.7, mutual=True)
POSE_METHOD_OF_POLICY = {"i2acr": "i2pe", "i2acr-he": "i2pe", "5pt-acr": "5pt"}
# Policies stop themselves (iteration caps); this only guards against one that never does.
LOOP_GUARD_ITERATIONS = 1000
# An inspection that did not converge returns to the pose of its best estimate when the last
# one is worse by more than this (px; the estimates' own noise near the goal, ~0.1-0.3 px).
RETURN_MARGIN_PX = 0.3
# The bracket of a clipping final image (``_bracketed``): the first short exposure is this times
# the configured one (2 stops: 1.9x the levels after a gamma of 2.2), each next one this times
# the last while the short one still clips more than bracket_clipped_frac, down to the minimum.
BRACKET_STEP = 0.25
BRACKET_MIN_SCALE = 1.0 / 64
# The rig is still where it took the final image when every axis is within this (m or rad).
BRACKET_SAME_POSE = 1e-6


@dataclass(frozen=True)
class InspectionConfig:
    """Values of [estimation], taken as given (their bounds: daemon/config_schema.py).
    ``pose_method``: "i2pe", "5pt", "deh", or "" for the policy's own (i2acr: i2pe, 5pt-acr:
    5pt as its authors did). ``depth_route``: "ref-aux" (the reference's aux pair, same light:
    our default) or "init" (the paper's I0/I_init initialization, Eqs. 13-14).
    ``afd_every_iteration``: AFD (two SIFT passes) per iteration, else only at the end; AFD
    is logged, never used to stop, and not counted in compute time."""

    aux_translation_m: tuple[float, float, float] = DEFAULT_AUX_TRANSLATION_M
    features: FeatureConfig = FeatureConfig()
    pose: PoseConfig = field(default_factory=PoseConfig)
    pose_method: str = ""
    depth_route: str = "ref-aux"
    reference_planes: bool = True
    change_detection: bool = True
    changes: ChangeConfig = ChangeConfig()
    afd_every_iteration: bool = True
    final_stage: FinalStageConfig = FinalStageConfig()
    capture_timeout_s: float = 10.0
    move_timeout_s: float = 120.0
    # The reference survey (estimation/survey.py): views beyond the aux view (0 = off, the one-aux
    # path) and the largest stage translation from the reference (metres).
    survey_views: int = DEFAULT_VIEWS
    survey_max_baseline_m: float = DEFAULT_MAX_BASELINE_M
    # A final or reference image that clips on more than this share of its pixels is bracketed (a
    # shorter exposure fused where it clips, estimation/changes/exposure.py) for the change map; 1: never.
    bracket_clipped_frac: float = 0.01

    def survey_config(self) -> SurveyConfig:
        return SurveyConfig(views=self.survey_views, max_baseline_m=self.survey_max_baseline_m)


_Aborted = InspectionAborted


def _translation(t: tuple[float, float, float] | np.ndarray) -> Pose:
    return Pose(np.eye(3), np.asarray(t, dtype=np.float64))


def _capture(rig: Rig, config: InspectionConfig, observer: InspectionObserver, role: str) -> Frame:
    if observer.should_abort():
        raise _Aborted(f"aborted before the {role} capture")
    frame = rig.capture(timeout=config.capture_timeout_s)
    observer.on_frame(role, frame)
    return frame


def _move(rig: Rig, T_ee_new: Pose, config: InspectionConfig, observer: InspectionObserver) -> float:
    if observer.should_abort():
        raise _Aborted("aborted before a motion")
    return float(rig.move_relative(T_ee_new, timeout=config.move_timeout_s).seconds)


def _pair_depth(feat_a, feat_b, intr, translation_m: float, source: str) -> tuple[ReferenceDepth, np.ndarray]:
    """Metric depth at view a's keypoints from a pure stage translation a -> b."""
    m = match_features(feat_a, feat_b, AUX_MATCH)
    if len(m) < 8:
        raise TooFewFeaturesError(f"{source} pair: {len(m)} matches, need 8")
    return pure_translation_depth(feat_a.points[m.idx_a], feat_b.points[m.idx_b], m.idx_a, intr.K,
                                  translation_m, source)


def capture_reference(rig: Rig, site: str, config: InspectionConfig, observer: InspectionObserver) -> ReferenceData:
    """Reference image, aux image after the known stage translation, the survey views (when
    ``config.survey_views`` > 0: estimation/survey.py), back to the reference.

    With a survey, the reference's planes, keypoint depth and ``survey`` come from it (the one-aux
    pair remains the fallback when the survey fails, with a warning). Raises the
    estimation/driver error that stops it, or InspectionAborted (the rig is stopped first when
    it moved).
    """
    observer.on_phase("reference", site)
    intr = rig.intrinsics
    survey_views = None
    try:
        frame = _capture(rig, config, observer, "reference")
        positions = rig.axis_positions()
        # where the reference clips, a shorter exposure of the same view for the change map
        change_image, ref_bracket = _bracketed(rig, site, frame.image, positions, config, observer, "reference")
        gt = rig.ground_truth()
        truth = None if gt is None else gt.T_world_cam()      # simulated rigs only
        rig.move_relative(_translation(config.aux_translation_m), timeout=config.move_timeout_s)
        aux = _capture(rig, config, observer, "reference-aux")
        try:
            feat = extract_features(frame.image, intr, config.features)
            feat_aux = extract_features(aux.image, intr, config.features)
            S_aux = float(np.linalg.norm(config.aux_translation_m))
            depth, t_dir = _pair_depth(feat, feat_aux, intr, S_aux, "ref-aux")
        except EstimationError:
            rig.move_axes(positions, timeout=config.move_timeout_s)   # back before refusing
            raise
        if config.survey_views > 0:         # the aux pair's depth gives the site's distance
            survey_views = capture_survey(
                rig, float(np.median(depth.depth)), config.survey_config(), config.features,
                lambda role: _capture(rig, config, observer, role), lambda T: _move(rig, T, config, observer),
                positions, lambda p: rig.move_axes(p, timeout=config.move_timeout_s),
                np.asarray(config.aux_translation_m, dtype=np.float64))
        else:
            rig.move_axes(positions, timeout=config.move_timeout_s)
    except (DriverError, _Aborted):
        rig.stop()
        raise
    aux_baseline = -t_dir * S_aux           # X_aux = X_ref + t_dir S = X_ref - baseline
    survey = None
    if survey_views is not None:
        try:
            aux_view = SurveyView(aux.image, feat_aux, np.asarray(config.aux_translation_m, dtype=np.float64))
            survey = replace(build_survey(frame.image, feat, [aux_view, *survey_views.views], intr, config.survey_config()),
                             capture_seconds=survey_views.seconds, travel_m=survey_views.travel_m)
            log.info("survey of %s: %d views, %d planes, depth on %.0f %% of the image, %.1f s and %.0f mm of travel",
                     site, len(survey.t_ee_m), len(survey.planes), 100 * survey.coverage(), survey.capture_seconds,
                     survey.travel_m * 1e3)
        except EstimationError as exc:     # the one-aux pair still gives depth (and planes below)
            log.warning("reference survey not computed (one-aux depth and planes used): %s", exc)
    planes = None
    if config.reference_planes and survey is not None and survey.planes:
        planes = erode(survey.segmentation(), PlaneConfig().erosion_px)
    elif config.reference_planes:
        try:
            ref_view = View(frame.image, feat, View(aux.image, feat_aux), aux_baseline)
            planes = TwoViewPlaneSource(PlaneConfig(source="two-view")).segment(ref_view, intr)
        except EstimationError as exc:     # planes are optional here: i2PE segments on its own
            log.warning("reference planes not computed: %s", exc)
    if survey is not None:
        at_keypoints = survey.keypoint_depth(feat)
        if len(at_keypoints) >= 3:
            depth = at_keypoints
    reference = ReferenceData(
        site=site, image=frame.image, aux_image=aux.image,
        aux_translation_ee=np.asarray(config.aux_translation_m, dtype=np.float64), intrinsics=intr,
        axis_positions=dict(positions), features=feat, aux_features=feat_aux, planes=planes,
        depth=depth, survey=survey,
        change_image=change_image if ref_bracket is not None and ref_bracket.fused is not None else None,
        meta={"time": time.time(), "aux_baseline_cam_m": aux_baseline.tolist(),
              **({} if ref_bracket is None else {"bracket": ref_bracket.to_json()}),
              "aux_t_dir_cam": t_dir.tolist(), "timestamp": frame.timestamp,
              **({} if survey is None else {"survey_seconds": survey.capture_seconds,
                                            "survey_travel_mm": survey.travel_m * 1e3,
                                            "survey_views": int(len(survey.t_ee_m))}),
              **({} if truth is None else {"true_T_world_cam": truth.to_dict()})},
    )
    observer.on_reference(reference)
    return reference


def _true_error(rig: Rig, reference: ReferenceData) -> tuple[float | None, float | None]:
    """(mm, deg) of the camera's remaining error to the true pose stored at reference capture,
    when the rig has a ground truth (drivers/truth.py); else (None, None)."""
    gt = rig.ground_truth()
    truth = reference.meta.get("true_T_world_cam")
    if gt is None or truth is None:
        return None, None
    metres, radians = gt.error_to(Pose.from_dict(truth))
    return metres * 1e3, math.degrees(radians)


def _ref_view(reference: ReferenceData) -> View:
    baseline = reference.meta.get("aux_baseline_cam_m")
    return View(reference.image, reference.features, View(reference.aux_image, reference.aux_features),
                None if baseline is None else np.asarray(baseline, dtype=np.float64), reference.planes)


def _init_depth(rig: Rig, reference: ReferenceData, ref_view: View, policy: I2ACRPolicy, method: str,
                config: InspectionConfig, observer: InspectionObserver) -> tuple[ReferenceDepth, Frame, float, float]:
    """The paper's initialization: I0, known translation, I_init; D0 (Eq. 13), D_ref (Eq. 14).
    Returns the depth, the I_init frame (the first iteration starts there), motion and compute s."""
    intr = reference.intrinsics
    f0 = _capture(rig, config, observer, "initial")
    motion_s = _move(rig, policy.initialization_motion(), config, observer)
    f_init = _capture(rig, config, observer, "init")
    t0 = time.perf_counter()
    feat0 = extract_features(f0.image, intr, config.features)
    feat_init = extract_features(f_init.image, intr, config.features)
    S_init = float(np.linalg.norm(policy.initialization_motion().t))
    depth0, t_dir0 = _pair_depth(feat0, feat_init, intr, S_init, "init")
    policy.add_translation_pair(policy.initialization_motion().t, -t_dir0)   # X_init = X_0 + t_dir S
    est = estimate_pose(ref_view, View(f0.image, feat0), intr, method, config.pose)
    if est.pure_rotation:
        raise TooFewFeaturesError("init: the reference and I0 differ by a pure rotation; no parallax for Eq. 14")
    ratios = solve_depth_scale(reference.features.points[est.inlier_ref_idx], feat0.points[est.inlier_cur_idx],
                               intr.K, est.R_cur_ref, est.t_cur_ref)
    idx, D = reference_depth(ratios, est.inlier_ref_idx, est.inlier_cur_idx, depth0.idx, depth0.depth)
    if len(idx) < 3:
        raise TooFewFeaturesError(f"init: {len(idx)} reference keypoints with depth (P <= L <= J)")
    return ReferenceDepth.at_keypoints(reference.features, idx, D, "init"), f_init, motion_s, time.perf_counter() - t0


def _afd(a: np.ndarray, b: np.ndarray) -> float:
    try:
        with numerical_errors("afd"):
            return afd(a, b)
    except EstimationError:
        return float("nan")


def _no_features(image: np.ndarray) -> Features:
    """An empty feature set for an image whose features could not be extracted (a failed iteration)."""
    h, w = image.shape[:2]
    z2, z = np.zeros((0, 2)), np.zeros(0, np.float32)
    return Features(z2, z2, np.zeros((0, 128), np.float32), z, z, z, w, h)


def _final_on(policy: ACRPolicy) -> bool:
    return isinstance(policy, I2ACRPolicy) and policy.final_stage_attached and policy.depth is not None


# The survey's dense depth is sampled for the final stage every this many px at 1920 px width
# (about final_stage.MAX_POINTS points over a fully covered 1920x1280 image).
SURVEY_STEP_PX = 24.0


def _final_depth(reference: ReferenceData, depth: ReferenceDepth) -> ReferenceDepth:
    """The final stage's reference points: the survey's dense depth when the reference has one
    (points on a grid, with their sigma), else the policy's keypoint depth."""
    if reference.survey is not None:
        step = SURVEY_STEP_PX * reference.intrinsics.width / 1920.0
        pts, D, S = reference.survey.sample(step)
        if len(pts) >= FinalStageConfig().min_inliers:
            return ReferenceDepth.from_image_points(pts, D, S, reference.intrinsics, "survey")
    return depth


def _final(policy: I2ACRPolicy, frame: Frame, reference: ReferenceData, config: InspectionConfig) -> FinalStageResult:
    """The dense final stage on this frame with the policy's reference depth; a typed error
    becomes a TOO_FEW verdict naming it."""
    d = policy.depth
    try:
        return run_final_stage(reference.image, frame.image, reference.intrinsics,
                               _final_depth(reference, d), config.final_stage)
    except EstimationError as exc:
        return FinalStageResult(FinalVerdict.TOO_FEW, f"{type(exc).__name__}: {exc}")


def _estimate(policy: ACRPolicy, index: int, frame: Frame, reference: ReferenceData, ref_view: View, method: str,
              config: InspectionConfig) -> tuple[View, RelativePose | None, Decision, FinalStageResult | None]:
    """Features, T_cur_ref and the policy's decision for one frame. A typed estimation error
    (OpenCV's included, estimation/errors.py) is not the end: the policy decides whether to
    estimate again from a fresh capture or stop safely (ACRPolicy.failed_estimate).

    With the final stage on (I2ACRConfig.final_stage): the final stage measures first when the
    policy expects a small remaining motion (``wants_final_stage``), else after a coarse estimate
    that predicts at most the hand-over displacement, and whenever the coarse estimate gives no
    motion (failed, refused, at its floor, below the stop: only the final stage may say
    "converged"). The coarse estimate is used only when the final stage gave no pose."""
    intr = reference.intrinsics
    cur_view = View(frame.image, _no_features(frame.image))
    final_on = _final_on(policy)
    fs: FinalStageResult | None = None
    if final_on and policy.wants_final_stage():
        fs = _final(policy, frame, reference, config)
        if fs.ok:
            return cur_view, None, policy.decide_final(index, fs, intr.K), fs
    try:
        feat = extract_features(frame.image, intr, config.features)
        cur_view = View(frame.image, feat)
        est = estimate_pose(ref_view, cur_view, intr, method, config.pose)
        obs = Observation(index, est.R_cur_ref, est.t_cur_ref, reference.features.points[est.inlier_ref_idx],
                          feat.points[est.inlier_cur_idx], est.inlier_ref_idx, intr.K, est.pure_rotation)
        if final_on and fs is None and policy.coarse_displacement_px(obs) <= policy.handover_px(obs):
            fs = _final(policy, frame, reference, config)
            if fs.ok:
                return cur_view, est, policy.decide_final(index, fs, intr.K), fs
        decision = policy.decide(obs)
    except EstimationError as exc:
        failure = f"{type(exc).__name__}: {exc}"
        log.warning("iteration %d of %s: no estimate (%s)", index, reference.site, failure)
        if final_on and fs is None:
            fs = _final(policy, frame, reference, config)
            if fs.ok:
                return cur_view, None, policy.decide_final(index, fs, intr.K), fs
        return cur_view, None, policy.failed_estimate(index, failure), fs
    if final_on and decision.T_ee_new is None and decision.verdict != Verdict.CONVERGED:
        if fs is None:
            fs = _final(policy, frame, reference, config)
        if fs.ok:
            return cur_view, est, policy.decide_final(index, fs, intr.K), fs
        if decision.measure_final:
            decision = policy.final_stage_failed(decision, fs.reason)
    return cur_view, est, decision, fs


def _record(index: int, est: RelativePose | None, fs: FinalStageResult | None, decision: Decision, unc,
            positions: dict, afd_px: float, compute_s: float, motion_s: float, err_mm, err_deg, hand_eye,
            aborting: bool) -> IterationRecord:
    """One iteration's record: the pose of the stage that decided (final or coarse)."""
    final = unc is not None and unc.stage == "final" and fs is not None and fs.ok
    if final:
        S = float(np.linalg.norm(fs.T_cur_ref.t))
        R, t = fs.T_cur_ref.R, (fs.T_cur_ref.t / S if S > 0 else np.zeros(3))
    else:
        R, t = (np.eye(3), np.zeros(3)) if est is None else (est.R_cur_ref, est.t_cur_ref)
    return IterationRecord(
        index=index, R_cur_ref=R, t_cur_ref=t, scale_m=decision.scale_m,
        n_matches=fs.n_inliers if final else (0 if est is None else est.n_matches),
        planes=0 if est is None or final else est.planes,
        commanded=None if aborting else decision.T_ee_new,
        axis_positions=positions, afd_px=afd_px, compute_seconds=compute_s,
        motion_seconds=motion_s, true_error_mm=err_mm, true_error_deg=err_deg, hand_eye=hand_eye,
        note=("aborted before the motion; " if aborting else "") + decision.reason, failed=est is None and not final,
        stage="final" if final else "coarse",
        **({} if unc is None else dict(
            displacement_px=unc.displacement_px, displacement_sigma_px=unc.displacement_sigma_px,
            sigma_translation_m=unc.sigma_translation_m, sigma_rotation_rad=unc.sigma_rotation_rad,
            cross_check_px=unc.cross_check_px, effect_gap_px=unc.effect_gap_px,
            displacement_bound_px=unc.displacement_bound_px, light_floor_px=unc.light_floor_px)))


def _return_to_best(rig: Rig, reference: ReferenceData, policy: ACRPolicy, best: tuple[float, int, dict], index: int,
                    config: InspectionConfig, observer: InspectionObserver
                    ) -> tuple[IterationRecord, np.ndarray, FinalStageResult | None]:
    """Back to the axis positions of the best estimate (the loop never ends farther than its
    best), one capture there, measured by the final stage when it is on (no decision taken)."""
    if observer.should_abort():
        raise _Aborted("aborted before returning to the best pose")
    motion_s = float(rig.move_axes(best[2], timeout=config.move_timeout_s).seconds)
    frame = _capture(rig, config, observer, "iteration")
    t0 = time.perf_counter()
    fs = _final(policy, frame, reference, config) if _final_on(policy) else None
    compute_s = time.perf_counter() - t0
    err_mm, err_deg = _true_error(rig, reference)
    note = f"returned to the axis positions of iteration {best[1]}"
    extra: dict = {}
    if fs is not None and fs.ok:
        note += f"; final stage there: {fs.displacement_px:.3f} +- {fs.displacement_sigma_px:.3f} px"
        extra = dict(displacement_px=fs.displacement_px, displacement_sigma_px=fs.displacement_sigma_px,
                     displacement_bound_px=fs.bound_px(policy.config.stop_confidence_sigmas),
                     light_floor_px=fs.floor_px, stage="final")
    record = IterationRecord(index=index, R_cur_ref=np.eye(3), t_cur_ref=np.zeros(3), scale_m=math.nan,
                             n_matches=0 if fs is None else fs.n_inliers, planes=0, commanded=None,
                             axis_positions=rig.axis_positions(), afd_px=_afd(reference.image, frame.image),
                             compute_seconds=compute_s, motion_seconds=motion_s, true_error_mm=err_mm,
                             true_error_deg=err_deg, note=note, **extra)
    return record, frame.image, fs


def _coarse_for_changes(reference: ReferenceData, ref_view: View, image: np.ndarray, method: str,
                        config: InspectionConfig) -> tuple[np.ndarray, RelativePose] | None:
    """A coarse estimate of the final image for the change map's plane warps, when the last
    iteration was measured by the final stage alone (None, logged, if it fails)."""
    try:
        feat = extract_features(image, reference.intrinsics, config.features)
        return feat.points, estimate_pose(ref_view, View(image, feat), reference.intrinsics, method, config.pose)
    except EstimationError as exc:
        log.warning("change map of %s: no coarse estimate of the final image (%s)", reference.site, exc)
        return None


def _depth_warp(reference: ReferenceData, final: FinalStageResult | None) -> DenseWarp | None:
    """The reference warped with what the inspection measured: the final stage's pose and the
    survey's dense depth (None without either)."""
    if final is None or not final.ok or reference.survey is None:
        return None
    sv = reference.survey
    try:
        return depth_warp(sv.depth_m, sv.scale, reference.intrinsics, final.T_cur_ref.R, final.T_cur_ref.t)
    except EstimationError as exc:
        log.warning("change map of %s: no depth-aware warp (%s)", reference.site, exc)
        return None


def final_changes(reference: ReferenceData, image: np.ndarray, cur_points: np.ndarray | None,
                  est: RelativePose | None, config: InspectionConfig,
                  final: FinalStageResult | None = None) -> ChangeResult | None:
    """The change map of the final image. Geometry, most specific first: the reference warped
    pixel by pixel with the final stage's measured pose (``final``, metric) and the survey's
    dense depth, where the survey has depth; per-plane warps fitted to the final estimate's
    inliers (reference planes) and their global homography elsewhere; without inliers, the
    homography of the depth-aware warp, else the images registered (register.py). Areas in mm^2
    from the reference's sparse depth mapped into the final image. None (logged) when the
    detector refuses the pair."""
    try:
        registration, warps, H = None, [], None
        dense = _depth_warp(reference, final)
        if est is not None and cur_points is not None:
            try:
                H, warps = plane_warps_from_matches(reference.features.points[est.inlier_ref_idx],
                                                    cur_points[est.inlier_cur_idx], reference.planes)
            except TooFewFeaturesError as exc:
                log.warning("change map of %s: %s", reference.site, exc)
        if H is None and dense is not None:
            H = dense_warp_homography(dense)
        if H is None:                                 # a map all the same: registered from the images
            log.warning("change map of %s: no geometry from the estimate; registered from the images", reference.site)
            registration = register_pair(reference.image, image)
            H = registration.H_cur_ref
        if dense is not None:
            registration = Registration(H, RegistrationMethod.POSE_DEPTH, _pose_confidence(final))
        depth = None
        if reference.depth is not None and len(reference.depth.idx) >= 3:
            pts = reference.features.points[np.asarray(reference.depth.idx, dtype=np.int64)]
            pts_cur = cv2.perspectiveTransform(pts.reshape(-1, 1, 2), H).reshape(-1, 2)
            depth = depth_from_sparse(pts_cur, np.asarray(reference.depth.depth), image.shape[:2])
        ref_image = reference.image if reference.change_image is None else reference.change_image
        return detect_changes(ref_image, image, H_cur_ref=H, registration=registration,
                              ref_planes=reference.planes, plane_warps=warps, dense_warp=dense,
                              depth_m=depth, K=reference.intrinsics.K, config=config.changes)
    except EstimationError as exc:
        log.warning("change map of %s not computed: %s", reference.site, exc)
        return None


@dataclass(frozen=True)
class Bracket:
    """What the bracket of the final image did: the exposures taken (s; the first is the final
    image's), their clipped shares, the rig time they cost, the fusion (exposure.py) or why not."""

    exposures_s: tuple[float, ...]
    clipped: tuple[float, ...]
    rig_seconds: float
    fused: dict | None = None
    why_not: str = ""

    def to_json(self) -> dict:
        return {"exposures_s": [round(e, 6) for e in self.exposures_s], "clipped": [round(c, 5) for c in self.clipped],
                "rig_seconds": round(self.rig_seconds, 4), "fused": self.fused, "why_not": self.why_not}


def _still_at(rig: Rig, positions: dict[str, float]) -> bool:
    try:
        now = rig.axis_positions()
    except DriverError:
        return False
    return bool(positions) and all(abs(now.get(k, math.inf) - v) <= BRACKET_SAME_POSE for k, v in positions.items())


def _bracketed(rig: Rig, site: str, image: np.ndarray, positions: dict[str, float], config: InspectionConfig,
               observer: InspectionObserver, what: str = "final") -> tuple[np.ndarray, Bracket | None]:
    """The image to map: the ``what`` (final / reference) ``image`` itself, or, when more than
    ``config.bracket_clipped_frac`` of it clips and the rig is still at ``positions`` (where it
    was taken), ``image`` fused with a shorter exposure of the same view (BRACKET_STEP, down to
    BRACKET_MIN_SCALE while the short one still clips more than the fraction). A rig that cannot
    set its exposure, a capture that fails or a fusion that cannot relate the two leave
    ``image``, logged (Bracket.why_not)."""
    clipped = clipped_fraction(image)
    if clipped <= config.bracket_clipped_frac:
        return image, None
    shorts: list[Frame] = []
    short_clipped: list[float] = []          # clipped_fraction of each short one, as taken
    t0, wall0 = rig.elapsed_seconds(), time.perf_counter()

    def done(out: np.ndarray, fused: dict | None, why_not: str) -> tuple[np.ndarray, Bracket]:
        spent = rig.elapsed_seconds() - t0 or time.perf_counter() - wall0     # wall time on wall rigs
        # the final image's exposure: the configured one, which the first short one divides
        first = shorts[0] if shorts else None
        scale = 0.0 if first is None else float(first.meta.get("exposure_scale", BRACKET_STEP))
        long_s = first.exposure_s / scale if first is not None and scale > 0 else 0.0
        b = Bracket((long_s, *(f.exposure_s for f in shorts)), (clipped, *short_clipped),
                    spent, fused, why_not)
        if why_not:
            log.warning("change map of %s: %.1f %% of the %s image clips; not bracketed (%s)", site,
                        100 * clipped, what, why_not)
        return out, b

    if not _still_at(rig, positions):
        return done(image, None, f"the rig is no longer where it took the {what} image")
    scale = BRACKET_STEP
    try:
        while True:
            if observer.should_abort():
                return done(image, None, "aborted")
            shorts.append(rig.capture_exposure(scale, timeout=config.capture_timeout_s))
            observer.on_frame(f"{what}-bracket", shorts[-1])
            short_clipped.append(clipped_fraction(shorts[-1].image))
            if short_clipped[-1] <= config.bracket_clipped_frac or \
                    scale * BRACKET_STEP < BRACKET_MIN_SCALE:
                break
            scale *= BRACKET_STEP
    except NotSupportedError as exc:
        return done(image, None, f"the camera cannot set its exposure: {exc}")
    except (DriverError, ValueError) as exc:
        if not shorts:
            return done(image, None, f"the short exposure failed: {exc}")
        log.warning("change map of %s: a further short exposure failed (%s); the last one is used", site, exc)
    try:
        fused = fuse_exposures(image, shorts[-1].image)
    except EstimationError as exc:
        return done(image, None, str(exc))
    out, b = done(fused.image, fused.to_json(), "")
    log.info("change map of %s: bracketed, %.1f %% of the %s image clipped at %.4g s; exposures %s s "
             "(%.3g s of rig time), the shortest fused (%.1f %% of the pixels from it, %.1f %% still clipped)",
             site, 100 * clipped, what, b.exposures_s[0], ", ".join(f"{e:.4g}" for e in b.exposures_s[1:]), b.rig_seconds,
             100 * fused.from_short, 100 * fused.clipped)
    return out, b


def _pose_confidence(final: FinalStageResult) -> float:
    """The share of the final stage's measured points its pose fits."""
    measured = int(np.count_nonzero(np.all(np.isfinite(final.displacement), axis=1))) if final.displacement.size else 0
    return 0.0 if measured == 0 else min(1.0, final.n_inliers / measured)


def run_inspection(rig: Rig, reference: ReferenceData, policy: ACRPolicy, config: InspectionConfig,
                   observer: InspectionObserver) -> InspectionResult:
    """The ACR loop. Never raises for estimation or driver errors: a failed estimate is a failed
    iteration (the policy estimates again or stops safely), a driver error ends it as FAILED."""
    started, wall0 = time.time(), time.perf_counter()
    sim0 = rig.elapsed_seconds()
    method = config.pose_method or POSE_METHOD_OF_POLICY.get(policy.name, "i2pe")
    ref_view = _ref_view(reference)
    records: list[IterationRecord] = []
    compute_s = 0.0
    last_image: np.ndarray | None = None
    outcome, reason = Outcome.FAILED, ""
    first_frame: Frame | None = None
    last: tuple[np.ndarray, RelativePose] | None = None      # the final image's points and estimate
    last_final: FinalStageResult | None = None     # the final stage's measurement of that image
    best: tuple[float, int, dict] | None = None      # the smallest estimated displacement, where
    try:
        if policy.needs_depth:
            observer.on_phase("initialization", config.depth_route)
            if config.depth_route == "ref-aux" and reference.depth is not None:
                policy.set_depth(reference.depth)
            else:
                depth, first_frame, _, c = _init_depth(rig, reference, ref_view, policy, method, config, observer)
                compute_s += c
                policy.set_depth(depth)
            aux_dir = reference.meta.get("aux_t_dir_cam")
            if aux_dir is not None:        # X_aux = X_ref + t_dir S: the camera moved by -t_dir S
                policy.add_translation_pair(reference.aux_translation_ee, -np.asarray(aux_dir, dtype=np.float64))
            if isinstance(policy, I2ACRPolicy) and policy.depth is not None:
                policy.attach_final_stage()
        observer.on_phase("iterating", policy.name)
        reason = f"the loop guard of {LOOP_GUARD_ITERATIONS} iterations ended it"
        outcome = Outcome.NOT_CONVERGED
        for index in range(LOOP_GUARD_ITERATIONS):
            frame = first_frame if first_frame is not None else _capture(rig, config, observer, "iteration")
            first_frame = None
            last_image, last, last_final = frame.image, None, None    # geometry of this image only
            t0 = time.perf_counter()
            cur_view, est, decision, fs = _estimate(policy, index, frame, reference, ref_view, method, config)
            step_compute = time.perf_counter() - t0
            compute_s += step_compute
            afd_px = _afd(reference.image, frame.image) if (config.afd_every_iteration or decision.stop) else math.nan
            err_mm, err_deg = _true_error(rig, reference)
            positions = rig.axis_positions()          # where this image was taken
            aborting = not decision.stop and observer.should_abort()
            motion_s = 0.0
            if decision.T_ee_new is not None and not decision.stop and not aborting:
                motion_s = _move(rig, decision.T_ee_new, config, observer)
            unc = decision.uncertainty
            record = _record(index, est, fs, decision, unc, positions, afd_px, step_compute, motion_s,
                             err_mm, err_deg, policy.hand_eye_state(), aborting)
            records.append(record)
            if unc is not None and math.isfinite(unc.displacement_px) and (best is None or unc.displacement_px < best[0]):
                best = (unc.displacement_px, index, dict(positions))
            last = None if est is None else (cur_view.features.points, est)   # the change map's geometry
            last_final = fs
            depth = policy.depth if isinstance(policy, I2ACRPolicy) else None
            observer.on_iteration(IterationContext(
                record, reference, cur_view, est,
                depth,
                move_pose=None if record.commanded is None else decision.camera_motion))
            if aborting:
                raise InspectionAborted("aborted before a motion")
            if decision.stop:
                outcome = {Verdict.CONVERGED: Outcome.CONVERGED, Verdict.DIVERGED: Outcome.DIVERGED,
                           Verdict.FAILED: Outcome.FAILED}.get(decision.verdict, Outcome.NOT_CONVERGED)
                reason = decision.reason
                if outcome is Outcome.FAILED:
                    rig.stop()      # nothing was commanded; the one stop path all the same
                break
        if outcome is not Outcome.CONVERGED and best is not None and records and \
                records[-1].displacement_px > best[0] + RETURN_MARGIN_PX:
            back = _return_to_best(rig, reference, policy, best, len(records), config, observer)
            records.append(back[0])
            last_image, last, last_final = back[1], None, back[2]
            reason += f"; returned to the pose of iteration {best[1]} (estimated {best[0]:.3f} px)"
    except (_Aborted, MotionAborted) as exc:
        rig.stop()
        outcome, reason = Outcome.ABORTED, getattr(exc, "message", None) or str(exc)
    except (EstimationError, DriverError) as exc:
        rig.stop()
        outcome, reason = Outcome.FAILED, f"{type(exc).__name__}: {exc}"
        log.warning("inspection of %s failed: %s", reference.site, reason)
    except BaseException:
        rig.stop()          # a bug or an interrupt: never leave the stage moving
        raise
    final_mm, final_deg = _true_error(rig, reference)     # where the rig ended, twin only
    if last_image is not None:
        observer.on_frame("final", Frame(last_image, time.time(), -1))
    try:
        final_positions = rig.axis_positions()
    except DriverError:
        final_positions = {}
    changes, bracket = None, None
    # Every final image gets a map, a failed or diverged run's too (its registration says how
    # far to trust it): without an estimate, the final stage's pose or the images themselves
    # register it (final_changes). Not after an abort: the operator asked to stop.
    mapped = config.change_detection and last_image is not None and outcome is not Outcome.ABORTED
    if mapped and last is None:
        last = _coarse_for_changes(reference, ref_view, last_image, method, config)
    if mapped:
        observer.on_phase("changes", "final image against the reference")
        pts, est_final = (None, None) if last is None else last
        map_image, bracket = last_image, None
        if not observer.should_abort() and records:      # the same view, shorter, where the final image clips
            map_image, bracket = _bracketed(rig, reference.site, last_image, records[-1].axis_positions, config,
                                            observer)
        changes = None if observer.should_abort() else final_changes(reference, map_image, pts, est_final, config,
                                                                     last_final)
        if observer.should_abort():
            # asked during the change map (seconds of compute; nothing moves): the job ends aborted
            outcome, reason, changes = Outcome.ABORTED, "aborted during the change map", None
        elif changes is not None:
            observer.on_changes(reference, last_image, changes)
    result = InspectionResult(
        site=reference.site, method=policy.name, outcome=outcome, reason=reason,
        iterations=sum(1 for r in records if r.commanded is not None),
        afd_px=records[-1].afd_px if records else math.nan, per_iteration=tuple(records),
        final_axis_positions=final_positions, final_image=last_image,
        sim_seconds=rig.elapsed_seconds() - sim0, compute_seconds=compute_s,
        wall_seconds=time.perf_counter() - wall0, started=started,
        final_error_mm=final_mm, final_error_deg=final_deg, hand_eye=policy.hand_eye_report(),
        changes=None if changes is None else {
            **changes.regions_json(), **({} if bracket is None else {"bracket": bracket.to_json()})},
        change_map=None if changes is None else changes.changed)
    observer.on_result(result)
    return result
