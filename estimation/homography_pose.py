"""Pose from one plane's homography: all decompositions with scores, and a selection that may refuse.

Frames: the homography maps reference pixels to current pixels, ``H_cur_ref`` (x_cur ~ H x_ref),
on undistorted full-resolution pixels (``Features.points``). Every pose is ``T_cur_ref``
(X_cur = R_cur_ref X_ref + t_cur_ref). A plane is written in the reference camera frame as
n_ref^T X_ref = d_ref (d_ref > 0 its distance, n_ref pointing away from the camera), so that

    H_cur_ref = K (R_cur_ref + t_cur_ref n_ref^T / d_ref) K^-1        (OpenCV's convention;
    the brief's K (R - t n^T / d) K^-1 is the same with the normal pointing at the camera).

``decompose_homography`` returns every hypothesis OpenCV finds (up to 4), each flagged by
cv2.filterHomographyDecompByVisibleRefpoints (points normalised by K, CV_32FC2: docs/METHOD.md) and
scored by triangulation (positive depth in both views, reprojection error). ``select_hypothesis``
is separate and may refuse, saying why (CONTRIBUTING.md: ORB-SLAM2's clear-winner rule).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import DegenerateGeometryError, InputError, numerical_errors, TooFewFeaturesError
from .geometry import orthonormalize, rotation_error_deg

log = logging.getLogger(__name__)

# A homography whose normalised form K^-1 H K has singular values equal to within this relative
# spread is a pure rotation (t / d = 0): sigma_1 - sigma_3 = |t/d| to first order, and 1e-6 is
# far below what a homography fitted to pixels resolves (0.1 px / 1000 px = 1e-4).
PURE_ROTATION_SV_SPREAD = 1e-6
# ORB-SLAM2 (Initializer::ReconstructH): accept the best hypothesis only if the second best
# scores below 0.75 of it.
CLEAR_WINNER_RATIO = 0.75
# Two plane rotations "agree" within this angle (degrees). Wrong decompositions differ from the
# true rotation by roughly |t/d| radians (a few degrees for a 100 mm step at 3 m), correct ones by
# the estimation noise (hundredths of a degree): 0.5 deg separates them with margin at rig scale.
ROTATION_AGREEMENT_DEG = 0.5
# With a consensus rotation, the closest hypothesis wins if it is at most half as far as the next
# (a noisy right hypothesis may sit 1 deg off under side light; the wrong one is ~|t/d| away).
CONSENSUS_MARGIN = 0.5
# A prior normal (from the aux pair) decides between hypotheses if one is within this angle of it
# and the others are at least twice as far (degrees; the aux pair's normals are good to a few deg).
NORMAL_PRIOR_MAX_DEG = 20.0
# Minimum correspondences for a homography (4 for the DLT, 8 = two samples for any robustness).
MIN_HOMOGRAPHY_POINTS = 8


@dataclass(frozen=True)
class HomographyHypothesis:
    """One decomposition of H_cur_ref: T_cur_ref = [R_cur_ref | t_over_d * d_ref], plane n_ref.

    ``visible``: kept by cv2.filterHomographyDecompByVisibleRefpoints; ``positive_depth``: fraction
    of points triangulated in front of both cameras; ``reproj_px``: their median reprojection
    error (full-res pixels); ``score``: positive_depth if visible else 0.
    """

    R_cur_ref: np.ndarray
    t_over_d: np.ndarray
    normal_ref: np.ndarray
    visible: bool
    positive_depth: float
    reproj_px: float
    score: float

    @property
    def pure_rotation(self) -> bool:
        return not np.any(self.t_over_d)


@dataclass(frozen=True)
class Selection:
    """Outcome of ``select_hypothesis``: the chosen index or None, and why."""

    index: int | None
    reason: str
    ambiguous: bool = False


def plane_homography(K: np.ndarray, R_cur_ref: np.ndarray, t_cur_ref: np.ndarray,
                     normal_ref: np.ndarray, d_ref: float) -> np.ndarray:
    """H_cur_ref (pixels) induced by the plane n_ref^T X_ref = d_ref under T_cur_ref."""
    if not d_ref > 0:
        raise InputError(f"plane_homography: d_ref must be > 0, got {d_ref}")
    K = np.asarray(K, np.float64)
    n = np.asarray(normal_ref, np.float64).reshape(3)
    G = np.asarray(R_cur_ref, np.float64) + np.outer(np.asarray(t_cur_ref, np.float64).reshape(3), n) / d_ref
    H = K @ G @ np.linalg.inv(K)
    return H / H[2, 2]


def normalise_points(points_px: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,2) undistorted pixels -> (N,2) normalised image coordinates K^-1 x."""
    p = np.asarray(points_px, np.float64).reshape(-1, 2)
    K = np.asarray(K, np.float64)
    x = (p[:, 0] - K[0, 2] - K[0, 1] * (p[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (p[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y], axis=1)


def _is_pure_rotation(H: np.ndarray, K: np.ndarray) -> bool:
    G = np.linalg.inv(K) @ H @ K
    s = np.linalg.svd(G, compute_uv=False)
    return (s[0] - s[2]) / s[1] < PURE_ROTATION_SV_SPREAD


def _triangulate_score(R: np.ndarray, t: np.ndarray, xr: np.ndarray, xc: np.ndarray,
                       focal_px: float) -> tuple[float, float]:
    """Fraction of points in front of both cameras and median reprojection error (pixels).

    Midpoint triangulation of rays X_ref = a * [xr, 1] and X_cur = b * [xc, 1] with the
    translation t (any scale: t / d with d = 1 here).
    """
    n = xr.shape[0]
    fr = np.c_[xr, np.ones(n)]
    fc = np.c_[xc, np.ones(n)]
    u = fr @ R.T                       # ref rays expressed in the cur frame
    # Solve a u - b fc = -t in least squares for each point: 2x2 normal equations.
    uu = np.einsum("ij,ij->i", u, u)
    cc = np.einsum("ij,ij->i", fc, fc)
    uc = np.einsum("ij,ij->i", u, fc)
    ut = u @ t
    ct = fc @ t
    det = uu * cc - uc * uc
    ok = np.abs(det) > 1e-18
    a = np.where(ok, (-ut * cc + uc * ct) / np.where(ok, det, 1.0), 0.0)
    b = np.where(ok, (uc * -ut + uu * ct) / np.where(ok, det, 1.0), 0.0)
    front = ok & (a > 0) & (b > 0)
    if not np.any(front):
        return 0.0, float("inf")
    X_cur = 0.5 * (a[:, None] * u + t + b[:, None] * fc)
    X_ref = (X_cur - t) @ R          # R^T (X_cur - t) row-wise
    with np.errstate(divide="ignore", invalid="ignore"):
        er = np.linalg.norm(X_ref[:, :2] / X_ref[:, 2:3] - xr, axis=1)
        ec = np.linalg.norm(X_cur[:, :2] / X_cur[:, 2:3] - xc, axis=1)
    err = np.maximum(er, ec)[front] * focal_px
    return float(front.mean()), float(np.median(err))


@numerical_errors("homography decomposition")
def decompose_homography(H_cur_ref: np.ndarray, K: np.ndarray, points_ref_px: np.ndarray,
                         points_cur_px: np.ndarray) -> list[HomographyHypothesis]:
    """Every decomposition of H_cur_ref with visibility and triangulation scores.

    ``points_*_px``: the homography's inlier correspondences (undistorted full-res pixels).
    A pure-rotation homography returns one hypothesis with t = n = 0 (a converged rig).
    """
    H = np.asarray(H_cur_ref, np.float64)
    K = np.asarray(K, np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
        raise DegenerateGeometryError("homography: not a finite invertible 3x3 matrix")
    pr = np.asarray(points_ref_px, np.float64).reshape(-1, 2)
    pc = np.asarray(points_cur_px, np.float64).reshape(-1, 2)
    if pr.shape != pc.shape:
        raise InputError(f"homography: {pr.shape[0]} ref points but {pc.shape[0]} cur points")
    if pr.shape[0] < 4:
        raise TooFewFeaturesError(f"homography: {pr.shape[0]} correspondences, need >= 4 to decompose")
    xr, xc = normalise_points(pr, K), normalise_points(pc, K)
    focal = 0.5 * (K[0, 0] + K[1, 1])
    if _is_pure_rotation(H, K):
        G = np.linalg.inv(K) @ H @ K
        R = orthonormalize(G / np.cbrt(np.linalg.det(G)))
        return [HomographyHypothesis(R, np.zeros(3), np.zeros(3), True, 1.0, 0.0, 1.0)]
    num, Rs, ts, ns = cv2.decomposeHomographyMat(H, K)
    keep = cv2.filterHomographyDecompByVisibleRefpoints(
        Rs, ns, xr.astype(np.float32).reshape(-1, 1, 2), xc.astype(np.float32).reshape(-1, 1, 2))
    visible = set() if keep is None else {int(i) for i in np.asarray(keep).reshape(-1)}
    out = []
    for i in range(num):
        R = orthonormalize(np.asarray(Rs[i], np.float64))
        t = np.asarray(ts[i], np.float64).reshape(3)
        n = np.asarray(ns[i], np.float64).reshape(3)
        pos, rep = _triangulate_score(R, t, xr, xc, focal)
        vis = i in visible
        out.append(HomographyHypothesis(R, t, n, vis, pos, rep, pos if vis else 0.0))
    return out


def select_hypothesis(hyps: list[HomographyHypothesis], *, consensus_R: np.ndarray | None = None,
                      prior_normal_ref: np.ndarray | None = None) -> Selection:
    """Choose one hypothesis, or refuse with the reason.

    Order of evidence: a single (pure-rotation or lone visible) hypothesis; the rotation shared
    with other planes (``consensus_R``, T_cur_ref); the plane normal seen from the aux pair
    (``prior_normal_ref``, ref frame); the triangulation score with the clear-winner rule.
    """
    cand = [i for i, h in enumerate(hyps) if h.visible]
    if not cand:
        return Selection(None, "no decomposition puts the points in front of both cameras")
    if len(cand) == 1:
        return Selection(cand[0], "single visible decomposition")
    if consensus_R is not None:
        err = np.array([rotation_error_deg(hyps[i].R_cur_ref, consensus_R) for i in cand])
        order = np.argsort(err)
        if err[order[0]] < CONSENSUS_MARGIN * err[order[1]]:
            return Selection(cand[order[0]], f"rotation consensus ({err[order[0]]:.3f} vs {err[order[1]]:.3f} deg)")
    if prior_normal_ref is not None:
        pn = np.asarray(prior_normal_ref, np.float64).reshape(3)
        pn = pn / np.linalg.norm(pn)
        ang = np.array([np.degrees(np.arccos(np.clip(abs(hyps[i].normal_ref @ pn), -1, 1))) for i in cand])
        order = np.argsort(ang)
        if ang[order[0]] <= NORMAL_PRIOR_MAX_DEG and ang[order[1]] >= 2.0 * ang[order[0]]:
            return Selection(cand[order[0]], f"aux-pair normal ({ang[order[0]]:.1f} deg)")
    scores = np.array([hyps[i].score for i in cand])
    order = np.argsort(-scores)
    best, second = scores[order[0]], scores[order[1]]
    if best > 0 and second < CLEAR_WINNER_RATIO * best:
        return Selection(cand[order[0]], f"clear triangulation winner ({best:.2f} vs {second:.2f})")
    return Selection(None, f"{len(cand)} decompositions explain the plane equally "
                           f"(scores {best:.2f}, {second:.2f}); need another plane or the aux normal",
                     ambiguous=True)


@dataclass(frozen=True)
class HomographyFit:
    """A robust homography H_cur_ref (undistorted full-res pixels) and its inlier mask."""

    H_cur_ref: np.ndarray
    inliers: np.ndarray        # (N,) bool over the correspondences handed in
    threshold_px: float


@numerical_errors("homography")
def fit_homography(points_ref_px: np.ndarray, points_cur_px: np.ndarray, threshold_px: float,
                   max_iters: int = 5000, confidence: float = 0.999, seed: int = 0) -> HomographyFit:
    """USAC MAGSAC++ homography, then a least-squares polish on its inliers (OpenCV's method 0).

    ``threshold_px``: MAGSAC's maximum inlier threshold in full-res pixels. ``seed`` fixes
    OpenCV's RNG so results are reproducible run to run.
    """
    pr = np.asarray(points_ref_px, np.float64).reshape(-1, 2)
    pc = np.asarray(points_cur_px, np.float64).reshape(-1, 2)
    if pr.shape[0] < MIN_HOMOGRAPHY_POINTS:
        raise TooFewFeaturesError(f"homography: {pr.shape[0]} matches, need >= {MIN_HOMOGRAPHY_POINTS}")
    cv2.setRNGSeed(seed)
    H, mask = cv2.findHomography(pr, pc, cv2.USAC_MAGSAC, threshold_px, maxIters=max_iters,
                                 confidence=confidence)
    if H is None or mask is None:
        raise DegenerateGeometryError(f"homography: robust fit failed on {pr.shape[0]} matches")
    inl = np.asarray(mask).reshape(-1).astype(bool)
    if inl.sum() < MIN_HOMOGRAPHY_POINTS:
        raise TooFewFeaturesError(f"homography: {int(inl.sum())} inliers of {pr.shape[0]}, need >= {MIN_HOMOGRAPHY_POINTS}")
    H2, _ = cv2.findHomography(pr[inl], pc[inl], 0)
    if H2 is not None and np.all(np.isfinite(H2)):
        H = H2
    return HomographyFit(np.asarray(H, np.float64) / H[2, 2], inl, float(threshold_px))


def transfer_error_px(H_cur_ref: np.ndarray, points_ref_px: np.ndarray, points_cur_px: np.ndarray) -> np.ndarray:
    """|H x_ref - x_cur| in pixels for each correspondence."""
    pr = np.asarray(points_ref_px, np.float64).reshape(-1, 2)
    q = pr @ H_cur_ref[:, :2].T + H_cur_ref[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pred = q[:, :2] / q[:, 2:3]
    e = np.linalg.norm(pred - np.asarray(points_cur_px, np.float64).reshape(-1, 2), axis=1)
    return np.where(np.isfinite(e), e, np.inf)


# Rotation-only RANSAC (2-point): samples drawn per batch, and the cap on batches. At 1.5%
# inliers (FGCD side light, loose ratio) P(clean pair) = 2.3e-4: 20 000 samples find one with
# probability 0.99.
ROTATION_RANSAC_BATCH = 2000
ROTATION_RANSAC_SAMPLES = 20000


@dataclass(frozen=True)
class RotationFit:
    """Pure rotation R_cur_ref (X_cur = R X_ref) from bearing correspondences, and its inliers."""

    R_cur_ref: np.ndarray
    inliers: np.ndarray


def _bearings(x: np.ndarray) -> np.ndarray:
    b = np.c_[x, np.ones(x.shape[0])]
    return b / np.linalg.norm(b, axis=1, keepdims=True)


def _kabsch(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Batched R minimising sum |B_i - R A_i|^2: A, B (..., N, 3) -> (..., 3, 3)."""
    M = np.swapaxes(B, -1, -2) @ A
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(U.shape[:-1])
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


def rotation_ransac(x_ref: np.ndarray, x_cur: np.ndarray, threshold_rad: float, seed: int = 0) -> RotationFit:
    """2-point RANSAC for a pure rotation on normalised coordinates (K^-1 x), then Kabsch on the
    inliers. The coarse model when matches are too few and too polluted for homographies
    (near convergence the motion is nearly a pure rotation, and 2 points need far fewer clean
    samples than the 4 of a homography)."""
    br, bc = _bearings(np.asarray(x_ref, np.float64)), _bearings(np.asarray(x_cur, np.float64))
    n = br.shape[0]
    if n < 2:
        raise TooFewFeaturesError(f"rotation: {n} correspondences, need >= 2")
    rng = np.random.default_rng(seed)
    best_count, best_R = -1, np.eye(3)
    # |R b_r - b_c|^2 = 2 - 2 b_c^T R b_r for unit bearings, and b_c^T R b_r = vec(R) . vec(b_c b_r^T):
    # one matrix product scores every sampled rotation on every correspondence.
    P = (bc[:, :, None] * br[:, None, :]).reshape(n, 9)
    min_dot = 1.0 - 0.5 * threshold_rad ** 2
    drawn, needed = 0, ROTATION_RANSAC_SAMPLES
    while drawn < min(needed, ROTATION_RANSAC_SAMPLES):
        i = rng.integers(0, n, size=(ROTATION_RANSAC_BATCH, 2))
        drawn += ROTATION_RANSAC_BATCH
        i = i[i[:, 0] != i[:, 1]]
        Rs = _kabsch(br[i], bc[i])                                    # (S,3,3)
        counts = (Rs.reshape(-1, 9) @ P.T > min_dot).sum(axis=1)
        k = int(np.argmax(counts))
        if counts[k] > best_count:
            best_count, best_R = int(counts[k]), Rs[k]
            w = best_count / n
            # samples for a clean pair with 99% confidence (standard RANSAC bound); w = 0 (no
            # sample explains even itself, e.g. 2 coincident bearings) must not divide by log(1)
            clean = min(1.0 - 1e-12, max(1e-12, 1.0 - w * w))
            needed = int(min(ROTATION_RANSAC_SAMPLES, np.ceil(np.log(0.01) / np.log(clean)))) if w < 1 else 1
    inl = np.linalg.norm(br @ best_R.T - bc, axis=1) < threshold_rad
    for _ in range(3):
        if inl.sum() < 2:
            break
        best_R = _kabsch(br[inl], bc[inl])
        inl = np.linalg.norm(br @ best_R.T - bc, axis=1) < threshold_rad
    return RotationFit(best_R, inl)


def normal_from_aux(H_aux_ref: np.ndarray, K: np.ndarray, aux_baseline: np.ndarray) -> np.ndarray | None:
    """Plane normal (ref frame) from the homography ref -> aux of a known pure translation.

    The aux camera sits at ``aux_baseline`` in the ref frame with the same orientation
    (X_aux = X_ref - b), so G = K^-1 H K = s (I - b m^T) with m = n / d; the middle singular
    value of I + u v^T is 1, which fixes s. Returns n (unit, pointing away from the camera) or
    None when the baseline is zero or the homography carries no plane information.
    """
    b = np.asarray(aux_baseline, np.float64).reshape(3)
    nb = float(b @ b)
    if nb < 1e-18:
        return None
    G = np.linalg.inv(K) @ np.asarray(H_aux_ref, np.float64) @ K
    G = G / np.linalg.svd(G, compute_uv=False)[1]
    if np.linalg.det(G) < 0:
        G = -G
    m = -(G - np.eye(3)).T @ b / nb
    nm = float(np.linalg.norm(m))
    if nm < 1e-12:
        return None
    n = m / nm
    return n if n[2] > 0 else -n
