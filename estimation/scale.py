"""Absolute scale from a known stage translation (paper section 3.3 and its appendix).

Convention: a pair (a, b) with a the earlier/reference view and b the current one, and the
relative pose T_b_a: X_b = R_b_a X_a + t_dir_b_a * S, t_dir a unit vector and S >= 0 metres.

Per correspondence, with u_a = K^-1 q_a, u_b = K^-1 q_b, Q_a = u_a D_a and
Q_b' = R^T (u_b D_b - t_dir S), the residual Q_a - Q_b' = u_a D_a - v D_b + w S with
v = R^T u_b, w = R^T t_dir. Setting the gradient of 1/2 |Q_a - Q_b'|^2 to zero gives the
appendix's block G = [[alpha, -beta, gamma], [-beta, delta, -epsilon], [gamma, -epsilon, zeta]]
on (D_a, D_b, S) with alpha = u_a.u_a, beta = u_a.v, gamma = u_a.w, delta = v.v, epsilon = v.w,
zeta = w.w (the appendix's signs hold in this convention). Stacking the N blocks, each with its own
(D_a, D_b) columns and the shared S column, gives the 3N x (2N+1) homogeneous system A y = 0.
Its smallest right singular vector y holds depth/scale *ratios* (Eqs. 12-15).

Solver: A^T A is an arrow matrix (2x2 diagonal blocks B_i plus a dense last row/column c, z), so
its smallest eigenvalue is the smallest root of the secular equation
f(lam) = z - lam - sum_i c_i^T (B_i - lam I)^-1 c_i, which lies in [0, min eig B_i) where f is
decreasing and concave: safeguarded Newton, O(N) per step. A dense SVD is kept as a test oracle.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import skew
from .errors import DegenerateGeometryError, InputError, numerical_errors, TooFewFeaturesError

# Correspondences farther than this from their epipolar line (pixels, image b) are dropped
# before solving: 20% outliers pulled the null vector by several percent in scale_bench.py.
DEFAULT_MAX_EPIPOLAR_PX = 2.0
# Depth plausibility for a heritage rig standing 0.3-200 m from the facade (our choice).
MIN_DEPTH_M = 0.05
MAX_DEPTH_M = 1000.0
# Per-point scales farther than this many robust sigmas (1.4826 MAD) from the median are
# dropped before the final median (our choice; Eq. 15 is a plain mean in the paper).
SCALE_OUTLIER_SIGMAS = 3.0
# Correspondences whose rotation-compensated rays differ by less than this (in pixels at the
# focal length) carry no depth information and are dropped (our choice: ~ the matching noise).
DEFAULT_MIN_PARALLAX_PX = 0.5
MIN_CORRESPONDENCES = 3
_NEWTON_MAX_ITER = 100
_MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class DepthScaleRatios:
    """Unit-norm minimal solution of the 3N x (2N+1) system, sign chosen so depths are positive.

    ``d_a``/``d_b``: (N,) ratios aligned with the input correspondences (nan where ``used`` is
    False); ``s``: the scale ratio (negative: the given t_dir points the wrong way);
    ``residual``: smallest singular value of the system of the used rows.
    """

    d_a: np.ndarray
    d_b: np.ndarray
    s: float
    residual: float
    used: np.ndarray


@dataclass(frozen=True)
class ScaleEstimate:
    """Absolute scale S (metres) of t_dir in T_b_a; ``spread``: robust relative spread of the
    per-point estimates (1.4826 MAD / |S|); ``n_used``: points that survived the checks."""

    S: float
    n_used: int
    spread: float


def _check_pairs(pts_a: np.ndarray, pts_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(pts_a, dtype=np.float64)
    b = np.asarray(pts_b, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or a.shape != b.shape:
        raise InputError(f"scale: points must be two (N,2) arrays of equal shape, got {a.shape} and {b.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise InputError("scale: points must be finite")
    return a, b


def _unit_t(t_dir: np.ndarray) -> np.ndarray:
    t = np.asarray(t_dir, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(t))
    if not np.isfinite(n) or n < 1e-12:
        raise DegenerateGeometryError("scale: translation direction is zero; scale is not observable")
    return t / n


def _rays(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    h = np.column_stack([pts, np.ones(len(pts))])
    return h @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T


def epipolar_distance_px(pts_a: np.ndarray, pts_b: np.ndarray, K: np.ndarray, R_b_a: np.ndarray,
                         t_dir_b_a: np.ndarray) -> np.ndarray:
    """Distance (pixels, image b) of each q_b from the epipolar line of q_a under T_b_a."""
    a, b = _check_pairs(pts_a, pts_b)
    K = np.asarray(K, dtype=np.float64)
    t = _unit_t(t_dir_b_a)
    K_inv = np.linalg.inv(K)
    E = skew(t) @ np.asarray(R_b_a, dtype=np.float64)
    F = K_inv.T @ E @ K_inv
    ha = np.column_stack([a, np.ones(len(a))])
    hb = np.column_stack([b, np.ones(len(b))])
    lines = ha @ F.T
    return np.abs(np.sum(lines * hb, axis=1)) / np.maximum(np.hypot(lines[:, 0], lines[:, 1]), 1e-300)


def parallax_rad(pts_a: np.ndarray, pts_b: np.ndarray, K: np.ndarray, R_b_a: np.ndarray) -> np.ndarray:
    """Angle between each ray of a and the rotation-compensated ray of b (radians)."""
    u_a = _rays(pts_a, K)
    v = _rays(pts_b, K) @ np.asarray(R_b_a, dtype=np.float64)
    cr = np.linalg.norm(np.cross(u_a, v), axis=1)
    return np.arctan2(cr, np.einsum("ij,ij->i", u_a, v))


def _blocks(u_a: np.ndarray, u_b: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N,3,3) appendix blocks G_i on (D_a, D_b, S)."""
    v = u_b @ R        # rows R^T u_b
    w = R.T @ t
    alpha = np.einsum("ij,ij->i", u_a, u_a)
    beta = np.einsum("ij,ij->i", u_a, v)
    gamma = u_a @ w
    delta = np.einsum("ij,ij->i", v, v)
    epsilon = v @ w
    zeta = np.full(len(u_a), float(w @ w))
    G = np.empty((len(u_a), 3, 3))
    G[:, 0, 0], G[:, 0, 1], G[:, 0, 2] = alpha, -beta, gamma
    G[:, 1, 0], G[:, 1, 1], G[:, 1, 2] = -beta, delta, -epsilon
    G[:, 2, 0], G[:, 2, 1], G[:, 2, 2] = gamma, -epsilon, zeta
    return G


