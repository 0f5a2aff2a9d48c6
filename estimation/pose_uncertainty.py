"""Uncertainty of a metric pose T_cur_ref fitted to the reference's metric points (pure computation).

Frames: the pose maps reference-camera points to the current camera, X_cur = R X_ref + t (metres);
its parameters are (r, t) with r = Rodrigues(R) (radians) and t (metres), the order of
cv2.projectPoints' Jacobian columns.

Two parts, added: the least-squares covariance sigma^2 (J^T J)^-1 of the reprojection fit (random
keypoint noise), and a delete-one-block jackknife over spatial blocks of the image (what differs
between parts of the scene: SIFT keypoints shifted by a new light, a plane with a wrong depth,
matches on a surface that moved). The second is what the first misses; neither sees a bias shared
by the whole image, so the stop rule built on it (acr_policy) is a necessary check, not a proof.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .errors import TooFewFeaturesError, numerical_errors
from .scale import PNP_INLIER_PX, reference_points, refine_metric_pose

# Spatial blocks of the jackknife: a BLOCK_GRID x BLOCK_GRID grid over the inliers' quantiles,
# blocks with fewer than MIN_BLOCK_POINTS merged away; fewer than MIN_BLOCKS: no jackknife term.
BLOCK_GRID = 3
MIN_BLOCK_POINTS = 6
MIN_BLOCKS = 3
MIN_POINTS = 8


@dataclass(frozen=True)
class PoseCovariance:
    """Covariance of (r, t) of a metric T_cur_ref: ``cov`` (6,6) = ``cov_fit`` + ``cov_blocks``;
    ``sigma_px``: the fit's residual sigma; ``n_points``/``n_blocks``: inliers and jackknife blocks."""

    cov: np.ndarray
    cov_fit: np.ndarray
    cov_blocks: np.ndarray
    sigma_px: float
    n_points: int
    n_blocks: int

    @property
    def sigma_rotation_rad(self) -> float:
        """RMS length of the rotation error (sqrt of the trace of its 3x3 block)."""
        return float(np.sqrt(max(np.trace(self.cov[:3, :3]), 0.0)))

    @property
    def sigma_translation_m(self) -> float:
        return float(np.sqrt(max(np.trace(self.cov[3:, 3:]), 0.0)))

    def samples(self, R_cur_ref: np.ndarray, t_cur_ref_m: np.ndarray, n: int,
                seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
        """``n`` poses (R, t) T_cur_ref drawn from N((r, t), cov), deterministic for a seed."""
        rng = np.random.default_rng(seed)
        w, V = np.linalg.eigh(0.5 * (self.cov + self.cov.T))
        L = V * np.sqrt(np.clip(w, 0.0, None))
        r0 = cv2.Rodrigues(np.asarray(R_cur_ref, dtype=np.float64))[0].reshape(3)
        t0 = np.asarray(t_cur_ref_m, dtype=np.float64).reshape(3)
        out = []
        for z in rng.standard_normal((n, 6)):
            d = L @ z
            out.append((cv2.Rodrigues(r0 + d[:3])[0], t0 + d[3:]))
        return out


def _blocks(px: np.ndarray) -> np.ndarray:
    """Block id per point on a BLOCK_GRID^2 grid of the points' own quantiles (equal counts per
    row/column of the grid); small blocks get id -1 (kept in every fit)."""
    edges = np.linspace(0.0, 1.0, BLOCK_GRID + 1)[1:-1]
    cx = np.searchsorted(np.quantile(px[:, 0], edges), px[:, 0])
    cy = np.searchsorted(np.quantile(px[:, 1], edges), px[:, 1])
    ids = cy * BLOCK_GRID + cx
    counts = np.bincount(ids, minlength=BLOCK_GRID * BLOCK_GRID)
    return np.where(counts[ids] >= MIN_BLOCK_POINTS, ids, -1)


@numerical_errors("pose uncertainty")
def metric_pose_covariance(pts_ref: np.ndarray, pts_cur: np.ndarray, K: np.ndarray, D_ref: np.ndarray,
                           R_cur_ref: np.ndarray, t_cur_ref_m: np.ndarray,
                           inlier_px: float = PNP_INLIER_PX) -> PoseCovariance:
    """Covariance of the metric T_cur_ref = (R_cur_ref, t_cur_ref_m) (X_cur = R X_ref + t, metres)
    given the reference pixels ``pts_ref`` with metric depth ``D_ref`` and their current pixels
    ``pts_cur`` (undistorted, full resolution). TooFewFeaturesError below MIN_POINTS inliers."""
    K = np.asarray(K, dtype=np.float64)
    X, q = reference_points(pts_ref, pts_cur, K, D_ref)
    R = np.asarray(R_cur_ref, dtype=np.float64)
    t = np.asarray(t_cur_ref_m, dtype=np.float64).reshape(3)
    r = cv2.Rodrigues(R)[0]
    proj, J = cv2.projectPoints(X, r, t.reshape(3, 1), K, None)
    res = proj.reshape(-1, 2) - q
    keep = np.linalg.norm(res, axis=1) <= inlier_px
    n = int(keep.sum())
    if n < MIN_POINTS:
        raise TooFewFeaturesError(f"pose uncertainty: {n} points reproject within {inlier_px} px, need {MIN_POINTS}")
    Jk = J.reshape(-1, 2, J.shape[1])[keep][:, :, :6].reshape(-1, 6)
    rk = res[keep].reshape(-1)
    sigma2 = float(rk @ rk) / max(2 * n - 6, 1)
    info = Jk.T @ Jk
    cov_fit = sigma2 * np.linalg.pinv(info)
    Xk, qk = X[keep], q[keep]
    ref_px = (Xk / Xk[:, 2:]) @ K.T
    ids = _blocks(ref_px[:, :2])
    present = [b for b in np.unique(ids) if b >= 0]
    cov_blocks = np.zeros((6, 6))
    if len(present) >= MIN_BLOCKS:
        thetas = []
        for b in present:
            sel = ids != b
            Rb, tb, _ = refine_metric_pose(Xk[sel], qk[sel], K, R, t, inlier_px)
            thetas.append(np.r_[cv2.Rodrigues(Rb)[0].reshape(3), tb])
        th = np.array(thetas)
        d = th - th.mean(axis=0)
        B = len(present)
        cov_blocks = (B - 1) / B * (d.T @ d)
    return PoseCovariance(cov_fit + cov_blocks, cov_fit, cov_blocks, float(np.sqrt(sigma2)), n,
                          len(present) if len(present) >= MIN_BLOCKS else 0)
