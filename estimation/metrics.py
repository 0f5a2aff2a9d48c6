"""Alignment metrics: the paper's average feature distance (AFD, Eq. 21) and, where the true
relative pose is known (the twin), the true image displacement.

AFD as the baseline's authors compute it (docs/METHOD.md): SIFT on both images, Lowe ratio 0.7, the
matches that also pass a 2 px RANSAC homography, and the mean L2 distance between matched
keypoints, in full-resolution pixels. Plain SIFT (not RootSIFT) as in their code.
"""
from __future__ import annotations

import cv2
import numpy as np

from .camera_model import Intrinsics
from .errors import InputError, TooFewFeaturesError
from .features import FeatureConfig, MatchConfig, extract_features, match_features

# docs/METHOD.md (baseline code): ratio 0.7 and a 2 px homography RANSAC.
AFD_RATIO = 0.7
AFD_RANSAC_PX = 2.0
# OpenCV's default SIFT contrast threshold, as the baseline used it.
AFD_CONTRAST = 0.04
MIN_AFD_MATCHES = 4


def afd(image_a: np.ndarray, image_b: np.ndarray, working_max_side: int = 1920,
        ransac_px: float = AFD_RANSAC_PX) -> float:
    """Mean distance (full-res pixels) of SIFT matches between two images that fit one homography.

    ``working_max_side``: SIFT runs at this size (coordinates are mapped back to full
    resolution); ``ransac_px`` is in full-resolution pixels. Raises TooFewFeaturesError when
    fewer than MIN_AFD_MATCHES matches survive.
    """
    cfg = FeatureConfig(working_max_side=working_max_side, max_features=0, root_sift=False,
                        contrast_threshold=AFD_CONTRAST, min_features=MIN_AFD_MATCHES, supply_per_cell=0)
    fa = extract_features(image_a, config=cfg)
    fb = extract_features(image_b, config=cfg)
    m = match_features(fa, fb, MatchConfig(ratio=AFD_RATIO, mutual=False))
    if len(m) < MIN_AFD_MATCHES:
        raise TooFewFeaturesError(f"afd: {len(m)} SIFT matches, need >= {MIN_AFD_MATCHES}")
    pa, pb = fa.keypoints[m.idx_a], fb.keypoints[m.idx_b]
    cv2.setRNGSeed(0)
    _, mask = cv2.findHomography(pa, pb, cv2.RANSAC, ransac_px)
    keep = np.asarray(mask).reshape(-1).astype(bool) if mask is not None else np.zeros(len(m), bool)
    if keep.sum() < MIN_AFD_MATCHES:
        raise TooFewFeaturesError(f"afd: {int(keep.sum())} matches fit a homography, need >= {MIN_AFD_MATCHES}")
    return float(np.mean(np.linalg.norm(pa[keep] - pb[keep], axis=1)))


def project_px(X_cam: np.ndarray, intrinsics: Intrinsics) -> np.ndarray:
    """Nx3 camera-frame points (metres, Z > 0) -> Nx2 full-resolution pixels, with the
    intrinsics' lens distortion when it has one."""
    X = np.asarray(X_cam, dtype=np.float64).reshape(-1, 3)
    if not intrinsics.has_distortion:
        return intrinsics.project(X)
    uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intrinsics.K, intrinsics.dist)
    return uv.reshape(-1, 2)


def image_displacement_px(X_ref: np.ndarray, R_cur_ref: np.ndarray, t_cur_ref: np.ndarray,
                          intrinsics: Intrinsics) -> float:
    """True image displacement: mean shift (full-resolution px) of the reference's points between
    their image in the reference camera and in the current one.

    ``X_ref``: Nx3 points in the reference camera frame (metres), e.g. the visible surface at
    the reference pose; ``R_cur_ref``, ``t_cur_ref``: T_cur_ref (X_cur = R X_ref + t, metres),
    the true relative pose. Both images use ``intrinsics`` (distortion included). Points that
    fall behind the current camera are dropped; InputError if none is left."""
    X = np.asarray(X_ref, dtype=np.float64).reshape(-1, 3)
    X_cur = X @ np.asarray(R_cur_ref, dtype=np.float64).T + np.asarray(t_cur_ref, dtype=np.float64).reshape(1, 3)
    keep = (X[:, 2] > 0) & (X_cur[:, 2] > 0)
    if not keep.any():
        raise InputError("image displacement: no reference point in front of both cameras")
    d = project_px(X_cur[keep], intrinsics) - project_px(X[keep], intrinsics)
    return float(np.mean(np.linalg.norm(d, axis=1)))


def points_from_depth(depth: np.ndarray, intrinsics: Intrinsics, step: int = 8) -> np.ndarray:
    """Mx3 camera-frame points (metres) of every ``step``-th pixel centre of a depth map (camera-
    frame Z per full-resolution pixel; non-finite or <= 0: nothing there), lens distortion undone."""
    h, w = depth.shape[:2]
    v, u = np.mgrid[0:h:step, 0:w:step]
    z = np.asarray(depth, dtype=np.float64)[v, u].ravel()
    ok = np.isfinite(z) & (z > 0)
    uv = np.stack([u.ravel()[ok], v.ravel()[ok]], axis=1).astype(np.float64)
    if intrinsics.has_distortion:
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), intrinsics.K, intrinsics.dist,
                                 criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)).reshape(-1, 2)
    else:
        xy = (np.c_[uv, np.ones(len(uv))] @ intrinsics.K_inv.T)[:, :2]
    return np.c_[xy * z[ok, None], z[ok]]
