"""Illumination-invariant relative pose (i2PE, paper section 3.4) and the method dispatcher.

Frames: ``estimate_pose`` returns T_cur_ref (X_cur = R_cur_ref X_ref + t_cur_ref) with unit t, or
t = 0 for a pure rotation (a converged rig). Pixel coordinates are undistorted full-resolution
pixels (``Features.points``); plane labels are looked up with the distorted ``keypoints``.

i2PE: SIFT matches ref <-> cur; plane regions in both images (precomputed ``View.planes``, the
two-view source when both views carry an aux image, else the fallback clustering of the matches);
plane pairs by graph matching; per pair a USAC MAGSAC++ homography on the pair's matches only,
all its decompositions, and a selection by rotation consensus across planes; fusion weighted by
inliers x spread with outlier planes rejected (estimation/fusion.py). Then what docs/METHOD.md found
the accuracy is lost to (too few correct matches under a new light): guided matching inside each
plane with its homography as the prior multiplies the matches, and one (R, t) is refined jointly
over all planes with their normals, pure rotation competing with translation.

When the matches support no homography at all (strong side light: ~2% correct matches on the
FGCD pairs), a coarse pure rotation from loosely matched features (2-point RANSAC) seeds guided
matching over the whole image, and the plane path runs on those matches.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from .baselines import deh, five_point
from .camera_model import Intrinsics
from .errors import EstimationError, InputError, numerical_errors, TooFewFeaturesError
from .geometry import direction_error_deg, rotation_error_deg
from .features import FeatureConfig, MatchConfig, extract_features, match_features, match_features_guided
from .fusion import (HUBER_PX_AT_1920, SPREAD_GRID, PlaneCorrespondences, Seed, assign_to_planes, find_plane,
                     fuse_plane_poses, m_linear, plane_transfer_errors, rank_seeds, refine_joint,
                     rotation_consensus, spread)
from .homography_pose import (decompose_homography, fit_homography, normal_from_aux, normalise_points,
                              rotation_ransac, select_hypothesis, transfer_error_px)
from .plane_matching import PlaneMatchConfig, match_planes
from .planes import PlaneConfig, make_plane_source, segment_pair
from .settings import POSE_METHODS
from .types import Matches, PlanePose, PlaneSegmentation, RelativePose, View

log = logging.getLogger(__name__)

METHODS = POSE_METHODS


@dataclass(frozen=True)
class PoseConfig:
    """Parameters of ``estimate_pose``, taken as given (the bounds of the user-facing ones are the
    config schema's, daemon/config_schema.py [estimation.pose]); thresholds are in pixels of a
    1920 px wide image and scale with the image (SIFT runs at 1920 px: its keypoint noise is ~0.3
    of those pixels).

    ``match``: ref <-> cur matching (Lowe 0.8 + mutual: a looser ratio than the baseline's 0.7
    because plane restriction and the robust fit remove what it lets through).
    ``plane_source``: "auto" (precomputed labels, else two-view with aux images, else fallback),
    or a PlaneConfig source name. ``homography_px_at_1920``: MAGSAC++'s maximum threshold (3 px:
    lighting-shifted SIFT keypoints reach 2 px). ``guided_radius_px_at_1920`` and
    ``guided_ratio``: guided matching's search radius around the plane homography's prediction
    and its (looser) ratio, docs/METHOD.md "coarse pose first, then guided matching".
    ``guided_rounds``: guided-matching + refit rounds (the second starts from the joint model).
    ``final_inlier_px_at_1920``: a correspondence is an inlier of the final model within this.
    Coarse path (when the matches support no homography): ``coarse_ratio`` (loose Lowe ratio:
    FGCD side light leaves ~2% correct matches at 0.95, measured), 2-point rotation RANSAC with
    ``coarse_rotation_px_at_1920`` (rotation-only model error from parallax near convergence),
    at least ``coarse_min_inliers`` (8: random 2-point consensus at 1.5% inliers stays < 4), then
    guided matching within ``coarse_radius_px_at_1920`` of K R K^-1's prediction.
    ``reassign_rounds``: after the guided rounds, rounds of reassigning every correspondence
    (the planes' and the ref <-> cur matches) to the plane that predicts it best under the joint
    model, seeking new planes among those none explains (at most ``max_new_planes``), and refining
    the joint model again: regions that straddle two surfaces or miss one stop limiting it.
    A correspondence joins a plane within ``reassign_px_at_1920``.
    ``retry_normalise``: when even the coarse path finds no model, SIFT is re-run on both images
    with this photometric normalisation ("none" = refuse at once).
    ``seed_keep``: the seeds (every visible decomposition of every plane, 20-30 at 9 planes) are
    screened by a short refinement and only this many ranked in full (estimation/fusion.py
    rank_seeds, SEED_SCREEN_NFEV; 0 = all).
    """

    match: MatchConfig = MatchConfig(ratio=0.8, mutual=True)
    planes: PlaneConfig = field(default_factory=lambda: PlaneConfig(source="fallback"))
    plane_match: PlaneMatchConfig = PlaneMatchConfig()
    plane_source: str = "auto"
    homography_px_at_1920: float = 3.0
    min_plane_inliers: int = 15
    guided_rounds: int = 2
    guided_radius_px_at_1920: float = 4.0
    guided_ratio: float = 0.9
    final_inlier_px_at_1920: float = 2.0
    joint_refinement: bool = True
    reassign_rounds: int = 2
    reassign_px_at_1920: float = 3.0
    max_new_planes: int = 6
    retry_normalise: str = "local"
    coarse_ratio: float = 0.95
    coarse_rotation_px_at_1920: float = 6.0
    coarse_min_inliers: int = 8
    coarse_radius_px_at_1920: float = 12.0
    seed_keep: int = 6

    def __post_init__(self) -> None:
        # not in the config (the schema bounds the rest): callers pass constants
        assert self.reassign_rounds >= 0 and self.seed_keep >= 0, "pose: reassign_rounds and seed_keep >= 0"


@dataclass(frozen=True)
class PosePrior:
    """Where the reference keypoints are expected in the current image, from a first estimate
    (the previous iteration's pose and the motion commanded since): guided matching searches
    within ``radius_px`` of the prediction with the looser ``PoseConfig.guided_ratio``.

    ``H_cur_ref``: 3x3 homography on undistorted full-resolution pixels, reference -> current
    (``PosePrior.from_pose`` builds it from T_cur_ref and the scene's distance). ``radius_px``:
    full-resolution pixels, the error the prediction is allowed (parallax off the plane plus the
    motion's error)."""

    H_cur_ref: np.ndarray
    radius_px: float

    def __post_init__(self) -> None:
        H = np.asarray(self.H_cur_ref, np.float64)
        if H.shape != (3, 3) or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
            raise InputError(f"pose prior: H_cur_ref must be a finite invertible 3x3 matrix, got shape {H.shape}")
        if not 0.0 < self.radius_px < PRIOR_MAX_RADIUS_PX:
            raise InputError(f"pose prior: radius_px must be in (0, {PRIOR_MAX_RADIUS_PX:g}), got {self.radius_px}")

    @staticmethod
    def from_pose(R_cur_ref: np.ndarray, t_cur_ref_m: np.ndarray, distance_m: float, K: np.ndarray,
                  radius_px: float) -> "PosePrior":
        """The prediction of a predicted T_cur_ref (X_cur = R X_ref + t, t in metres) for a
        fronto-parallel surface ``distance_m`` in front of the reference camera:
        H = K (R + t n^T / d) K^-1 with n = (0, 0, 1) in the reference frame."""
        if not distance_m > 0:
            raise InputError(f"pose prior: distance_m must be > 0, got {distance_m}")
        G = np.asarray(R_cur_ref, np.float64) + np.outer(np.asarray(t_cur_ref_m, np.float64).reshape(3),
                                                          [0.0, 0.0, 1.0 / distance_m])
        H = K @ G @ np.linalg.inv(K)
        return PosePrior(H / H[2, 2], float(radius_px))


# A prior's search radius above this (full-res px) is no prior: plain matching covers it.
PRIOR_MAX_RADIUS_PX = 500.0
# The prior's guided matches stand alone (no exhaustive matching) when they are at least this
# many and this fraction of the smaller feature set (a right prior on a textured pair finds
# 40-75 % of the features, tests/test_i2pe.py and benchmarks/pose_accuracy.py "+prior").
PRIOR_ENOUGH_MATCHES = 200
PRIOR_ENOUGH_FRACTION = 0.15


def _check_view(view: View, intr: Intrinsics, name: str) -> None:
    h, w = view.image.shape[:2]
    if (w, h) != (intr.width, intr.height):
        raise InputError(f"{name} image: size {w}x{h} does not match intrinsics {intr.width}x{intr.height}")
    f = view.features
    if (f.image_width, f.image_height) != (w, h):
        raise InputError(f"{name} features: extracted from a {f.image_width}x{f.image_height} image, view is {w}x{h}")


@numerical_errors("pose")
def estimate_pose(ref: View, cur: View, intrinsics: Intrinsics, method: str = "i2pe",
                  config: PoseConfig = PoseConfig(), prior: PosePrior | None = None) -> RelativePose:
    """Relative pose T_cur_ref between two views (X_cur = R X_ref + t, t unit or zeros).

    ``method``: "i2pe" (this module), "5pt" or "deh" (estimation/baselines.py). ``prior``
    (i2pe only): a predicted T_cur_ref as a PosePrior; the matches are guided by it, and the
    exhaustive matching runs only when they are few (PRIOR_ENOUGH_MATCHES), its matches added.
    """
    if method not in METHODS:
        raise InputError(f"pose: unknown method '{method}' (known: {', '.join(METHODS)})")
    _check_view(ref, intrinsics, "ref")
    _check_view(cur, intrinsics, "cur")
    if method == "5pt":
        return five_point(ref.features, cur.features, intrinsics)
    if method == "deh":
        return deh(ref.features, cur.features, intrinsics)
    return _i2pe(ref, cur, intrinsics, config, prior)


def _segmentations(ref: View, cur: View, intr: Intrinsics, m: Matches,
                   config: PoseConfig) -> tuple[PlaneSegmentation, PlaneSegmentation]:
    source = config.plane_source
    if source == "auto":
        if ref.planes is not None and cur.planes is not None:
            return ref.planes, cur.planes
        source = "two-view" if (ref.aux is not None or ref.planes is not None) and \
            (cur.aux is not None or cur.planes is not None) else "fallback"
    if source == "fallback":
        seg_ref, seg_cur, _ = segment_pair(ref, cur, m, intr, _with_source(config.planes, "fallback"))
        return seg_ref, seg_cur
    src = make_plane_source(_with_source(config.planes, source))
    seg_ref = ref.planes if ref.planes is not None else src.segment(ref, intr)
    seg_cur = cur.planes if cur.planes is not None else src.segment(cur, intr)
    return seg_ref, seg_cur


def _with_source(pc: PlaneConfig, source: str) -> PlaneConfig:
    from dataclasses import replace
    return pc if pc.source == source else replace(pc, source=source)


def _region_cells(seg: PlaneSegmentation) -> np.ndarray:
    """(max label + 1, G, G) bool: the SPREAD_GRID cells each label's region touches, all labels
    in one pass over the label image (one pass per plane cost 0.15 s at 12 planes, 1920 px)."""
    h, w = seg.labels.shape
    cy = np.minimum(np.arange(h) * SPREAD_GRID // h, SPREAD_GRID - 1)
    cx = np.minimum(np.arange(w) * SPREAD_GRID // w, SPREAD_GRID - 1)
    cell = (cy[:, None] * SPREAD_GRID + cx[None, :]).astype(np.int64)
    n_lab = int(seg.labels.max()) + 1 if seg.labels.size else 1
    lab = np.maximum(seg.labels.astype(np.int64), 0)
    hits = np.bincount((lab * SPREAD_GRID ** 2 + cell).ravel(), minlength=n_lab * SPREAD_GRID ** 2)
    return (hits > 0).reshape(n_lab, SPREAD_GRID, SPREAD_GRID)


@dataclass
class _Plane:
    ref_plane: int
    cur_plane: int
    ia: np.ndarray            # candidate ref feature indices inside the ref plane
    ib: np.ndarray            # candidate cur feature indices inside the cur plane
    idx_ref: np.ndarray       # current correspondences (global feature indices)
    idx_cur: np.ndarray
    H: np.ndarray | None = None
    inl: np.ndarray | None = None
    hyps: list = field(default_factory=list)
    cells: np.ndarray | None = None
    seg_ref: PlaneSegmentation | None = None
    prior_normal: np.ndarray | None = None      # from the ref aux pair, ref frame


def _i2pe(ref: View, cur: View, intr: Intrinsics, config: PoseConfig, prior: PosePrior | None = None) -> RelativePose:
    try:
        return _i2pe_features(ref, cur, intr, config, prior)
    except TooFewFeaturesError as exc:
        if config.retry_normalise == "none":
            raise
        first = str(exc)
    # Too few correct matches for any model (FGCD light 1 vs 3: ~7 matches fit a rotation):
    # local normalisation before SIFT finds more of them (benchmarks/pose_accuracy.py: FGCD
    # failures 2 of 30 -> 0). Only here, because as a default it cost accuracy elsewhere (the
    # twin's side light, tests/test_i2pe.py's lit pair). The aux view is dropped (its features
    # are not normalised); inliers are mapped back to the caller's keypoints.
    t0 = time.perf_counter()
    fcfg = FeatureConfig(normalise=config.retry_normalise)
    ref2 = View(ref.image, extract_features(ref.image, intr, fcfg), planes=ref.planes)
    cur2 = View(cur.image, extract_features(cur.image, intr, fcfg), planes=cur.planes)
    pose = _i2pe_features(ref2, cur2, intr, config, prior)
    ir = _nearest_keypoint(ref.features.keypoints, ref2.features.keypoints[pose.inlier_ref_idx])
    ic = _nearest_keypoint(cur.features.keypoints, cur2.features.keypoints[pose.inlier_cur_idx])
    ok = (ir >= 0) & (ic >= 0)
    diag = dict(pose.diagnostics, renormalised=f"{config.retry_normalise} features after: {first}",
                renormalised_inliers_kept=f"{int(ok.sum())} of {ok.size}")
    return replace(pose, seconds=pose.seconds + time.perf_counter() - t0, inlier_ref_idx=ir[ok],
                   inlier_cur_idx=ic[ok], diagnostics=diag)


def merge_matches(first: Matches, second: Matches) -> Matches:
    """Union of two match sets, one match per feature on either side; ``first`` wins conflicts
    (the prior's guided matches over plain ones that contradict them)."""
    a = np.r_[first.idx_a, second.idx_a]
    b = np.r_[first.idx_b, second.idx_b]
    d = np.r_[first.distance, second.distance]
    _, ua = np.unique(a, return_index=True)            # first occurrence: ``first`` comes first
    keep = np.zeros(a.size, bool)
    keep[ua] = True
    sel = np.flatnonzero(keep)
    _, ub = np.unique(b[sel], return_index=True)
    sel = np.sort(sel[ub])
    return Matches(a[sel], b[sel], d[sel])


# A renormalised keypoint is the caller's keypoint when within this many full-res pixels.
RENORMALISED_KEYPOINT_PX = 1.0


def _nearest_keypoint(keypoints: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index of the nearest keypoint within RENORMALISED_KEYPOINT_PX, -1 if none."""
    if len(keypoints) == 0 or len(query) == 0:
        return np.full(len(query), -1, np.int64)
    d, idx = cKDTree(keypoints).query(query, distance_upper_bound=RENORMALISED_KEYPOINT_PX)
    return np.where(np.isfinite(d), idx, -1).astype(np.int64)


def _i2pe_features(ref: View, cur: View, intr: Intrinsics, config: PoseConfig,
                   prior: PosePrior | None = None) -> RelativePose:
    t_start = time.perf_counter()
    side = max(intr.width, intr.height) / 1920.0
    fr, fc = ref.features, cur.features
    diag: dict = {}
    if prior is None:
        m = match_features(fr, fc, config.match)
    else:
        m = match_features_guided(fr, fc, prior.H_cur_ref, prior.radius_px,
                                  MatchConfig(ratio=config.guided_ratio, mutual=True))
        diag["prior_guided_matches"] = len(m)
        # The exhaustive matching (the costliest step of a 1920 pose after the seeds) only when
        # the prior finds few: a wrong prior (measured: 40 px off finds 3 % of what the right
        # one does) or a starved image, where the plain matches add what the window missed.
        if len(m) < max(PRIOR_ENOUGH_MATCHES, PRIOR_ENOUGH_FRACTION * min(len(fr), len(fc))):
            plain = match_features(fr, fc, config.match)
            diag["plain_matches"] = len(plain)
            m = merge_matches(m, plain)
    thr = config.homography_px_at_1920 * side
    try:
        if len(m) < config.min_plane_inliers:
            raise TooFewFeaturesError(f"{len(m)} SIFT matches between ref and cur, need >= {config.min_plane_inliers}")
        planes = _planes(ref, cur, intr, m, config, thr, diag)
    except TooFewFeaturesError as exc:
        # Too few correct matches for homographies (strong side light): a coarse pure rotation
        # from loosely matched features, then guided matching around its prediction.
        diag["coarse_rotation"] = f"standard path failed ({exc})"
        m = _coarse_rotation_matches(fr, fc, intr, config, side, diag)
        planes = _planes(ref, cur, intr, m, config, thr, diag)

    # Seeds: every visible decomposition of every plane, ranked by a short joint refinement.
    seeds = _dedupe([Seed(h.R_cur_ref, _unit(h.t_over_d), f"plane {p.ref_plane}") for p in planes for h in p.hyps if h.visible])
    f_px, huber = float(intr.K[0, 0]), max(1.0, HUBER_PX_AT_1920 * side)
    corr0 = [_corr(p, fr, fc, intr, np.zeros(3)) for p in planes]
    ranking = rank_seeds(seeds, corr0, f_px, huber, keep=config.seed_keep) if seeds else None
    consensus = ranking.refined[ranking.best].R_cur_ref if ranking else None
    plane_poses = _select_and_fuse(planes, fr, fc, intr, diag, consensus)
    fused = fuse_plane_poses(plane_poses, consensus)
    keep = [i for i, pp in enumerate(fused.planes) if pp.weight > 0]
    if ranking is not None and not fused.consensus_used:
        diag["seed_rejected"] = "the best seed agrees with no plane; starting from the fused planes"
        ranking = None
    if ranking is not None:
        best = ranking.refined[ranking.best]
        R, t = best.R_cur_ref, best.t_cur_ref
        diag["seed"] = seeds[ranking.best].origin
    else:
        R, t = fused.R_cur_ref, fused.t_cur_ref
    active = [planes[i] for i in keep]
    ms = [m_linear(R, t, _corr(p, fr, fc, intr, np.zeros(3))) for p in active]
    pure = not np.any(t)
    joint = None
    for rnd in range(config.guided_rounds + 1):
        if rnd > 0:
            for k, p in enumerate(active):
                G = R + np.outer(t, ms[k])
                H = intr.K @ G @ np.linalg.inv(intr.K)
                _guided(p, fr, fc, H / H[2, 2], config, side, intr, thr)
        if not config.joint_refinement:
            break
        corr = [_corr(p, fr, fc, intr, ms[k]) for k, p in enumerate(active)]
        joint = refine_joint(R, t, corr, f_px, huber)
        R, t, ms, pure = joint.R_cur_ref, joint.t_cur_ref, list(joint.m), joint.pure_rotation
    if joint is not None and not pure and config.reassign_rounds > 0:
        reassigned = _reassign(active, m, R, t, ms, fr, fc, intr, config, side, f_px, huber, diag)
        if reassigned is not None:
            active, ms, joint = reassigned
            R, t, pure = joint.R_cur_ref, joint.t_cur_ref, joint.pure_rotation
    if joint is not None:
        diag.update(joint_rms_px=joint.rms_px, rms_rotation_px=joint.rms_rotation_px, rms_full_px=joint.rms_full_px,
                    translation_delta_chi2=joint.delta_chi2,
                    translation_threshold_chi2=joint.threshold_chi2)
    # Final inliers under the returned model, keypoint identities kept for the scale estimate.
    fin = config.final_inlier_px_at_1920 * side
    keep_r, keep_c = [], []
    for k, p in enumerate(active):
        G = R + np.outer(t, ms[k])
        H = intr.K @ G @ np.linalg.inv(intr.K)
        e = transfer_error_px(H, fr.points[p.idx_ref], fc.points[p.idx_cur])
        ok = e < fin
        keep_r.append(p.idx_ref[ok])
        keep_c.append(p.idx_cur[ok])
    ir = np.concatenate(keep_r) if keep_r else np.zeros(0, np.int64)
    ic = np.concatenate(keep_c) if keep_c else np.zeros(0, np.int64)
    return RelativePose(R, t if not pure else np.zeros(3), "i2pe", len(m), len(active),
                        time.perf_counter() - t_start, ir.astype(np.int64), ic.astype(np.int64),
                        pure_rotation=bool(pure), per_plane=fused.planes, diagnostics=diag)


def _planes(ref: View, cur: View, intr: Intrinsics, m: Matches, config: PoseConfig, thr: float,
            diag: dict) -> list["_Plane"]:
    """Plane pairs with a fitted homography and its decompositions (whole image if none)."""
    fr, fc = ref.features, cur.features
    seg_ref, seg_cur = _segmentations(ref, cur, intr, m, config)
    pm = match_planes(seg_ref, seg_cur, fr, fc, m, config.plane_match)
    lab_ref_all = seg_ref.label_of(fr.keypoints)
    lab_cur_all = seg_cur.label_of(fc.keypoints)
    lr, lc = lab_ref_all[m.idx_a], lab_cur_all[m.idx_b]
    diag.update(plane_matching_refused=list(pm.refused), plane_source=seg_ref.source)
    planes: list[_Plane] = []
    cells = _region_cells(seg_ref)
    for pair in pm.pairs:
        sel = (lr == pair.ref_plane) & (lc == pair.cur_plane)
        p = _Plane(pair.ref_plane, pair.cur_plane, np.flatnonzero(lab_ref_all == pair.ref_plane),
                   np.flatnonzero(lab_cur_all == pair.cur_plane), m.idx_a[sel], m.idx_b[sel])
        if not _fit(p, fr, fc, intr, thr, config):
            diag.setdefault("planes_skipped", []).append(f"plane {pair.ref_plane}->{pair.cur_plane}: too few inliers")
            continue
        p.cells = cells[pair.ref_plane] if 0 < pair.ref_plane < cells.shape[0] else \
            np.zeros((SPREAD_GRID, SPREAD_GRID), bool)
        p.seg_ref = seg_ref
        planes.append(p)
    _aux_normals(ref, intr, planes, lab_ref_all, thr, config, diag)
    if not planes:
        # No plane pair supports a homography: the whole image as one region (De-H-like).
        p = _Plane(0, 0, np.arange(len(fr)), np.arange(len(fc)), m.idx_a, m.idx_b)
        if not _fit(p, fr, fc, intr, thr, config):
            raise TooFewFeaturesError(f"i2pe: no plane and no single homography with >= {config.min_plane_inliers} inliers")
        planes.append(p)
        diag["whole_image_fallback"] = True
    return planes


def _aux_normals(ref: View, intr: Intrinsics, planes: list, lab_ref_all: np.ndarray, thr: float,
                 config: PoseConfig, diag: dict) -> None:
    """Each plane's normal from the ref <-> aux homography when the aux baseline is known."""
    if ref.aux is None or ref.aux_baseline is None or not planes:
        return
    m = match_features(ref.features, ref.aux.features, config.match)
    lab = lab_ref_all[m.idx_a]
    n_found = 0
    for p in planes:
        sel = lab == p.ref_plane
        if sel.sum() < config.min_plane_inliers:
            continue
        try:
            f = fit_homography(ref.features.points[m.idx_a[sel]], ref.aux.features.points[m.idx_b[sel]], thr)
        except EstimationError:
            continue
        p.prior_normal = normal_from_aux(f.H_cur_ref, intr.K, ref.aux_baseline)
        n_found += p.prior_normal is not None
    diag["aux_normals"] = n_found


def _coarse_rotation_matches(fr, fc, intr: Intrinsics, config: PoseConfig, side: float, diag: dict) -> Matches:
    """Loose matches -> 2-point rotation RANSAC -> guided matches around K R K^-1 (all features)."""
    loose = match_features(fr, fc, MatchConfig(ratio=config.coarse_ratio, mutual=True))
    if len(loose) < 2:
        raise TooFewFeaturesError(f"i2pe: {len(loose)} SIFT matches even at ratio {config.coarse_ratio}")
    f_px = float(intr.K[0, 0])
    rot = rotation_ransac(normalise_points(fr.points[loose.idx_a], intr.K),
                          normalise_points(fc.points[loose.idx_b], intr.K),
                          config.coarse_rotation_px_at_1920 * side / f_px)
    n_inl = int(rot.inliers.sum())
    diag["coarse_rotation_inliers"] = n_inl
    if n_inl < config.coarse_min_inliers:
        raise TooFewFeaturesError(f"i2pe: too few correct SIFT matches for any model ({n_inl} fit the best "
                                  f"rotation of {len(loose)} loose matches, need >= {config.coarse_min_inliers})")
    H = intr.K @ rot.R_cur_ref @ np.linalg.inv(intr.K)
    g = match_features_guided(fr, fc, H / H[2, 2], config.coarse_radius_px_at_1920 * side,
                              MatchConfig(ratio=config.guided_ratio, mutual=True))
    diag["coarse_guided_matches"] = len(g)
    return g


def _fit(p: _Plane, fr, fc, intr: Intrinsics, thr: float, config: PoseConfig) -> bool:
    if p.idx_ref.size < config.min_plane_inliers:
        return False
    try:
        f = fit_homography(fr.points[p.idx_ref], fc.points[p.idx_cur], thr)
    except EstimationError:
        return False
    if f.inliers.sum() < config.min_plane_inliers:
        return False
    p.H, p.inl = f.H_cur_ref, f.inliers
    p.hyps = decompose_homography(f.H_cur_ref, intr.K, fr.points[p.idx_ref[f.inliers]], fc.points[p.idx_cur[f.inliers]])
    return True


# Ids of planes found during reassignment (no region of a label image): above any label id.
NEW_PLANE_ID0 = 1000


def _reassign(active: list[_Plane], m: Matches, R: np.ndarray, t: np.ndarray, ms: list[np.ndarray], fr, fc,
              intr: Intrinsics, config: PoseConfig, side: float, f_px: float, huber: float, diag: dict):
    """Rounds of: every candidate correspondence to the plane predicting it best under T_cur_ref
    (R, t), new planes among the leftovers, joint refinement. Returns (planes, m_k, JointResult),
    or None when no plane keeps min_plane_inliers (the model before reassignment stands)."""
    # Candidates: every plane's correspondences and the plain matches, one per ref and cur feature.
    ir = np.concatenate([p.idx_ref for p in active] + [m.idx_a])
    ic = np.concatenate([p.idx_cur for p in active] + [m.idx_b])
    pairs = np.unique(np.c_[ir, ic], axis=0)
    ir, ic = pairs[:, 0], pairs[:, 1]
    xr, xc = normalise_points(fr.points[ir], intr.K), normalise_points(fc.points[ic], intr.K)
    thr = config.reassign_px_at_1920 * side
    joint = None
    ids = [p.ref_plane for p in active]
    for _ in range(config.reassign_rounds):
        err = plane_transfer_errors(R, t, ms, xr, xc, f_px)
        best = err.min(axis=1) if err.shape[1] else np.full(len(ir), np.inf)
        # One correspondence per feature: the best-explained one.
        order = np.argsort(best, kind="stable")
        keep = np.zeros(len(ir), bool)
        _, first_r = np.unique(ir[order], return_index=True)
        cand = np.zeros(len(ir), bool)
        cand[order[first_r]] = True
        _, first_c = np.unique(ic[order[cand[order]]], return_index=True)
        keep[order[cand[order]][first_c]] = True
        lab = np.where(keep, assign_to_planes(err, thr), -1)
        new_ms = list(ms)
        if np.any(t):
            left = np.flatnonzero(keep & (lab < 0))
            for j in range(config.max_new_planes):
                found = find_plane(R, t, xr[left], xc[left], f_px, thr, config.min_plane_inliers, seed=j)
                if found is None:
                    break
                mk, inl = found
                lab[left[inl]] = len(new_ms)
                new_ms.append(mk)
                ids.append(NEW_PLANE_ID0 + len(ids))
                left = left[~inl]
        counts = np.bincount(lab[lab >= 0], minlength=len(new_ms))
        kept = [k for k in range(len(new_ms)) if counts[k] >= config.min_plane_inliers]
        if not kept:
            break
        corr = [PlaneCorrespondences(xr[lab == k], xc[lab == k], new_ms[k]) for k in kept]
        joint = refine_joint(R, t, corr, f_px, huber)
        R, t = joint.R_cur_ref, joint.t_cur_ref
        ms = list(joint.m)
        new_active = []
        for k in kept:
            sel = lab == k
            old = active[k] if k < len(active) else None
            p = _Plane(ids[k], old.cur_plane if old else ids[k], old.ia if old else np.zeros(0, np.int64),
                       old.ib if old else np.zeros(0, np.int64), ir[sel], ic[sel])
            p.inl = np.ones(int(sel.sum()), bool)
            new_active.append(p)
        active = new_active
        ids = [p.ref_plane for p in active]
        if joint.pure_rotation:
            break
    if joint is None:
        diag["reassignment"] = f"no plane keeps {config.min_plane_inliers} correspondences; model before it kept"
        return None
    diag.update(reassigned_planes=len(active), reassigned_inliers=int(sum(p.idx_ref.size for p in active)))
    return active, ms, joint


def _guided(p: _Plane, fr, fc, H: np.ndarray, config: PoseConfig, side: float, intr: Intrinsics, thr: float) -> None:
    """Replace the plane's correspondences by guided matches around H's prediction, refit H."""
    g = match_features_guided(fr, fc, H, config.guided_radius_px_at_1920 * side,
                              MatchConfig(ratio=config.guided_ratio, mutual=True), subset_a=p.ia, subset_b=p.ib)
    if len(g) < config.min_plane_inliers:
        return
    e = transfer_error_px(H, fr.points[g.idx_a], fc.points[g.idx_b])
    ok = e < thr
    if ok.sum() < config.min_plane_inliers or ok.sum() < p.inl.sum():
        return
    p.idx_ref, p.idx_cur, p.inl = g.idx_a, g.idx_b, ok


# Seeds closer than this (rotation deg, translation direction deg) converge to the same model:
# refining one of them is enough (each costs a short joint refinement).
SEED_DUPLICATE_DEG = (0.05, 2.0)


def _dedupe(seeds: list[Seed]) -> list[Seed]:
    out: list[Seed] = []
    for s in seeds:
        if not any(rotation_error_deg(s.R_cur_ref, o.R_cur_ref) < SEED_DUPLICATE_DEG[0] and
                   (not np.any(s.t_cur_ref) or not np.any(o.t_cur_ref) or
                    direction_error_deg(s.t_cur_ref, o.t_cur_ref) < SEED_DUPLICATE_DEG[1]) for o in out):
            out.append(s)
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else np.zeros(3)


def _corr(p: _Plane, fr, fc, intr: Intrinsics, m: np.ndarray) -> PlaneCorrespondences:
    return PlaneCorrespondences(normalise_points(fr.points[p.idx_ref[p.inl]], intr.K),
                                normalise_points(fc.points[p.idx_cur[p.inl]], intr.K), m)


def _select_and_fuse(planes: list[_Plane], fr, fc, intr: Intrinsics, diag: dict,
                     consensus: np.ndarray | None) -> list[PlanePose]:
    """One PlanePose per plane: the decomposition closest to the consensus rotation (T_cur_ref)."""
    if consensus is None and len(planes) >= 2:
        weights = np.array([p.inl.sum() for p in planes], np.float64)
        consensus = rotation_consensus([[h.R_cur_ref for h in p.hyps if h.visible] for p in planes], weights)
    out = []
    for p in planes:
        sel = select_hypothesis(p.hyps, consensus_R=consensus, prior_normal_ref=p.prior_normal)
        if sel.index is None:
            vis = [i for i, h in enumerate(p.hyps) if h.visible] or list(range(len(p.hyps)))
            # Refused (one plane, or no consensus): a rig faces the facade it inspects, so take
            # the decomposition whose normal is closest to the optical axis; reported as such.
            idx = max(vis, key=lambda i: abs(p.hyps[i].normal_ref[2]))
            reason = f"{sel.reason}; took the normal closest to the optical axis"
            diag.setdefault("ambiguous_planes", []).append(p.ref_plane)
        else:
            idx, reason = sel.index, sel.reason
        h = p.hyps[idx]
        nt = float(np.linalg.norm(h.t_over_d))
        pts = fr.points[p.idx_ref[p.inl]]
        out.append(PlanePose(p.ref_plane, p.cur_plane, h.R_cur_ref, h.t_over_d / nt if nt > 0 else np.zeros(3),
                             h.t_over_d, h.normal_ref, int(p.inl.sum()),
                             spread(pts, p.cells, intr.width, intr.height), 0.0, ""))
        diag.setdefault("selection", []).append(reason)
    return out
