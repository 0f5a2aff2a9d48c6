"""Triangulation of the reference's keypoints from survey views taken by pure stage translations.

Frames: every survey view k is the reference camera translated, X_k = X_ref + t_k (metres, the
reference camera frame; R = I because a stage translation is a camera translation whatever the
hand-eye, docs/METHOD.md and the paper's Eq. 13). The stage gives |t_k| (the commanded ee
translation's length); the direction comes from the images: per view from its own matches, then
all views together through the one rotation R_cam_ee that maps the commanded ee translations to
those directions (the hand-eye rotation, unknown to the controller, is the same for every view).
Depth D is the camera-frame Z of X_ref = D K^-1 q_ref.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .errors import TooFewFeaturesError, numerical_errors
from .scale import MAX_DEPTH_M, MIN_DEPTH_M, epipolar_distance_px, translation_direction_pure

log = logging.getLogger(__name__)

# A view's own direction and the jointly fitted R_cam_ee t_ee must agree within this angle, else
# the view's own direction is kept (our choice: a stage that does not translate straight, or a
# direction estimate ruined by few matches, shows up here; measured agreement on the twin < 0.5 deg).
DIRECTION_AGREEMENT_RAD = np.deg2rad(3.0)
# Gauss-Newton rounds of the per-point depth and its outlier rounds (our choice).
DEPTH_GN_ROUNDS = 3
OUTLIER_ROUNDS = 2
# Degrees of freedom the pooled keypoint noise counts for in each point's sigma (our choice).
POOL_WEIGHT = 2.0


@dataclass(frozen=True)
class ViewMotion:
    """One survey view's camera motion: X_k = X_ref + t_cam_m (reference camera frame, metres)."""

    t_cam_m: np.ndarray
    t_ee_m: np.ndarray          # the commanded stage translation (ee frame, metres)
    n_matches: int
    own_direction_cam: np.ndarray   # the direction from this view's matches alone (unit)


@dataclass(frozen=True)
class TriangulatedPoints:
    """Reference keypoints with depth: ``idx`` into the reference Features, ``depth_m`` (N,)
    camera-frame Z, ``sigma_m`` (N,) its 1-sigma from the triangulation geometry and the
    reprojection residuals, ``n_views`` survey views that observed each, ``residual_px`` rms."""

    idx: np.ndarray
    depth_m: np.ndarray
    sigma_m: np.ndarray
    n_views: np.ndarray
    residual_px: np.ndarray


def rays(pts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,2) undistorted pixels -> (N,3) rays with unit Z (X = D ray)."""
    h = np.column_stack([np.asarray(pts, np.float64), np.ones(len(pts))])
    return h @ np.linalg.inv(np.asarray(K, np.float64)).T


def rotation_from_directions(src: np.ndarray, dst: np.ndarray, weights: np.ndarray) -> np.ndarray | None:
    """R minimising sum w |R src_i - dst_i|^2 (Kabsch), unit vectors; None when the src directions
    span one line only (the rotation about it is then unobservable)."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if len(src) < 2 or np.linalg.matrix_rank(src, tol=0.05) < 2:
        return None
    H = (src * np.asarray(weights, np.float64)[:, None]).T @ dst
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    return Vt.T @ D @ U.T


@numerical_errors("survey motions")
def view_motions(pts_ref: list[np.ndarray], pts_view: list[np.ndarray], t_ee_m: list[np.ndarray],
                 K: np.ndarray) -> tuple[list[ViewMotion], np.ndarray | None]:
    """Camera translations of the survey views (X_k = X_ref + t_k, reference camera frame) from each
    view's matches (``pts_ref[k]`` <-> ``pts_view[k]``, undistorted full-res pixels) and the
    commanded stage translations ``t_ee_m[k]`` (ee frame). Returns the motions and R_cam_ee (None
    when the commanded translations span one line only: per-view directions are used then)."""
    own, counts = [], []
    for a, b in zip(pts_ref, pts_view):
        t_dir, inl = translation_direction_pure(a, b, K)
        own.append(t_dir)
        counts.append(int(inl.sum()))
    lengths = [float(np.linalg.norm(t)) for t in t_ee_m]
    R = rotation_from_directions(np.array([np.asarray(t) / s for t, s in zip(t_ee_m, lengths)]), np.array(own),
                                 np.sqrt(np.asarray(counts, np.float64)))
    out = []
    for t_ee, s, d, n in zip(t_ee_m, lengths, own, counts):
        direction = d
        if R is not None:
            joint = R @ (np.asarray(t_ee, np.float64) / s)
            if np.arccos(np.clip(joint @ d, -1.0, 1.0)) <= DIRECTION_AGREEMENT_RAD:
                direction = joint
            else:
                log.warning("survey: view at ee %s mm disagrees with the joint direction by %.1f deg; its own is used",
                            np.round(np.asarray(t_ee) * 1e3, 1), np.degrees(np.arccos(np.clip(joint @ d, -1, 1))))
        out.append(ViewMotion(direction * s, np.asarray(t_ee, np.float64), n, d))
    return out, R


