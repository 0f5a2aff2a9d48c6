"""Baseline relative-pose estimators the paper compares against (Table 2): 5-point and De-H.

Frames: both return T_cur_ref (X_cur = R_cur_ref X_ref + t_cur_ref), unit t, on undistorted
full-resolution pixels (``Features.points``).

``five_point``: the 5pt-ACR pose as its authors' public code computes it (docs/METHOD.md: SIFT, ratio
0.7, cv2.findEssentialMat RANSAC prob 0.999 threshold 1.0, cv2.recoverPose over the whole image)
except that recoverPose gets a large distanceThresh: its default drops points beyond 50 x the
baseline and flips t at random at rig distances (docs/METHOD.md trap).
``deh``: one homography over the whole image and its decomposition, selected ORB-SLAM-style.
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from .camera_model import Intrinsics
from .errors import DegenerateGeometryError, numerical_errors, TooFewFeaturesError
from .features import MatchConfig, match_features
from .homography_pose import decompose_homography, fit_homography, select_hypothesis
from .types import Features, RelativePose

# docs/METHOD.md, the baseline's code: Lowe ratio 0.7, RANSAC probability 0.999, threshold 1.0 px.
BASELINE_RATIO = 0.7
ESSENTIAL_PROB = 0.999
ESSENTIAL_THRESHOLD_PX = 1.0
# recoverPose's distanceThresh in units of the baseline: far larger than any rig scene depth ratio.
RECOVER_POSE_DISTANCE = 1.0e6
# De-H homography threshold (full-res pixels at 1920 px wide; scaled with the image).
DEH_THRESHOLD_PX_AT_1920 = 2.0
MIN_BASELINE_MATCHES = 8

BASELINE_MATCH = MatchConfig(ratio=BASELINE_RATIO, mutual=False)


def _matched(ref: Features, cur: Features, what: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    m = match_features(ref, cur, BASELINE_MATCH)
    if len(m) < MIN_BASELINE_MATCHES:
        raise TooFewFeaturesError(f"{what}: {len(m)} SIFT matches between the images, need >= {MIN_BASELINE_MATCHES}")
    return ref.points[m.idx_a], cur.points[m.idx_b], m.idx_a, m.idx_b


@numerical_errors("5pt")
def five_point(ref: Features, cur: Features, intrinsics: Intrinsics) -> RelativePose:
    """5-point + RANSAC + recoverPose over all matches: T_cur_ref with unit t."""
    t0 = time.perf_counter()
    pr, pc, ia, ib = _matched(ref, cur, "5pt")
    cv2.setRNGSeed(0)
    E, mask = cv2.findEssentialMat(pr, pc, intrinsics.K, method=cv2.RANSAC, prob=ESSENTIAL_PROB,
                                   threshold=ESSENTIAL_THRESHOLD_PX)
    if E is None or mask is None or E.shape != (3, 3):
        raise DegenerateGeometryError(f"5pt: no unique essential matrix from {len(pr)} matches")
    # distanceThresh must be a keyword: positionally OpenCV 5 binds the overload without it (R=...),
    # keeping the default 50 x baseline that drops every point of a 3 m scene seen after 40 mm.
    res = cv2.recoverPose(E, pr, pc, intrinsics.K, distanceThresh=RECOVER_POSE_DISTANCE, mask=mask.copy())
    n_inl, R, t, mask2 = res[:4]      # (retval, R, t, mask[, triangulatedPoints])
    inl = np.asarray(mask2).reshape(-1) > 0
    if int(n_inl) < 5:
        raise DegenerateGeometryError(f"5pt: only {int(n_inl)} matches pass the chirality check")
    t = np.asarray(t, np.float64).reshape(3)
    return RelativePose(np.asarray(R, np.float64), t / np.linalg.norm(t), "5pt", len(pr), 0,
                        time.perf_counter() - t0, ia[inl], ib[inl])


@numerical_errors("deh")
def deh(ref: Features, cur: Features, intrinsics: Intrinsics) -> RelativePose:
    """One homography over the whole image, decomposed: T_cur_ref with unit t or zeros.

    When the clear-winner rule refuses, the baseline still answers: it takes the best score,
    ties broken by the normal closest to the optical axis (a camera facing the facade).
    """
    t0 = time.perf_counter()
    pr, pc, ia, ib = _matched(ref, cur, "deh")
    thr = DEH_THRESHOLD_PX_AT_1920 * max(intrinsics.width, intrinsics.height) / 1920.0
    fit = fit_homography(pr, pc, thr)
    hyps = decompose_homography(fit.H_cur_ref, intrinsics.K, pr[fit.inliers], pc[fit.inliers])
    sel = select_hypothesis(hyps)
    if sel.index is not None:
        h = hyps[sel.index]
    else:
        vis = [x for x in hyps if x.visible] or hyps
        h = max(vis, key=lambda x: (round(x.score, 6), abs(x.normal_ref[2])))
    t = h.t_over_d
    nt = float(np.linalg.norm(t))
    return RelativePose(h.R_cur_ref, t / nt if nt > 0 else np.zeros(3), "deh", len(pr), 0,
                        time.perf_counter() - t0, ia[fit.inliers], ib[fit.inliers], pure_rotation=nt == 0,
                        diagnostics={"selection": sel.reason})
