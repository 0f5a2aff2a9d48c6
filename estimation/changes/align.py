"""Residual alignment of the reference onto the current image, per plane or by one homography.

Frames: ``H_cur_ref`` maps full-resolution reference pixels to current pixels (x_cur ~ H x_ref).
Per plane: each reference plane region is warped by its own homography; pixels no plane covers
use the global homography. Without any geometry the global homography is fitted to SIFT matches.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError, TooFewFeaturesError
from ..features import FeatureConfig, MatchConfig, extract_features, match_features
from ..types import Features, PlaneSegmentation

# RANSAC threshold of the fallback homography (full-res px): the residual loop leaves < 1 px on
# planar sites; 2 px keeps the matches of slightly non-planar relief.
RANSAC_PX = 2.0
# Fewest inliers for a homography we trust (global or per plane); a plane below it uses the global one.
MIN_INLIERS = 20
# Plane borders are masked over this many full-res px: two warps meet there (occlusion edges).
BORDER_PX = 3


@dataclass(frozen=True)
class PlaneWarp:
    """One reference plane (label in the reference PlaneSegmentation) and its H_cur_ref."""

    label: int
    H_cur_ref: np.ndarray


@dataclass(frozen=True)
class Alignment:
    """The reference as seen from the current camera, at working resolution.

    ``ref_in_cur``: the reference image warped into the current frame; ``valid``: bool, where a
    reference pixel landed; ``border``: bool, plane borders (not comparable); ``H_cur_ref``: the
    global homography (full-res px); ``per_plane``: number of planes warped by their own H.
    """

    ref_in_cur: np.ndarray
    valid: np.ndarray
    border: np.ndarray
    H_cur_ref: np.ndarray
    per_plane: int


def _S(scale: float) -> np.ndarray:
    """Full-res -> working pixels (pixel-centre convention, as Intrinsics.scaled)."""
    return np.array([[scale, 0, 0.5 * scale - 0.5], [0, scale, 0.5 * scale - 0.5], [0, 0, 1.0]])


def fit_homography(x_ref: np.ndarray, x_cur: np.ndarray) -> tuple[np.ndarray, int] | None:
    """H_cur_ref by RANSAC on (N,2) full-res correspondences, or None under MIN_INLIERS inliers."""
    if len(x_ref) < MIN_INLIERS:
        return None
    H, inl = cv2.findHomography(np.asarray(x_ref, np.float64), np.asarray(x_cur, np.float64),
                                cv2.USAC_MAGSAC, RANSAC_PX, maxIters=5000, confidence=0.9999)
    if H is None or inl is None or int(inl.sum()) < MIN_INLIERS:
        return None
    return H / H[2, 2], int(inl.sum())


def register_homography(ref: np.ndarray, cur: np.ndarray, ref_features: Features | None = None,
                        cur_features: Features | None = None, with_inliers: bool = False):
    """H_cur_ref (full-res px) from RootSIFT matches (with its number of inliers if
    ``with_inliers``); TooFewFeaturesError when none is trusted."""
    fr = ref_features if ref_features is not None else extract_features(ref, None, FeatureConfig())
    fc = cur_features if cur_features is not None else extract_features(cur, None, FeatureConfig())
    m = match_features(fr, fc, MatchConfig(ratio=0.8, mutual=True))
    fit = fit_homography(fr.points[m.idx_a], fc.points[m.idx_b])
    if fit is None:
        raise TooFewFeaturesError(f"changes: no homography between the images ({len(m)} matches, "
                                  f"need {MIN_INLIERS} consistent ones)")
    return fit if with_inliers else fit[0]


def plane_warps_from_matches(x_ref: np.ndarray, x_cur: np.ndarray, planes: PlaneSegmentation | None
                             ) -> tuple[np.ndarray, list[PlaneWarp]]:
    """(global H_cur_ref, per-plane warps) from inlier correspondences of the final pose
    (full-res px) grouped by the reference plane they fall on. TooFewFeaturesError without a
    global homography."""
    fit = fit_homography(x_ref, x_cur)
    if fit is None:
        raise TooFewFeaturesError(f"changes: {len(x_ref)} correspondences give no homography")
    warps = []
    if planes is not None:
        lab = planes.label_of(x_ref)
        for k in planes.plane_ids():
            sel = lab == k
            f = fit_homography(x_ref[sel], x_cur[sel])
            if f is not None:
                warps.append(PlaneWarp(k, f[0]))
    return fit[0], warps


def align(ref_work: np.ndarray, cur_shape: tuple[int, int], scale: float, H_cur_ref: np.ndarray,
          planes: PlaneSegmentation | None = None, warps: list[PlaneWarp] | tuple = ()) -> Alignment:
    """Warp the working-resolution reference into the current working frame (see Alignment)."""
    H = np.asarray(H_cur_ref, np.float64)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)) or abs(np.linalg.det(H)) < 1e-12:
        raise InputError("changes: H_cur_ref must be a finite invertible 3x3 matrix")
    h, w = cur_shape
    S = _S(scale)
    Hw = S @ H @ np.linalg.inv(S)
    flags = cv2.INTER_LINEAR
    out = cv2.warpPerspective(ref_work, Hw, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    ones = np.full(ref_work.shape[:2], 255, np.uint8)
    valid = cv2.warpPerspective(ones, Hw, (w, h), flags=cv2.INTER_NEAREST) > 0
    border = np.zeros((h, w), bool)
    if planes is not None and warps:
        # Reference labels at working resolution, then each warped plane overwrites its pixels.
        lab_ref = cv2.resize(planes.labels.astype(np.int16), (ref_work.shape[1], ref_work.shape[0]),
                             interpolation=cv2.INTER_NEAREST)
        lab_cur = cv2.warpPerspective(lab_ref, Hw, (w, h), flags=cv2.INTER_NEAREST)
        for pw in warps:
            Hk = S @ np.asarray(pw.H_cur_ref, np.float64) @ np.linalg.inv(S)
            mk = cv2.warpPerspective((lab_ref == pw.label).astype(np.uint8), Hk, (w, h),
                                     flags=cv2.INTER_NEAREST) > 0
            if not mk.any():
                continue
            wk = cv2.warpPerspective(ref_work, Hk, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)
            out[mk] = wk[mk]
            lab_cur[mk] = pw.label
        r = max(1, int(round(BORDER_PX * scale)))
        k = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        border = cv2.dilate(lab_cur, k) != cv2.erode(lab_cur, k)
    return Alignment(out, valid, border, H, len(warps))