def _project(D: np.ndarray, u: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of X = D u + t and their derivative with respect to D: (N,2) each."""
    X = D[:, None] * u + t
    z = X[:, 2:3]
    f = np.array([K[0, 0], K[1, 1]])
    q = X[:, :2] / z * f + K[:2, 2]
    dq = (u[:, :2] * z - X[:, :2] * u[:, 2:3]) / z ** 2 * f
    return q, dq


@numerical_errors("survey triangulation")
def triangulate(pts_ref_all: np.ndarray, obs: list[tuple[np.ndarray, np.ndarray]], motions: list[ViewMotion],
                K: np.ndarray, *, max_residual_px: float, prior_sigma_px: float) -> TriangulatedPoints:
    """Depth of every reference keypoint seen by at least one survey view.

    ``pts_ref_all``: (N,2) undistorted reference pixels; ``obs[k]`` = (reference keypoint indices,
    (M,2) undistorted pixels in view k). Per point: linear least squares on all its views, Gauss-
    Newton on the pixel reprojection error, views beyond ``max_residual_px`` dropped. sigma_D =
    s / sqrt(sum |dq/dD|^2), s the keypoints' pooled residual rms (at least ``prior_sigma_px``)
    combined with the point's own rms by its degrees of freedom."""
    K = np.asarray(K, np.float64)
    N, V = len(pts_ref_all), len(motions)
    u = rays(pts_ref_all, K)
    Q = np.full((V, N, 2), np.nan)
    for k, (idx, q) in enumerate(obs):
        Q[k, idx] = q
        t = motions[k].t_cam_m
        # Epipolar gate with the known motion: matches off their line are wrong matches.
        bad = epipolar_distance_px(pts_ref_all[idx], q, K, np.eye(3), t) > max_residual_px
        Q[k, idx[bad]] = np.nan
    seen = np.isfinite(Q[..., 0])
    T = np.array([m.t_cam_m for m in motions])
    for _ in range(OUTLIER_ROUNDS + 1):
        # Linear: x_k (D + t_z) = D u_x + t_x in normalized coordinates -> D a = b per coordinate.
        xn = (Q - K[:2, 2]) / np.array([K[0, 0], K[1, 1]])
        a = u[None, :, :2] - xn                                     # (V,N,2)
        b = xn * T[:, None, 2:3] - T[:, None, :2]
        w = seen[..., None].astype(np.float64)
        num = np.nansum(np.where(w > 0, a * b, 0.0), axis=(0, 2))
        den = np.nansum(np.where(w > 0, a * a, 0.0), axis=(0, 2))
        with np.errstate(divide="ignore", invalid="ignore"):
            D = num / den
        for _ in range(DEPTH_GN_ROUNDS):
            J2 = np.zeros(N)
            Jr = np.zeros(N)
            for k in range(V):
                q, dq = _project(D, u, T[k], K)
                r = np.where(seen[k][:, None], Q[k] - q, 0.0)
                dq = np.where(seen[k][:, None], dq, 0.0)
                J2 += np.sum(dq * dq, axis=1)
                Jr += np.sum(dq * r, axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                D = D + np.where(J2 > 0, Jr / J2, np.nan)
        res = np.full((V, N), np.nan)
        for k in range(V):
            q, _ = _project(D, u, T[k], K)
            res[k] = np.where(seen[k], np.linalg.norm(Q[k] - q, axis=1), np.nan)
        drop = seen & ~(res <= max_residual_px)
        if not drop.any():
            break
        seen &= ~drop
    n_views = seen.sum(axis=0)
    J2 = np.zeros(N)
    for k in range(V):
        _, dq = _project(D, u, T[k], K)
        J2 += np.where(seen[k], np.sum(dq * dq, axis=1), 0.0)
    dof = np.maximum(2 * n_views - 1, 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(np.nansum(np.where(seen, res, 0.0) ** 2, axis=0) / np.maximum(dof, 1))
        # The keypoints' noise, measured on every point with spare observations (their residuals'
        # pooled rms), shrunk towards by each point's own rms by its degrees of freedom.
        pooled = float(np.sqrt(np.sum(np.where(dof > 0, rms ** 2 * dof, 0.0)) / max(int(dof.sum()), 1)))
        pooled = max(pooled, prior_sigma_px)
        s = np.sqrt((dof * rms ** 2 + POOL_WEIGHT * pooled ** 2) / (dof + POOL_WEIGHT))
        s = np.where(n_views >= 1, s, np.nan)
        sigma = s / np.sqrt(J2)
    ok = (n_views >= 1) & np.isfinite(D) & (D > MIN_DEPTH_M) & (D < MAX_DEPTH_M) & np.isfinite(sigma) & (J2 > 0)
    if int(ok.sum()) < 3:
        raise TooFewFeaturesError(f"survey: {int(ok.sum())} reference keypoints triangulated, need 3")
    idx = np.flatnonzero(ok)
    return TriangulatedPoints(idx, D[ok], sigma[ok], n_views[ok].astype(np.int64), rms[ok])


