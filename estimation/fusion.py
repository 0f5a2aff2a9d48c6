"""Combine the per-plane poses into one T_cur_ref, then refine it jointly over all planes.

Frames: every pose is T_cur_ref (X_cur = R_cur_ref X_ref + t_cur_ref); plane k is
n_k^T X_ref = d_k in the reference camera, written m_k = n_k / d_k, so its homography on
normalised coordinates is G_k = R + t m_k^T.

Fusion weights (paper 3.4.3 "reliability"): w_k = n_inliers_k * spread_k, where spread_k in
[0, 1] is the fraction of the plane region's grid cells (``SPREAD_GRID`` x ``SPREAD_GRID`` over
the image) that hold at least one inlier. Many inliers bunched in one corner constrain the
homography poorly (its perspective terms are extrapolated), hence the product. Planes whose
rotation disagrees with the weighted consensus by more than ROTATION_AGREEMENT_DEG get weight 0.

Joint refinement: one (R, t) and the K plane vectors m_k minimise the transfer error of every
plane's inliers (full-res pixels, Huber loss), so that each plane's normal constrains the shared
motion; a pure-rotation model (t = 0) competes and wins unless translation lowers the cost by more
than a chi-square test says noise would (a converged rig must read t = 0).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import chi2

from .errors import DegenerateGeometryError
from .geometry import R_to_rotvec, orthonormalize, rotation_error_deg, rotvec_to_R, skew
from .homography_pose import ROTATION_AGREEMENT_DEG
from .types import PlanePose

log = logging.getLogger(__name__)

# Fusion rejects a plane whose rotation is this far from the consensus (degrees): per-plane noise
# under side light reaches ~1 deg with tens of inliers, wrong decompositions at a rig step sit
# |t/d| ~ 2-4 deg away (measured on tests/planar_scene.py's building, 1280 px, 100 mm steps).
FUSION_REJECT_DEG = 1.5
# Grid of the spread measure (our choice: 8 x 8 cells resolves "bunched in a corner" at any size).
SPREAD_GRID = 8
# Huber scale of the joint refinement, full-res pixels at 1920 px width (SIFT keypoints are
# good to ~0.3 working px; 1 px keeps good matches quadratic and caps the pull of outliers).
HUBER_PX_AT_1920 = 1.0
# Translation must beat pure rotation at this significance (chi-square, dof = 2 + 3K extra
# parameters): 1e-3 keeps a converged rig at t = 0 in 999 of 1000 noise draws.
TRANSLATION_TEST_ALPHA = 1e-3
# Residuals beyond this many robust sigmas are excluded from the model test (outliers).
TEST_OUTLIER_SIGMAS = 3.0
# Weight of the gauge residual |t|^2 - 1 (t and m_k trade scale; pin |t| = 1).
GAUGE_WEIGHT = 100.0


def spread(points_px: np.ndarray, region_cells: np.ndarray | None, width: int, height: int) -> float:
    """Fraction of the region's SPREAD_GRID^2 cells that hold at least one of ``points_px``.

    ``region_cells``: (G, G) bool, cells the plane region touches (None: the whole image).
    """
    p = np.asarray(points_px, np.float64).reshape(-1, 2)
    if p.shape[0] == 0:
        return 0.0
    gx = np.clip((p[:, 0] / width * SPREAD_GRID).astype(int), 0, SPREAD_GRID - 1)
    gy = np.clip((p[:, 1] / height * SPREAD_GRID).astype(int), 0, SPREAD_GRID - 1)
    occ = np.zeros((SPREAD_GRID, SPREAD_GRID), bool)
    occ[gy, gx] = True
    region = np.ones_like(occ) if region_cells is None else np.asarray(region_cells, bool) | occ
    return float(occ.sum() / max(1, region.sum()))


def rotation_mean(Rs: list[np.ndarray], weights: np.ndarray) -> np.ndarray:
    """Weighted chordal L2 mean of rotations (SVD projection of the weighted sum)."""
    S = sum(w * R for w, R in zip(weights, Rs))
    return orthonormalize(S)


def rotation_consensus(candidates: list[list[np.ndarray]], weights: np.ndarray) -> np.ndarray | None:
    """The rotation most planes agree on, each plane offering 1-2 candidate R_cur_ref.

    Every candidate is a seed; a seed's support is the summed weight of planes with some candidate
    within ROTATION_AGREEMENT_DEG. Wrong decompositions differ plane to plane (they depend on the
    normal), the true rotation is shared. Returns the supporters' mean, or None with < 2 planes
    supporting any seed.
    """
    best, best_support = None, 0.0
    for k, cands in enumerate(candidates):
        for Rs in cands:
            support, members = 0.0, []
            for j, other in enumerate(candidates):
                errs = [rotation_error_deg(Ro, Rs) for Ro in other]
                if errs and min(errs) <= ROTATION_AGREEMENT_DEG:
                    support += float(weights[j])
                    members.append((other[int(np.argmin(errs))], float(weights[j])))
            if len(members) >= 2 and support > best_support:
                best_support = support
                best = rotation_mean([m[0] for m in members], np.array([m[1] for m in members]))
    return best


@dataclass(frozen=True)
class FusedPose:
    """Weighted fusion of plane poses: T_cur_ref with unit t (or zeros), and the weighted planes."""

    R_cur_ref: np.ndarray
    t_cur_ref: np.ndarray
    planes: tuple[PlanePose, ...]
    consensus_used: bool = True        # False: the given consensus agreed with no plane


def fuse_plane_poses(planes: list[PlanePose], consensus_R: np.ndarray | None = None) -> FusedPose:
    """Fuse plane poses by weight, rejecting planes whose rotation disagrees with the consensus.

    The consensus starts from ``consensus_R`` when given (the ranked joint seed), else from the
    plane with the largest summed weight of planes agreeing with it (a medoid, robust to one
    wrong plane where a plain mean is not).
    """
    if not planes:
        raise DegenerateGeometryError("fusion: no plane pose to fuse")
    w = np.array([p.n_inliers * max(p.spread, 1e-3) for p in planes], np.float64)
    Rs = [p.R_cur_ref for p in planes]
    support = [sum(w[j] for j in range(len(planes)) if rotation_error_deg(Rs[j], Rs[i]) <= ROTATION_AGREEMENT_DEG)
               for i in range(len(planes))]
    R_c = Rs[int(np.argmax(support))] if consensus_R is None else np.asarray(consensus_R, np.float64)
    for _ in range(2):
        agree = np.array([rotation_error_deg(R, R_c) <= FUSION_REJECT_DEG for R in Rs])
        if not agree.any():
            break
        R_c = rotation_mean([Rs[i] for i in np.flatnonzero(agree)], w[agree])
    agree = np.array([rotation_error_deg(R, R_c) <= FUSION_REJECT_DEG for R in Rs])
    if not agree.any():
        if consensus_R is not None:
            # The given consensus (a ranked seed) agrees with no plane: distrust it, use the medoid.
            return replace(fuse_plane_poses(planes), consensus_used=False)
        raise DegenerateGeometryError(f"fusion: no plane within {FUSION_REJECT_DEG} deg of the consensus rotation")
    out = []
    for i, p in enumerate(planes):
        if agree[i]:
            out.append(replace(p, weight=float(w[i])))
        else:
            out.append(replace(p, weight=0.0, rejected_reason=(
                f"rotation {rotation_error_deg(p.R_cur_ref, R_c):.2f} deg from the consensus")))
    t_sum = sum(p.weight * p.t_cur_ref for p in out)
    nt = float(np.linalg.norm(t_sum))
    t = t_sum / nt if nt > 1e-12 else np.zeros(3)
    return FusedPose(R_c, t, tuple(out))


@dataclass(frozen=True)
class PlaneCorrespondences:
    """Inlier correspondences of one plane, normalised coordinates (K^-1 x), ref -> cur."""

    x_ref: np.ndarray
    x_cur: np.ndarray
    m_init: np.ndarray      # n / d of the plane in the ref frame, scaled so that |t| = 1


@dataclass(frozen=True)
class JointResult:
    """Jointly refined T_cur_ref (unit t or zeros), plane vectors m_k, and the model test."""

    R_cur_ref: np.ndarray
    t_cur_ref: np.ndarray
    m: tuple[np.ndarray, ...]
    pure_rotation: bool
    rms_px: float
    delta_chi2: float
    threshold_chi2: float
    rms_rotation_px: float = float("nan")     # inlier RMS of the pure-rotation model
    rms_full_px: float = float("nan")         # inlier RMS of the model with translation


# IRLS Levenberg-Marquardt: iterations and convergence (relative cost change, parameter step).
IRLS_MAX_ITERS = 50
IRLS_TOL = 1e-10


def _huber_cost(r: np.ndarray, c: float, gauge: int) -> float:
    """Huber cost over 2D point residuals (per point norm), the last ``gauge`` entries squared."""
    body = r[:r.size - gauge].reshape(-1, 2)
    e = np.sqrt(np.sum(body ** 2, axis=1))
    h = np.where(e <= c, 0.5 * e ** 2, c * (e - 0.5 * c))
    return float(h.sum() + 0.5 * np.sum(r[r.size - gauge:] ** 2))


def robust_lm(fun, jac, p0: np.ndarray, huber_px: float, gauge: int = 0,
              max_iters: int | None = IRLS_MAX_ITERS, normal=None) -> tuple[np.ndarray, float, np.ndarray]:
    """Minimise the Huber cost of fun(p) (2D point residuals, then ``gauge`` plain residuals) by
    iteratively reweighted Levenberg-Marquardt. Why not scipy's least_squares: its trust-region
    solver runs an SVD of the whole Jacobian per step, ~10x slower here on the rig's 2 cores.
    ``normal(p, w_rows, r)``, when given, returns the weighted normal equations (J^T W J, J^T W r)
    directly (``w_rows``: one weight per residual) and ``jac`` is not called.
    Returns (p, cost, residuals)."""
    p = np.asarray(p0, np.float64).copy()
    r = fun(p)
    cost = _huber_cost(r, huber_px, gauge)
    lam = 1e-3
    for _ in range(max_iters or IRLS_MAX_ITERS):
        body = r[:r.size - gauge].reshape(-1, 2)
        e = np.sqrt(np.sum(body ** 2, axis=1))
        w_pt = np.where(e <= huber_px, 1.0, huber_px / np.maximum(e, 1e-300))
        w = np.concatenate([np.repeat(w_pt, 2), np.ones(gauge)])
        if normal is not None:
            A, g = normal(p, w, r)
        else:
            J = jac(p)
            JW = J * w[:, None]
            A = JW.T @ J
            g = JW.T @ r
        improved = False
        for _ in range(10):
            step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
            p_new = p + step
            r_new = fun(p_new)
            c_new = _huber_cost(r_new, huber_px, gauge)
            if np.isfinite(c_new) and c_new <= cost:
                improved = True
                lam = max(lam / 10.0, 1e-12)
                break
            lam *= 10.0
        if not improved:
            break
        done = cost - c_new <= IRLS_TOL * max(cost, 1e-300) or np.linalg.norm(step) < 1e-12
        p, r, cost = p_new, r_new, c_new
        if done:
            break
    return p, cost, r


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian: d exp(w) = [J_l(w) dw]_x exp(w)."""
    th = float(np.linalg.norm(w))
    W = skew(w)
    if th < 1e-8:
        return np.eye(3) + 0.5 * W
    return np.eye(3) + (1 - np.cos(th)) / th ** 2 * W + (th - np.sin(th)) / th ** 3 * (W @ W)


