"""The dense final stage: once the remaining motion is small, measure the
displacement field between the reference and the current image directly, on light-robust
representations, and turn it into a 6-DoF camera correction with the reference's metric depth
(image-based visual servoing: the interaction matrix of each point, solved as a robust
reprojection fit). Pure computation on the images handed in.

Frames: the result is T_cur_ref, X_cur = R X_ref + t (metres): the remaining motion, i.e. the
camera motion T_cur_new that brings the camera back (estimation/acr_policy.py). Pixels: the
reference points come undistorted, full resolution (as Features.points); the field is returned
in the same coordinates.

Steps: (1) the points' distorted positions in the reference image; (2) per cue
(estimation/light_cues.py, chosen by benchmarks/light_floor.py) the displacement at each point
with its forward-backward check, combined per point by the median of the valid cues, and the
spread between cues kept as a per-point uncertainty; (3) an IRLS Gauss-Newton fit of (r, t)
with Tukey weights on residuals scaled by their MAD (moved shadows, highlights and real changes
are a minority of points that disagree with one rigid motion), the points that disagree
beyond TUKEY_C scales rejected; (4) the covariance of the fit with a spatial jackknife
(estimation/pose_uncertainty.py); (5) the mean image displacement the pose predicts on the
reference surface, its sigma by sampling the covariance, and the light floor the cues stand on
(a shift shared by every measurement that no fit can remove: FinalStageConfig.light_floor_px).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera_model import Intrinsics
from .depth import ReferenceDepth, undistort_points
from .errors import InputError, TooFewFeaturesError, numerical_errors
from .geometry import Pose
from .light_cues import FB_MAX_PX, Cue, measure
from .pose_uncertainty import metric_pose_covariance

# The cues and the floor they stand on, from benchmarks/light_floor.py (twin tune split at
# 1920x1280 and FGCD Db-1..2; figures in benchmarks/LIGHT_FLOOR.md): log-chromaticity of
# linearized colour has the smallest shift shared by a pair under a new light on both; the
# per-point median with the rank transform or normalized intensity was worse on both (those
# move with the shading).
DEFAULT_CUES = (Cue.DIS_CHROMA,)
GREY_CUES = (Cue.DIS_RANK, Cue.DIS_NORMALIZED)       # a mono camera has no chromaticity
# ... nor a surface without colour texture (validation/sandstone_below at 1920: 0 of its 31
# reference points measured by chromaticity): the intensity-like cues then measure, on their
# own, larger floor: rank 0.39 px and normalized intensity 0.07-0.12 px shared on
# tune/barrel_vault under the new light (benchmarks/LIGHT_FLOOR.md), so 0.40 px.
GREY_FLOOR_PX = 0.40
# The shared shift (px at 1920x1280) under a new light that the fit cannot remove, added to every
# bound the stop rule reads (benchmarks/LIGHT_FLOOR.md): the final stage's fitted shared shift on
# the twin's tune pairs was at most 0.04 px at 1920 (n = 4), on FGCD's tune same-pose pairs 0.12 px
# median at ~700 px (n = 20); 0.10 px is 2.5x the twin's worst and FGCD's median in pixels.
LIGHT_FLOOR_PX = 0.10
# Points used (spread over the image by a stride): enough for a 6-DoF fit, few enough for speed.
MAX_POINTS = 4000
# Tukey biweight constant (x the residual's robust scale): 95 % efficiency for Gaussian noise.
TUKEY_C = 4.685
# The robust scale is never taken below this (px): DIS's own sub-pixel noise on the twin.
MIN_SCALE_PX = 0.05
IRLS_ROUNDS = 15
# The first rounds weigh by Cauchy (constant x scale: 95 % efficiency), which reaches the
# majority's motion from a start far from it (the identity) before Tukey rejects the rest.
CAUCHY_ROUNDS = 5
CAUCHY_C = 2.385
# The sampled start: hypotheses of a few points each, scored by the points within a pixel.
SAMPLE_HYPOTHESES = 32
SAMPLE_POINTS = 6
SAMPLE_INLIER_PX = 0.5
MIN_INLIERS = 30
# Above this median measured displacement (px) the field is outside the stage's range: the
# caller uses the coarse estimator. On the relit relief pair of tests/test_final_stage.py
# (640x480) the fitted field's error was 0.03 / 0.03 / 0.004 / 0.004 / 0.004 px at measured
# fields of 4.6 / 8.5 / 13.7 / 20.2 / 26.8 px: DIS's pyramid covers this range.
MAX_FIELD_PX = 24.0
# A fit whose robust residual scale is above this (px) is no measurement: the flow did not
# find the motion (a 50 px field that DIS missed: 11 px). Noisy but consistent fields are left to
# the covariance (the twin at 1920: 0.09-0.14 px on painted sites, 1.44 px on
# validation/grotto_relief's colourless rock under a side light; 1 px refused that one).
MAX_RESIDUAL_PX = 3.0
UNCERTAINTY_SAMPLES = 48


class FinalVerdict(enum.Enum):
    MEASURED = "measured"           # a pose with its uncertainty
    TOO_LARGE = "too_large"         # the field is beyond the final stage's range: measure coarsely
    TOO_FEW = "too_few"             # too few consistent measurements for a pose
    INCONSISTENT = "inconsistent"   # the field does not fit one rigid motion (the flow failed)


@dataclass(frozen=True)
class FinalStageConfig:
    """``cues`` for colour images (``grey_cues`` for mono ones); ``light_floor_px`` the measured
    shared shift under a new light (px at 1920 px width; scaled with the image width)."""

    cues: tuple[Cue, ...] = DEFAULT_CUES
    grey_cues: tuple[Cue, ...] = GREY_CUES
    light_floor_px: float = LIGHT_FLOOR_PX
    grey_floor_px: float = GREY_FLOOR_PX
    max_points: int = MAX_POINTS
    min_inliers: int = MIN_INLIERS
    max_field_px: float = MAX_FIELD_PX
    irls_rounds: int = IRLS_ROUNDS      # 1: one least-squares step, no rejection (tests switch it off)
    fb_max_px: float = FB_MAX_PX        # the cues' forward-backward check (inf: off)


@dataclass(frozen=True)
class FinalStageResult:
    """The measured field and the pose it gives.

    ``pts_ref`` (M,2) undistorted reference pixels measured, ``displacement`` (M,2) their measured
    displacement (cur - ref, undistorted px; nan where no cue was valid), ``point_sigma_px`` (M,)
    the spread between cues (nan: one cue), ``inliers`` (M,) the points the robust fit kept;
    ``T_cur_ref`` the remaining motion (X_cur = R X_ref + t, metres) with ``covariance`` (6,6) of
    (Rodrigues r, t); ``displacement_px`` the mean image displacement T_cur_ref predicts on the
    reference points, ``displacement_sigma_px`` its sigma from the covariance,
    ``measured_px`` the median length of the measured field, ``residual_px`` the fit's robust
    residual scale, ``floor_px`` the light floor; ``verdict`` and ``reason``."""

    verdict: FinalVerdict
    reason: str
    T_cur_ref: Pose = field(default_factory=Pose.identity)
    covariance: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan))
    pts_ref: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    displacement: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point_sigma_px: np.ndarray = field(default_factory=lambda: np.zeros(0))
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    displacement_px: float = math.nan
    displacement_sigma_px: float = math.nan
    measured_px: float = math.nan
    residual_px: float = math.nan
    floor_px: float = math.nan
    cues: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        return self.verdict is FinalVerdict.MEASURED

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    def bound_px(self, sigmas: float) -> float:
        """Upper bound of the true remaining image displacement: the estimate, ``sigmas`` of its
        covariance and the light floor."""
        return self.displacement_px + sigmas * self.displacement_sigma_px + self.floor_px


def _distort(pts: np.ndarray, intr: Intrinsics) -> np.ndarray:
    if not intr.has_distortion:
        return pts
    rays = np.c_[pts, np.ones(len(pts))] @ intr.K_inv.T
    uv, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.K, intr.dist)
    return uv.reshape(-1, 2)


def _select(depth: ReferenceDepth, intr: Intrinsics, max_points: int) -> np.ndarray:
    """Indices of usable points (finite positive depth, inside the image), at most max_points
    spread evenly by a stride over them."""
    p, d = depth.pts, depth.depth
    ok = np.isfinite(d) & (d > 0) & np.isfinite(p).all(axis=1)
    ok &= (p[:, 0] >= 0) & (p[:, 0] <= intr.width - 1) & (p[:, 1] >= 0) & (p[:, 1] <= intr.height - 1)
    idx = np.flatnonzero(ok)
    if len(idx) > max_points:
        idx = idx[np.linspace(0, len(idx) - 1, max_points).astype(int)]
    return idx


def combine(measurements: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Per point: the component-wise median of the valid cues' displacements (nan where none is
    valid) and the cues' spread (RMS distance to that median; nan with one valid cue)."""
    stack = np.stack([np.where(v[:, None], d, np.nan) for d, v in measurements])
    with np.errstate(all="ignore"), _quiet():
        med = np.nanmedian(stack, axis=0)
        n = np.sum(np.isfinite(stack[..., 0]), axis=0)
        spread = np.sqrt(np.nanmean(np.sum((stack - med) ** 2, axis=2), axis=0))
    spread[n < 2] = np.nan
    return med, spread