def _arrow_parts(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Normal matrix of stacked (N,3,3) row blocks: B_i (N,2,2), c_i (N,2), z."""
    N_i = np.einsum("nki,nkj->nij", rows, rows)
    return N_i[:, :2, :2], N_i[:, :2, 2], float(N_i[:, 2, 2].sum())


def _smallest_arrow_eigvec(B: np.ndarray, c: np.ndarray, z: float) -> tuple[np.ndarray, float]:
    """Smallest eigenpair of the arrow matrix [[blockdiag(B), c], [c^T, z]] in O(N)."""
    p, q, r = B[:, 0, 0], B[:, 0, 1], B[:, 1, 1]
    mu_min = float(np.min(0.5 * (p + r) - np.hypot(0.5 * (p - r), q)))
    scale = max(z, float(np.max(p + r)), 1e-300)

    def solve(lam: float) -> tuple[np.ndarray, float, float]:
        pl, rl = p - lam, r - lam
        det = pl * rl - q * q
        x0 = -(rl * c[:, 0] - q * c[:, 1]) / det     # x_i = -(B_i - lam)^-1 c_i (s = 1)
        x1 = -(-q * c[:, 0] + pl * c[:, 1]) / det
        f = z - lam + float(np.sum(c[:, 0] * x0 + c[:, 1] * x1))
        fp = -1.0 - float(np.sum(x0 * x0 + x1 * x1))
        return np.column_stack([x0, x1]), f, fp

    lo, hi = -1e-12 * scale, mu_min
    lam = 0.0 if hi > 0 else 0.5 * (lo + hi)
    x = np.zeros((len(B), 2))
    for _ in range(_NEWTON_MAX_ITER):
        x, f, fp = solve(lam)
        if f > 0:
            lo = lam
        else:
            hi = lam
        step = -f / fp
        new = lam + step
        if not lo < new < hi:
            new = 0.5 * (lo + hi)
        if abs(new - lam) <= 4e-16 * scale:
            lam = new
            break
        lam = new
    # A point without parallax pins the root next to its own pole (lam <= min eig B_i): its
    # ratios are then meaningless but the others' stay right (bias ~ lam / eig B_j), so only
    # non-finite results are refused here; parallax filtering happens before.
    x, f, _ = solve(lam)
    if not np.all(np.isfinite(x)):
        raise DegenerateGeometryError("scale: no separated smallest eigenvalue (scale not observable)")
    y = np.concatenate([x.reshape(-1), [1.0]])
    return y / np.linalg.norm(y), lam


def dense_system(rows: np.ndarray) -> np.ndarray:
    """The stacked 3N x (2N+1) matrix (test oracle only: O(N^2) memory)."""
    n = len(rows)
    A = np.zeros((3 * n, 2 * n + 1))
    for i in range(n):
        A[3 * i:3 * i + 3, 2 * i:2 * i + 2] = rows[i, :, :2]
        A[3 * i:3 * i + 3, 2 * n] = rows[i, :, 2]
    return A


@numerical_errors("depth/scale")
def solve_depth_scale(pts_a: np.ndarray, pts_b: np.ndarray, K: np.ndarray, R_b_a: np.ndarray,
                      t_dir_b_a: np.ndarray, *, max_epipolar_px: float | None = DEFAULT_MAX_EPIPOLAR_PX,
                      min_parallax_px: float | None = DEFAULT_MIN_PARALLAX_PX,
                      method: str = "arrow") -> DepthScaleRatios:
    """Depth/scale ratios for matched undistorted pixels (N,2) of views a and b under T_b_a.

    The system stacks the appendix's Gram blocks G_i (as published).
    ``method``: "arrow" (O(N)) or "dense" (SVD oracle, small N only). ``max_epipolar_px`` and
    ``min_parallax_px`` (None: off) select the correspondences used; the others get nan ratios.
    """
    a, b = _check_pairs(pts_a, pts_b)
    R = np.asarray(R_b_a, dtype=np.float64)
    t = _unit_t(t_dir_b_a)
    used = np.ones(len(a), dtype=bool)
    if max_epipolar_px is not None:
        used = epipolar_distance_px(a, b, K, R, t) <= max_epipolar_px
    if min_parallax_px is not None:
        used &= parallax_rad(a, b, K, R) >= min_parallax_px / float(np.asarray(K)[0, 0])
    if int(used.sum()) < MIN_CORRESPONDENCES:
        raise TooFewFeaturesError(f"scale: {int(used.sum())} correspondences consistent with the pose, "
                                  f"need {MIN_CORRESPONDENCES}")
    rows = _blocks(_rays(a[used], K), _rays(b[used], K), R, t)
    if method == "arrow":
        y, _ = _smallest_arrow_eigvec(*_arrow_parts(rows))
        xs = np.column_stack([y[0:-1:2], y[1:-1:2], np.full(len(rows), y[-1])])
        residual = float(np.linalg.norm(np.einsum("nij,nj->ni", rows, xs)))   # |A y|, O(N)
    elif method == "dense":
        _, sv, Vt = np.linalg.svd(dense_system(rows), full_matrices=False)
        y, residual = Vt[-1], float(sv[-1])
    else:
        raise InputError(f"scale: unknown method '{method}' (known: arrow, dense)")
    d_a_used, d_b_used = y[0:-1:2], y[1:-1:2]
    if np.median(d_a_used) < 0:      # the null vector's sign is arbitrary: depths are positive
        y = -y
        d_a_used, d_b_used = -d_a_used, -d_b_used
    d_a = np.full(len(a), np.nan)
    d_b = np.full(len(a), np.nan)
    d_a[used], d_b[used] = d_a_used, d_b_used
    return DepthScaleRatios(d_a, d_b, float(y[-1]), residual, used)


def sparse_depth(ratios: DepthScaleRatios, S_known: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 13: metric depths D = d * S/s of both views (nan where unused), S_known in metres."""
    if not np.isfinite(S_known) or S_known <= 0:
        raise InputError(f"scale: known translation must be positive metres, got {S_known}")
    if abs(ratios.s) < 1e-15:
        raise DegenerateGeometryError("scale: scale ratio s is zero; depth is not observable")
    k = S_known / ratios.s
    return ratios.d_a * k, ratios.d_b * k


def _plausible(D: np.ndarray) -> np.ndarray:
    return np.isfinite(D) & (D >= MIN_DEPTH_M) & (D <= MAX_DEPTH_M)


@numerical_errors("reference depth")
def reference_depth(ratios_ref_0: DepthScaleRatios, ref_idx: np.ndarray, cur0_idx: np.ndarray,
                    depth0_idx: np.ndarray, depth0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 14: D_ref = D0 * d_ref / d0 at reference keypoints matched in both pairs.

    ``ref_idx``/``cur0_idx``: keypoint indices of the (ref, I0) correspondences the ratios were
    solved for; ``depth0_idx``/``depth0``: metric depths at I0 keypoints from the (I0, I_init)
    pair. Returns (reference keypoint indices, metres) for the L <= J points that join.
    """
    ref_idx = np.asarray(ref_idx, dtype=np.int64)
    cur0_idx = np.asarray(cur0_idx, dtype=np.int64)
    if len(ref_idx) != len(ratios_ref_0.d_a) or len(cur0_idx) != len(ref_idx):
        raise InputError("scale: index arrays must align with the (ref, I0) ratios")
    lookup = dict(zip(np.asarray(depth0_idx, dtype=np.int64).tolist(), np.asarray(depth0, dtype=np.float64).tolist()))
    D0 = np.array([lookup.get(int(k), np.nan) for k in cur0_idx])
    with np.errstate(invalid="ignore", divide="ignore"):
        D_ref = D0 * ratios_ref_0.d_a / ratios_ref_0.d_b
    keep = ratios_ref_0.used & _plausible(D_ref) & _plausible(D0) & (ratios_ref_0.d_b > 0)
    return ref_idx[keep], D_ref[keep]


def _robust_center(values: np.ndarray) -> tuple[float, float, int]:
    med = float(np.median(values))
    mad = _MAD_TO_SIGMA * float(np.median(np.abs(values - med)))
    if mad > 0:
        keep = np.abs(values - med) <= SCALE_OUTLIER_SIGMAS * mad
        values = values[keep]
        med = float(np.median(values))
        mad = _MAD_TO_SIGMA * float(np.median(np.abs(values - med)))
    return med, mad, int(len(values))


def iteration_scale(ratios: DepthScaleRatios, D_ref: np.ndarray) -> ScaleEstimate:
    """Eq. 15 with a robust average: S = median_p(s * D_ref_p / d_ref_p) (our choice: median
    after a 3-sigma MAD cut, as 20% outliers move the paper's plain mean by tens of percent).

    ``D_ref``: (N,) metric reference depths aligned with the correspondences of ``ratios`` (nan
    where unknown). Points with non-positive ratios or implausible depths are rejected. A
    negative S means the pose's t_dir points against the depths.
    """
    D_ref = np.asarray(D_ref, dtype=np.float64).reshape(-1)
    if D_ref.shape != ratios.d_a.shape:
        raise InputError(f"scale: D_ref has {D_ref.size} values for {ratios.d_a.size} correspondences")
    ok = ratios.used & _plausible(D_ref) & (ratios.d_a > 0) & (ratios.d_b > 0)
    if not ok.any():
        raise TooFewFeaturesError("scale: no correspondence with a known, plausible reference depth")
    S_p = ratios.s * D_ref[ok] / ratios.d_a[ok]
    S, mad, n = _robust_center(S_p)
    return ScaleEstimate(S, n, mad / abs(S) if S != 0 else float("inf"))


def scale_from_reference_depth(pts_ref: np.ndarray, pts_cur: np.ndarray, K: np.ndarray, R_cur_ref: np.ndarray,
                               t_dir_cur_ref: np.ndarray, D_ref: np.ndarray,
                               max_epipolar_px: float | None = DEFAULT_MAX_EPIPOLAR_PX) -> ScaleEstimate:
    """Alternative to Eq. 15 (our addition): with D_ref fixed, each point's residual
    u_ref D_ref - v D_cur + w S = 0 is a 3x2 least-squares problem in (D_cur, S); S is the robust
    median of the per-point solutions. Stays well posed as S -> 0, where the homogeneous system
    loses its separated null vector.
    """
    a, b = _check_pairs(pts_ref, pts_cur)
    D_ref = np.asarray(D_ref, dtype=np.float64).reshape(-1)
    if D_ref.shape != (len(a),):
        raise InputError(f"scale: D_ref has {D_ref.size} values for {len(a)} correspondences")
    R = np.asarray(R_cur_ref, dtype=np.float64)
    t = _unit_t(t_dir_cur_ref)
    ok = _plausible(D_ref)
    if max_epipolar_px is not None:
        ok &= epipolar_distance_px(a, b, K, R, t) <= max_epipolar_px
    if not ok.any():
        raise TooFewFeaturesError("scale: no correspondence with a known, plausible reference depth")
    u_a, v = _rays(a[ok], K), _rays(b[ok], K) @ R
    w = R.T @ t
    rhs = -u_a * D_ref[ok][:, None]
    # Normal equations of [-v, w] [D_cur, S]^T = rhs per point, closed form 2x2.
    vv = np.einsum("ij,ij->i", v, v)
    vw = v @ w
    ww = float(w @ w)
    vr = -np.einsum("ij,ij->i", v, rhs)
    wr = rhs @ w
    det = vv * ww - vw * vw
    good = det > 1e-12 * vv * ww           # w along the ray: S unobservable from that point
    if not good.any():
        raise DegenerateGeometryError("scale: translation is along every viewing ray")
    S_p = (vw[good] * vr[good] + vv[good] * wr[good]) / det[good]
    D_cur = (ww * vr[good] + vw[good] * wr[good]) / det[good]
    S_p = S_p[_plausible(D_cur)]
    if S_p.size == 0:
        raise TooFewFeaturesError("scale: no point with a plausible current depth")
    S, mad, n = _robust_center(S_p)
    return ScaleEstimate(S, n, mad / max(abs(S), 1e-300))


@numerical_errors("pure translation")
def translation_direction_pure(pts_a: np.ndarray, pts_b: np.ndarray, K: np.ndarray, *,
                               max_epipolar_px: float = DEFAULT_MAX_EPIPOLAR_PX, iterations: int = 200,
                               seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Unit t_dir_b_a of a pure translation (R_b_a = I, e.g. a stage translation): each pair gives
    t . (u_a x u_b) = 0. Two-point RANSAC, least-squares refit on the inliers, and the sign fixed by
    positive depths. Returns (t_dir_b_a, inlier mask)."""
    a, b = _check_pairs(pts_a, pts_b)
    if len(a) < 2 * MIN_CORRESPONDENCES:
        raise TooFewFeaturesError(f"scale: {len(a)} correspondences for a translation direction, need "
                                  f"{2 * MIN_CORRESPONDENCES}")
    n = np.cross(_rays(a, K), _rays(b, K))
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    rng = np.random.default_rng(seed)
    best, best_count = None, -1
    I = np.eye(3)
    for _ in range(iterations):
        i, j = rng.choice(len(a), 2, replace=False)
        t = np.cross(n[i], n[j])
        if np.linalg.norm(t) < 1e-9:
            continue
        inl = epipolar_distance_px(a, b, K, I, t) <= max_epipolar_px
        if inl.sum() > best_count:
            best, best_count = inl, int(inl.sum())
    if best is None or best_count < MIN_CORRESPONDENCES:
        raise DegenerateGeometryError("scale: no translation direction explains the correspondences")
    for _ in range(2):
        _, _, Vt = np.linalg.svd(n[best], full_matrices=False)
        t = Vt[-1]
        best = epipolar_distance_px(a, b, K, I, t) <= max_epipolar_px
    ratios = solve_depth_scale(a[best], b[best], K, I, t, max_epipolar_px=None)
    if ratios.s < 0:
        t = -t
    return t, best


# Reprojection threshold of the metric-pose refinement (pixels), and its rounds (our choice).
PNP_INLIER_PX = 2.0
PNP_ROUNDS = 3
PNP_RANSAC_ITERATIONS = 300   # EPnP minimal sets; ~1e-6 miss rate at 50 % outliers (our choice)


def reference_points(pts_ref: np.ndarray, pts_cur: np.ndarray, K: np.ndarray,
                      D_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Metric reference points X_ref = K^-1 q_ref D_ref and their current pixels, for the
    plausible depths only; TooFewFeaturesError below 6."""
    a, b = _check_pairs(pts_ref, pts_cur)
    D_ref = np.asarray(D_ref, dtype=np.float64).reshape(-1)
    if D_ref.shape != (len(a),):
        raise InputError(f"scale: D_ref has {D_ref.size} values for {len(a)} correspondences")
    ok = _plausible(D_ref)
    if int(ok.sum()) < 6:
        raise TooFewFeaturesError(f"scale: {int(ok.sum())} points with reference depth for a metric pose, need 6")
    return _rays(a[ok], K) * D_ref[ok][:, None], b[ok]


@numerical_errors("metric pose")
def metric_pose_from_reference_depth(pts_ref: np.ndarray, pts_cur: np.ndarray, K: np.ndarray, D_ref: np.ndarray,
                                     R_cur_ref: np.ndarray, t_cur_ref_m: np.ndarray,
                                     inlier_px: float = PNP_INLIER_PX) -> tuple[np.ndarray, np.ndarray, int]:
    """Metric T_cur_ref by Levenberg-Marquardt on the reprojection error of the reference points
    X_ref = K^-1 q_ref D_ref into the current image, started at (R_cur_ref, t_cur_ref_m) (our
    addition, docs/METHOD.md "PnP on the reference's metric geometry"). Near convergence the parallax is
    proportional to the remaining translation, so depth errors barely matter and no translation
    direction has to be chosen (a homography near a pure rotation gives none).
    Returns (R_cur_ref, t_cur_ref in metres, inliers used)."""
    X, q = reference_points(pts_ref, pts_cur, K, D_ref)
    return refine_metric_pose(X, q, np.asarray(K, dtype=np.float64), R_cur_ref, t_cur_ref_m, inlier_px)


def refine_metric_pose(X: np.ndarray, q: np.ndarray, K: np.ndarray, R_cur_ref: np.ndarray,
                        t_cur_ref_m: np.ndarray, inlier_px: float) -> tuple[np.ndarray, np.ndarray, int]:
    """LM on the reprojection of X (reference frame, metres) onto q, re-selecting the points
    within inlier_px each round; returns (R_cur_ref, t_cur_ref in metres, inliers)."""
    import cv2

    rvec = cv2.Rodrigues(np.asarray(R_cur_ref, dtype=np.float64))[0]
    tvec = np.asarray(t_cur_ref_m, dtype=np.float64).reshape(3, 1).copy()
    keep = np.ones(len(X), dtype=bool)
    for _ in range(PNP_ROUNDS):
        if int(keep.sum()) < 6:
            raise TooFewFeaturesError(f"scale: {int(keep.sum())} points reproject within {inlier_px} px")
        rvec, tvec = cv2.solvePnPRefineLM(X[keep], q[keep], K, None, rvec, tvec)
        proj, _ = cv2.projectPoints(X, rvec, tvec, K, None)
        keep = np.linalg.norm(proj.reshape(-1, 2) - q, axis=1) <= inlier_px
    R = cv2.Rodrigues(rvec)[0]
    return R, tvec.reshape(3), int(keep.sum())


@numerical_errors("PnP")
def metric_pose_pnp(pts_ref: np.ndarray, pts_cur: np.ndarray, K: np.ndarray, D_ref: np.ndarray,
                    inlier_px: float = PNP_INLIER_PX) -> tuple[np.ndarray, np.ndarray, int]:
    """Metric T_cur_ref from scratch: RANSAC PnP of the reference points X_ref = K^-1 q_ref D_ref
    against their current pixels, then the LM refinement above. Unlike the homography
    decomposition it needs no translation direction and has no two-fold ambiguity, so it serves
    as the cross-check for large steps (docs/METHOD.md: "PnP on the reference's metric geometry").
    Returns (R_cur_ref, t_cur_ref in metres, inliers used)."""
    import cv2

    X, q = reference_points(pts_ref, pts_cur, K, D_ref)
    K = np.asarray(K, dtype=np.float64)
    found, rvec, tvec, inl = cv2.solvePnPRansac(X, q, K, None, iterationsCount=PNP_RANSAC_ITERATIONS,
                                                reprojectionError=inlier_px, confidence=0.999,
                                                flags=cv2.SOLVEPNP_EPNP)
    if not found or inl is None or len(inl) < 6:
        raise DegenerateGeometryError("scale: RANSAC PnP on the reference depth found no consistent pose")
    inl = inl.reshape(-1)
    R0 = cv2.Rodrigues(rvec)[0]
    # Refine on the RANSAC inliers only (LM over the outliers would be pulled away), then count
    # every point that the refined pose reprojects within inlier_px.
    R, t, _ = refine_metric_pose(X[inl], q[inl], K, R0, tvec.reshape(3), inlier_px)
    proj = (X @ R.T + t) @ K.T
    n = int(np.sum(np.linalg.norm(proj[:, :2] / proj[:, 2:] - q, axis=1) <= inlier_px))
    return R, t, n


def metric_pose_with_fallback(pts_ref: np.ndarray, pts_cur: np.ndarray, K: np.ndarray, D_ref: np.ndarray,
                              R_cur_ref: np.ndarray, t_cur_ref_m: np.ndarray,
                              inlier_px: float = PNP_INLIER_PX) -> tuple[np.ndarray, np.ndarray, int, str]:
    """``metric_pose_from_reference_depth`` from the start (R_cur_ref, t_cur_ref_m); when it keeps
    too few points (a start far off, or many wrong matches pulling the first round: "0 points
    reproject within 2 px" at 9-11 m), RANSAC PnP on the same reference depth, which
    needs no start and no translation direction. The reference depth is the survey's when the
    reference has one (daemon/inspection.py capture_reference), so the fallback rests on the
    survey's depth. Returns (R_cur_ref, t_cur_ref in metres, inliers, how it was obtained)."""
    try:
        R, t, n = metric_pose_from_reference_depth(pts_ref, pts_cur, K, D_ref, R_cur_ref, t_cur_ref_m, inlier_px)
        return R, t, n, "metric refine"
    except TooFewFeaturesError as exc:
        R, t, n = metric_pose_pnp(pts_ref, pts_cur, K, D_ref, inlier_px)
        return R, t, n, f"metric refine failed ({exc}) -> PnP on reference depth"