def _dproj(q: np.ndarray, focal_px: float) -> np.ndarray:
    """(N,2,3) derivative of focal * (q1/q3, q2/q3) wrt q."""
    iz = 1.0 / q[:, 2]
    D = np.zeros((q.shape[0], 2, 3))
    D[:, 0, 0] = iz
    D[:, 1, 1] = iz
    D[:, 0, 2] = -q[:, 0] * iz ** 2
    D[:, 1, 2] = -q[:, 1] * iz ** 2
    return focal_px * D


def _cross_rows(D: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(N,2,3) rows d x v_n: d^T [v]_x = (d x v)^T, so -D [v]_x J_l is the rotation Jacobian."""
    C = np.empty_like(D)
    C[:, :, 0] = D[:, :, 1] * v[:, None, 2] - D[:, :, 2] * v[:, None, 1]
    C[:, :, 1] = D[:, :, 2] * v[:, None, 0] - D[:, :, 0] * v[:, None, 2]
    C[:, :, 2] = D[:, :, 0] * v[:, None, 1] - D[:, :, 1] * v[:, None, 0]
    return C


def _project(G: np.ndarray, x: np.ndarray) -> np.ndarray:
    q = x @ G[:, :2].T + G[:, 2]
    return q[:, :2] / q[:, 2:3]


def refine_joint(R0: np.ndarray, t0: np.ndarray, planes: list[PlaneCorrespondences], focal_px: float,
                 huber_px: float, allow_translation: bool = True) -> JointResult:
    """Refine one T_cur_ref over all planes; choose pure rotation unless translation is significant.

    ``R0``, ``t0``: initial T_cur_ref (t0 unit, or zeros). ``focal_px`` converts normalised
    residuals to pixels.
    """
    if not planes:
        raise DegenerateGeometryError("joint refinement: no plane correspondences")
    sizes = [p.x_ref.shape[0] for p in planes]
    xr_all = np.concatenate([p.x_ref for p in planes])
    xc_all = np.concatenate([p.x_cur for p in planes])
    n_pts = xr_all.shape[0]

    def res_rot(w: np.ndarray) -> np.ndarray:
        R = rotvec_to_R(w) @ R0
        return (focal_px * (_project(R, xr_all) - xc_all)).ravel()

    xh_all = _homogeneous(xr_all)

    def jac_rot(w: np.ndarray) -> np.ndarray:
        q = xh_all @ (rotvec_to_R(w) @ R0).T
        return -_cross_rows(_dproj(q, focal_px), q).reshape(-1, 3) @ _left_jacobian(w)

    w_rot, _, fun_rot = robust_lm(res_rot, jac_rot, np.zeros(3), huber_px)
    R_rot = rotvec_to_R(w_rot) @ R0
    r_rot = fun_rot.reshape(-1, 2)

    if not allow_translation:
        rms = float(np.sqrt(np.mean(np.sum(r_rot ** 2, axis=1))))
        return JointResult(R_rot, np.zeros(3), tuple(np.zeros(3) for _ in planes), True, rms, 0.0, 0.0)

    K = len(planes)
    full, _, r_full = _refine_full(R0, t0, planes, focal_px, huber_px, None)
    # Model test on the inliers of the full model, in units of its robust noise level.
    sigma = 1.4826 * np.median(np.abs(r_full)) + 1e-12
    inl = np.all(np.abs(r_full) < TEST_OUTLIER_SIGMAS * sigma, axis=1)
    delta = float((np.sum(r_rot[inl] ** 2) - np.sum(r_full[inl] ** 2)) / sigma ** 2)
    dof = 2 + 3 * K
    thr = float(chi2.ppf(1.0 - TRANSLATION_TEST_ALPHA, dof))
    rms_r = float(np.sqrt(np.mean(np.sum(r_rot[inl] ** 2, axis=1))))
    rms_f = float(np.sqrt(np.mean(np.sum(r_full[inl] ** 2, axis=1))))
    # Known limit: side light shifts SIFT keypoints systematically, which this test reads as
    # parallax (measured on FGCD same-pose pairs under side light: rotation-only RMS 1.2-3.5x the
    # full model's, as large as a real 30 mm step gives), so such pairs often get a spurious t.
    if delta <= thr or n_pts < dof + 4:
        return JointResult(R_rot, np.zeros(3), tuple(np.zeros(3) for _ in planes), True, rms_r, delta, thr,
                           rms_r, rms_f)
    return replace(full, rms_px=rms_f, delta_chi2=delta, threshold_chi2=thr, rms_rotation_px=rms_r, rms_full_px=rms_f)


# Seeds are compared on at most this many correspondences per plane (random, seeded): enough to
# rank a handful of (R, t) hypotheses, and cheap (the full refinement follows on all points).
SEED_POINTS_PER_PLANE = 300
SEED_MAX_NFEV = 15
# Screening (rank_seeds' ``keep``): every seed gets this many iterations first, and only the
# ``keep`` cheapest get the SEED_MAX_NFEV refinement (26 seeds at 9 planes cost 40 % of a 1920 pose).
SEED_SCREEN_NFEV = 3
# Seeds whose cost exceeds the best by less than this chi-square (99.9% for 2 dof: the
# translation direction) are tied.
SEED_TIE_CHI2 = 13.8


@dataclass(frozen=True)
class Seed:
    """A starting T_cur_ref (t unit or zeros) for the joint model, and where it came from."""

    R_cur_ref: np.ndarray
    t_cur_ref: np.ndarray
    origin: str


@dataclass(frozen=True)
class SeedRanking:
    best: int
    costs: tuple[float, ...]
    refined: tuple[JointResult, ...]


def rank_seeds(seeds: list[Seed], planes: list[PlaneCorrespondences], focal_px: float,
               huber_px: float, seed: int = 0, keep: int = 0) -> SeedRanking:
    """Refine each seed briefly on a subsample of every plane and rank by robust cost.

    ``keep`` > 0: a screening of SEED_SCREEN_NFEV iterations per seed first; only the ``keep``
    cheapest are refined and ranked, the others keep an infinite cost (and their screened model).

    Why not rotation consensus alone: the wrong decomposition of each plane has a normal close
    to the (shared) translation direction, so wrong hypotheses of different planes agree with
    each other in rotation - often better than the noisy right ones (measured on the building
    scene under side light). The right (R, t) is the one that explains every plane with a shared
    t; a short joint refinement per seed tests exactly that.
    """
    if not seeds:
        raise DegenerateGeometryError("joint refinement: no seed")
    rng = np.random.default_rng(seed)
    sub = []
    for p in planes:
        n = p.x_ref.shape[0]
        idx = rng.choice(n, size=min(n, SEED_POINTS_PER_PLANE), replace=False)
        sub.append(PlaneCorrespondences(p.x_ref[idx], p.x_cur[idx], p.m_init))
    starts = [[replace(p, m_init=m_linear(s.R_cur_ref, s.t_cur_ref, p)) for p in sub] for s in seeds]
    costs, refined, resid = [np.inf] * len(seeds), [None] * len(seeds), [None] * len(seeds)
    ranked = range(len(seeds))
    if 0 < keep < len(seeds):
        screen = []
        for i, s in enumerate(seeds):
            refined[i], c_i, _ = _refine_full(s.R_cur_ref, s.t_cur_ref, starts[i], focal_px, huber_px, SEED_SCREEN_NFEV)
            screen.append(c_i)
        ranked = np.sort(np.argsort(screen, kind="stable")[:keep])
    for i in ranked:
        s = seeds[i]
        refined[i], costs[i], resid[i] = _refine_full(s.R_cur_ref, s.t_cur_ref, starts[i], focal_px, huber_px,
                                                      SEED_MAX_NFEV)
    c = np.array(costs)
    best = int(np.argmin(c))
    # No clear winner: two planes of similar normal leave the decomposition ambiguous. The cost
    # gap is read in units of the noise (2 x Huber cost ~ chi-square for the inliers; sigma^2 from
    # the best seed's median squared residual, chi-square(2) median = 1.386 sigma^2); within
    # SEED_TIE_CHI2 the seeds are tied, and as the rig faces the surfaces it inspects, the one
    # whose plane normals point most along the optical axis wins.
    sigma2 = float(np.median(np.sum(resid[best] ** 2, axis=1))) / 1.386 + 1e-12
    near = np.flatnonzero(2.0 * (c - c[best]) / sigma2 <= SEED_TIE_CHI2)
    if near.size > 1:
        weights = np.array([p.x_ref.shape[0] for p in sub], np.float64)
        best = int(max(near, key=lambda i: _facing(refined[i], weights)))
    return SeedRanking(best, tuple(costs), tuple(refined))


def _facing(res: JointResult, weights: np.ndarray) -> float:
    """Point-weighted mean |n_z| of the planes' normals (1 for planes without one)."""
    f = [abs(m[2]) / np.linalg.norm(m) if np.linalg.norm(m) > 0 else 1.0 for m in res.m]
    return float(np.average(f, weights=weights))


def _m_terms(R: np.ndarray, t: np.ndarray, x_ref: np.ndarray, x_cur: np.ndarray):
    """Per-correspondence terms of the plane equation x_cur x (R x_ref + t (m . x_ref)) = 0, linear
    in m: (xr, a, b, |b|^2, b . a) with a + b (xr . m) = 0, i.e. rows b_j xr^T m = -a_j. The normal
    equations (3x3) never form those rows: A^T A = sum |b_n|^2 xr xr^T, A^T(-a) = -sum (b_n . a_n)
    xr_n (rows O(1) and well spread; 5x faster than lstsq's SVD)."""
    n = x_ref.shape[0]
    xr = _homogeneous(x_ref)
    xc = _homogeneous(x_cur)
    a = _cross(xc, xr @ R.T)                  # (N,3): the rotation part
    b = _cross(xc, np.broadcast_to(t, (n, 3)))
    return xr, a, b, np.einsum("ij,ij->i", b, b), np.einsum("ij,ij->i", b, a)


def _homogeneous(x: np.ndarray) -> np.ndarray:
    """(N,2) -> (N,3) with a column of ones (np.c_ costs 10x more on the seed ranking's 250 calls)."""
    out = np.ones((x.shape[0], 3))
    out[:, :2] = x
    return out


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N,3) arrays, the same products as np.cross without its
    axis handling (a third of m_linear's time)."""
    out = np.empty((u.shape[0], 3))
    out[:, 0] = u[:, 1] * v[:, 2] - u[:, 2] * v[:, 1]
    out[:, 1] = u[:, 2] * v[:, 0] - u[:, 0] * v[:, 2]
    out[:, 2] = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
    return out


def m_linear(R: np.ndarray, t: np.ndarray, p: PlaneCorrespondences) -> np.ndarray:
    """Least-squares m for fixed (R, t): x_cur x (R x_ref + t (m . x_ref)) = 0 is linear in m."""
    if not np.any(t):
        return np.zeros(3)
    xr, a, b, bb, ba = _m_terms(R, t, p.x_ref, p.x_cur)
    AtA = (xr * bb[:, None]).T @ xr
    rhs = -(ba @ xr)
    try:
        return np.linalg.solve(AtA, rhs)
    except np.linalg.LinAlgError:
        A = (b[:, :, None] * xr[:, None, :]).reshape(-1, 3)
        m, *_ = np.linalg.lstsq(A, -a.reshape(-1), rcond=None)
        return m


def _refine_full(R0: np.ndarray, t0: np.ndarray, planes: list[PlaneCorrespondences], focal_px: float,
                 huber_px: float, max_nfev: int | None) -> tuple[JointResult, float, np.ndarray]:
    """Full model (R, t, m_k) from (R0, t0, m_init); returns it, its robust cost, its residuals."""
    t_init = np.asarray(t0, np.float64).reshape(3)
    if np.linalg.norm(t_init) < 1e-9:
        t_init = np.array([1.0, 0.0, 0.0])
    t_init = t_init / np.linalg.norm(t_init)
    K = len(planes)
    sizes = [p.x_ref.shape[0] for p in planes]
    xr_all = np.concatenate([p.x_ref for p in planes])
    xc_all = np.concatenate([p.x_cur for p in planes])
    p0 = np.concatenate([np.zeros(3), t_init] + [p.m_init for p in planes])

    xh_all = _homogeneous(xr_all)
    plane_of = np.repeat(np.arange(K), sizes)
    n2 = 2 * xr_all.shape[0]

    last: dict = {}

    def model(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rx = R x, mx = m_k . x and q = G_k x = Rx + mx t for every point at once. The LM
        takes the Jacobian where it last evaluated the residuals: the last result is reused."""
        key = p.tobytes()
        if last.get("key") != key:
            R = rotvec_to_R(p[:3]) @ R0
            Rx = xh_all @ R.T
            mx = np.einsum("ij,ij->i", xh_all, p[6:].reshape(K, 3)[plane_of])
            last.update(key=key, out=(Rx, mx, Rx + mx[:, None] * p[3:6]))
        return last["out"]

    def res_full(p: np.ndarray) -> np.ndarray:
        t = p[3:6]
        q = model(p)[2]
        r = focal_px * (q[:, :2] / q[:, 2:3] - xc_all)
        return np.r_[r.ravel(), GAUGE_WEIGHT * (t @ t - 1.0)]

    # Rows of each plane's points in the residual vector (contiguous: planes are concatenated).
    row_edges = 2 * np.r_[0, np.cumsum(sizes)]

    def jac_rows(p: np.ndarray) -> np.ndarray:
        """(2N, 9) non-zero columns of each point row: d/dw, d/dt, d/dm_k of its own plane k."""
        t = p[3:6]
        Rx, mx, q = model(p)
        D = _dproj(q, focal_px)                                     # (N,2,3)
        Z = np.empty((n2, 9))
        # d/dw of D exp(w) R0 x = -D [Rx]_x J_l(w); a row d^T [v]_x is (d x v)^T.
        Z[:, 0:3] = -_cross_rows(D, Rx).reshape(-1, 3) @ _left_jacobian(p[:3])
        Z[:, 3:6] = (D * mx[:, None, None]).reshape(-1, 3)
        Dt = D @ t                                                  # (N,2): d r / d (m . x)
        Z[:, 6:9] = (Dt[:, :, None] * xh_all[:, None, :]).reshape(-1, 3)
        return Z

    def normal_full(p: np.ndarray, w: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """J^T W J and J^T W r from the block structure (plane k's m_k only touches its own rows):
        the dense (2N+1) x (6+3K) Jacobian product cost 3x more at K = 12 planes."""
        Z = jac_rows(p)
        Zw = Z * w[:n2, None]
        A = np.zeros((6 + 3 * K, 6 + 3 * K))
        g = np.zeros(6 + 3 * K)
        for k in range(K):
            sl = slice(row_edges[k], row_edges[k + 1])
            M = Zw[sl].T @ Z[sl]
            v = Zw[sl].T @ r[sl]
            c = slice(6 + 3 * k, 9 + 3 * k)
            A[:6, :6] += M[:6, :6]
            A[:6, c] = M[:6, 6:]
            A[c, :6] = M[6:, :6]
            A[c, c] = M[6:, 6:]
            g[:6] += v[:6]
            g[c] = v[6:]
        jg = GAUGE_WEIGHT * 2.0 * p[3:6]                            # the gauge row: t only
        A[3:6, 3:6] += w[-1] * np.outer(jg, jg)
        g[3:6] += w[-1] * jg * r[-1]
        return A, g

    p, cost, fun = robust_lm(res_full, None, p0, huber_px, gauge=1, max_iters=max_nfev, normal=normal_full)
    t = p[3:6]
    nt = float(np.linalg.norm(t))
    ms = tuple(p[6 + 3 * k:9 + 3 * k] * nt for k in range(K))
    r = fun[:-1].reshape(-1, 2)
    rms = float(np.sqrt(np.mean(np.sum(r ** 2, axis=1))))
    res = JointResult(rotvec_to_R(p[:3]) @ R0, t / max(nt, 1e-12), ms, False, rms, 0.0, 0.0)
    return res, float(cost), r


# Reassignment (after the joint refinement): a correspondence belongs to the plane whose
# G_k = R + t m_k^T predicts it best, if within the inlier threshold. New planes are sought among
# the correspondences no plane explains: with (R, t) fixed every point fixes one linear function
# of m (its inverse depth, m . x_ref), so 3 points propose a plane; they are drawn as a point and
# two of its NEW_PLANE_NEIGHBOURS nearest (surfaces are compact in the image). A wrong match must
# sit within the threshold of its epipolar line *and* share the depth law of the others to join.
NEW_PLANE_NEIGHBOURS = 8
# Draws of the search (a point on a plane holding 10 % of the leftovers is drawn in 200 with
# probability 1 - 0.9^200; its neighbours then lie mostly on the same plane).
NEW_PLANE_DRAWS = 200
# Draws scored per batch (C x N x 3 doubles: 20k points of a 5760 px pose -> 24 MB).
NEW_PLANE_CHUNK = 50


def plane_transfer_errors(R: np.ndarray, t: np.ndarray, ms: list[np.ndarray], x_ref: np.ndarray,
                          x_cur: np.ndarray, focal_px: float) -> np.ndarray:
    """(N, K) transfer error in pixels of each correspondence (normalised coordinates, ref -> cur)
    under each plane's G_k = R + t m_k^T of T_cur_ref (X_cur = R X_ref + t)."""
    xh = _homogeneous(x_ref)
    M = np.asarray(ms, dtype=np.float64).reshape(-1, 3)
    q = (xh @ R.T)[:, None, :] + (xh @ M.T)[:, :, None] * np.asarray(t, dtype=np.float64)[None, None, :]  # (N,K,3)
    with np.errstate(divide="ignore", invalid="ignore"):
        e = focal_px * np.linalg.norm(q[..., :2] / q[..., 2:3] - x_cur[:, None, :], axis=2)
    return np.where(np.isfinite(e) & (q[..., 2] > 0), e, np.inf)


def assign_to_planes(errors: np.ndarray, threshold_px: float) -> np.ndarray:
    """(N,) index of the best plane per correspondence, -1 where none is within the threshold."""
    if errors.shape[1] == 0:
        return np.full(errors.shape[0], -1, np.int64)
    best = np.argmin(errors, axis=1)
    ok = errors[np.arange(errors.shape[0]), best] < threshold_px
    return np.where(ok, best, -1).astype(np.int64)


def find_plane(R: np.ndarray, t: np.ndarray, x_ref: np.ndarray, x_cur: np.ndarray, focal_px: float,
               threshold_px: float, min_inliers: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
    """A plane m (n / d in the ref frame, for the given T_cur_ref with t unit) explaining at least
    ``min_inliers`` of the correspondences within ``threshold_px``: (m, inlier mask), or None."""
    n = x_ref.shape[0]
    if n < min_inliers or not np.any(t):
        return None
    rng = np.random.default_rng(seed)
    k = min(NEW_PLANE_NEIGHBOURS + 1, n)
    _, nbrs = cKDTree(x_ref).query(x_ref, k)
    idx = np.empty((NEW_PLANE_DRAWS, 3), np.int64)                      # a point and 2 of its neighbours
    for s in range(NEW_PLANE_DRAWS):
        i = int(rng.integers(n))
        idx[s] = np.r_[i, rng.choice(nbrs[i, 1:], 2, replace=False)]
    # All draws at once: m_linear's normal equations per sample, then every sample's errors.
    xh, _, _, bb, ba = _m_terms(R, t, x_ref, x_cur)
    X = xh[idx]                                                         # (S, 3, 3): rows = points
    AtA = np.einsum("sp,spi,spj->sij", bb[idx], X, X)
    rhs = -np.einsum("sp,spi->si", ba[idx], X)
    ok = np.abs(np.linalg.det(AtA)) > 1e-18
    if not ok.any():
        return None
    ms = np.linalg.solve(AtA[ok], rhs[ok][:, :, None])[:, :, 0]         # (S', 3)
    best_inl, best_n = None, 0
    for c in range(0, ms.shape[0], NEW_PLANE_CHUNK):                    # bounded memory at 5760 px
        inl = plane_transfer_errors(R, t, ms[c:c + NEW_PLANE_CHUNK], x_ref, x_cur, focal_px) < threshold_px  # (N, C)
        counts = inl.sum(axis=0)
        j = int(np.argmax(counts))
        if counts[j] > best_n:
            best_inl, best_n = inl[:, j], int(counts[j])
    if best_inl is None or best_n < min_inliers:
        return None
    for _ in range(2):      # least-squares refit on the inliers, re-scored
        m = m_linear(R, t, PlaneCorrespondences(x_ref[best_inl], x_cur[best_inl], np.zeros(3)))
        inl = plane_transfer_errors(R, t, [m], x_ref, x_cur, focal_px)[:, 0] < threshold_px
        if inl.sum() < min_inliers:
            return None
        best_inl = inl
    return m, best_inl