class _quiet:
    """numpy's 'All-NaN slice' RuntimeWarning is the expected case for points no cue measured."""

    def __enter__(self):
        import warnings
        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


def _project(X: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Xc = X @ R.T + t
    x = Xc @ K.T
    return x[:, :2] / x[:, 2:3], Xc


@numerical_errors("final stage fit")
def robust_pose_fit(X: np.ndarray, q: np.ndarray, K: np.ndarray, w_prior: np.ndarray | None = None,
                    R0: np.ndarray | None = None, t0: np.ndarray | None = None,
                    rounds: int = IRLS_ROUNDS) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Robust T_cur_ref = (R, t) (X_cur = R X_ref + t) from reference points X (N,3, metres, the
    reference camera frame) and their measured current pixels q (N,2, undistorted): Gauss-Newton
    on the reprojection error (the rows of each point's interaction matrix) with Tukey weights on
    residuals over their robust scale, re-weighted each round. ``w_prior`` (N,) weights (e.g. the
    inverse variance of the cue spread). Returns (R, t, inlier mask, robust scale px)."""
    K = np.asarray(K, dtype=np.float64)
    R = np.eye(3) if R0 is None else np.asarray(R0, dtype=np.float64)
    t = np.zeros(3) if t0 is None else np.asarray(t0, dtype=np.float64).reshape(3)
    wp = np.ones(len(X)) if w_prior is None else np.asarray(w_prior, dtype=np.float64)
    if rounds > 1:
        R, t = _sampled_start(X, q, K, wp, R, t)
    scale = math.inf
    w = wp.copy()
    for it in range(rounds):
        proj, Xc = _project(X, R, t, K)
        res = proj - q
        r = np.linalg.norm(res, axis=1)
        good = w > 0
        scale = max(1.4826 * float(np.median(r[good])) if good.any() else math.inf, MIN_SCALE_PX)
        if it < CAUCHY_ROUNDS:      # a wide basin first: Cauchy weights never drop a point outright
            w = wp / (1.0 + (r / (CAUCHY_C * scale)) ** 2)
        else:
            u = r / (TUKEY_C * scale)
            w = np.where(u < 1, (1 - u ** 2) ** 2, 0.0) * wp
        if int(np.count_nonzero(w)) < 6:
            raise TooFewFeaturesError(f"final stage: {int(np.count_nonzero(w))} points agree with one motion")
        R, t, step = _gauss_newton_step(X, q, K, w, R, t)
        if step < 1e-9 and it > CAUCHY_ROUNDS:
            break
    proj, _ = _project(X, R, t, K)
    r = np.linalg.norm(proj - q, axis=1)
    return R, t, (r < TUKEY_C * scale) & (wp > 0), scale


def _gauss_newton_step(X: np.ndarray, q: np.ndarray, K: np.ndarray, w: np.ndarray, R: np.ndarray,
                       t: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """One weighted Gauss-Newton step of the reprojection error; returns (R, t, step length)."""
    fx, fy = K[0, 0], K[1, 1]
    proj, Xc = _project(X, R, t, K)
    res = proj - q
    Z = Xc[:, 2]
    # the interaction matrix: d(pixel)/d(v, omega) for X_cur -> X_cur + omega x X_cur + v
    x, y = Xc[:, 0] / Z, Xc[:, 1] / Z
    J = np.zeros((len(X), 2, 6))
    J[:, 0, 0], J[:, 0, 2] = fx / Z, -fx * x / Z
    J[:, 1, 1], J[:, 1, 2] = fy / Z, -fy * y / Z
    J[:, 0, 3], J[:, 0, 4], J[:, 0, 5] = -fx * x * y, fx * (1 + x * x), -fx * y
    J[:, 1, 3], J[:, 1, 4], J[:, 1, 5] = -fy * (1 + y * y), fy * x * y, fy * x
    A = np.einsum("n,nki,nkj->ij", w, J, J)
    b = np.einsum("n,nki,nk->i", w, J, res)
    delta = -np.linalg.solve(A + 1e-9 * np.trace(A) * np.eye(6), b)
    v, om = delta[:3], delta[3:]
    dR = cv2.Rodrigues(om.reshape(3, 1))[0]
    return dR @ R, dR @ t + v, float(np.linalg.norm(delta))


def _sampled_start(X: np.ndarray, q: np.ndarray, K: np.ndarray, wp: np.ndarray, R: np.ndarray,
                   t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The start of the IRLS: the given pose or, if one explains more points within
    SAMPLE_INLIER_PX, a pose fitted to a small random sample (RANSAC-like; a moved region of a
    third of the image drags a least-squares start out of the majority's basin)."""
    rng = np.random.default_rng(0)
    cand = np.flatnonzero(wp > 0)
    if len(cand) < 3 * SAMPLE_POINTS:
        return R, t

    def support(Rh, th):
        proj, _ = _project(X[cand], Rh, th, K)
        return int(np.sum(np.linalg.norm(proj - q[cand], axis=1) < SAMPLE_INLIER_PX))

    best, best_n = (R, t), support(R, t)
    for _ in range(SAMPLE_HYPOTHESES):
        s = rng.choice(cand, SAMPLE_POINTS, replace=False)
        Rh, th = R, t
        for _ in range(3):
            Rh, th, _ = _gauss_newton_step(X[s], q[s], K, np.ones(len(s)), Rh, th)
        n = support(Rh, th)
        if n > best_n:
            best, best_n = (Rh, th), n
    return best


def predicted_displacement_px(X: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> float:
    """Mean image shift (px) of reference points X (reference frame, metres) under T_cur_ref = (R, t)."""
    a, _ = _project(X, np.eye(3), np.zeros(3), K)
    b, _ = _project(X, R, t, K)
    return float(np.mean(np.linalg.norm(b - a, axis=1)))


def run_final_stage(image_ref: np.ndarray, image_cur: np.ndarray, intrinsics: Intrinsics,
                    depth: ReferenceDepth, config: FinalStageConfig = FinalStageConfig(),
                    prior: Pose | None = None) -> FinalStageResult:
    """Measure the displacement field ref -> cur at ``depth``'s points and fit T_cur_ref (see the
    module docstring). ``prior``: a T_cur_ref to start the fit from (default identity). Never
    raises for data that gives no pose: the verdict says why (TOO_LARGE, TOO_FEW); InputError
    for images of different size or not matching the intrinsics."""
    if image_ref.shape != image_cur.shape:
        raise InputError(f"final stage: images differ in size ({image_ref.shape[:2]} vs {image_cur.shape[:2]})")
    if image_ref.shape[:2] != (intrinsics.height, intrinsics.width):
        raise InputError(f"final stage: images are {image_ref.shape[1]}x{image_ref.shape[0]}, intrinsics "
                         f"{intrinsics.width}x{intrinsics.height}")
    colour = image_ref.ndim == 3 and image_ref.shape[2] == 3
    cues = config.cues if colour else config.grey_cues
    floor = (config.light_floor_px if colour else config.grey_floor_px) * intrinsics.width / 1920.0
    idx = _select(depth, intrinsics, config.max_points)
    if len(idx) < config.min_inliers:
        return FinalStageResult(FinalVerdict.TOO_FEW, f"{len(idx)} reference points with depth, need {config.min_inliers}",
                                floor_px=floor)
    pts_und = depth.pts[idx]
    D = depth.depth[idx]
    pts_dist = _distort(pts_und, intrinsics)
    with numerical_errors("final stage cues"):
        ms = [measure(c, image_ref, image_cur, pts_dist, config.fb_max_px) for c in cues]
        d_dist, spread = combine([(m.displacement, m.valid) for m in ms])
        have = np.isfinite(d_dist).all(axis=1)
        if colour and int(have.sum()) < config.min_inliers and cues != config.grey_cues:
            cues = config.grey_cues            # no colour texture: the intensity cues, their floor
            floor = config.grey_floor_px * intrinsics.width / 1920.0
            ms = [measure(c, image_ref, image_cur, pts_dist, config.fb_max_px) for c in cues]
            d_dist, spread = combine([(m.displacement, m.valid) for m in ms])
            have = np.isfinite(d_dist).all(axis=1)
    disp = np.full_like(d_dist, np.nan)
    if have.any():
        disp[have] = undistort_points(pts_dist[have] + d_dist[have], intrinsics) - pts_und[have]
    measured = float(np.median(np.linalg.norm(disp[have], axis=1))) if have.any() else math.nan
    common = dict(pts_ref=pts_und, displacement=disp, point_sigma_px=spread, measured_px=measured, floor_px=floor,
                  cues=tuple(c.value for c in cues))
    if int(have.sum()) < config.min_inliers:
        return FinalStageResult(FinalVerdict.TOO_FEW, f"{int(have.sum())} points measured by the cues, "
                                f"need {config.min_inliers}", **common)
    if measured > config.max_field_px:
        return FinalStageResult(FinalVerdict.TOO_LARGE, f"measured field {measured:.1f} px beyond the final stage's "
                                f"{config.max_field_px:.0f} px", **common)
    K = intrinsics.K
    X = np.c_[pts_und, np.ones(len(pts_und))] @ intrinsics.K_inv.T * D[:, None]
    # cue disagreement as a prior weight: a point where the cues disagree by more than the
    # fit's noise is down-weighted (moved shadows move intensity-like cues, not chromaticity)
    sp = np.where(np.isfinite(spread), spread, 0.0)
    w_prior = np.where(have, 1.0 / (1.0 + (sp / 0.25) ** 2), 0.0)
    q = np.where(have[:, None], pts_und + np.nan_to_num(disp), pts_und)
    R0, t0 = (None, None) if prior is None else (prior.R, prior.t)
    try:
        R, t, inl, scale = robust_pose_fit(X, q, K, w_prior, R0, t0, rounds=config.irls_rounds)
        cov = metric_pose_covariance(pts_und[inl], q[inl], K, D[inl], R, t,
                                     inlier_px=max(TUKEY_C * scale, 4 * MIN_SCALE_PX))
    except TooFewFeaturesError as exc:
        return FinalStageResult(FinalVerdict.TOO_FEW, str(exc), **common)
    if int(inl.sum()) < config.min_inliers:
        return FinalStageResult(FinalVerdict.TOO_FEW, f"{int(inl.sum())} points agree with one motion, "
                                f"need {config.min_inliers}", inliers=inl, **common)
    if scale > MAX_RESIDUAL_PX:
        return FinalStageResult(FinalVerdict.INCONSISTENT, f"the field fits no rigid motion (residual {scale:.2f} px "
                                f"above {MAX_RESIDUAL_PX:g})", inliers=inl, **common)
    d = predicted_displacement_px(X, R, t, K)
    ds = [predicted_displacement_px(X, Rs, ts, K) for Rs, ts in cov.samples(R, t, UNCERTAINTY_SAMPLES, seed=0)]
    sd = float(np.sqrt(np.mean((np.asarray(ds) - d) ** 2)))
    return FinalStageResult(FinalVerdict.MEASURED, f"{int(inl.sum())} of {int(have.sum())} points agree "
                            f"(residual {scale:.3f} px); cues {', '.join(common['cues'])}",
                            T_cur_ref=Pose(R, t), covariance=cov.cov, inliers=inl, displacement_px=d,
                            displacement_sigma_px=sd, residual_px=scale, **common)
