"""Which planes are one plane to this motion under a light change (merge before decomposing).

Near-parallel planes (the twin's facade, recessed door and window panes, 4.4 m away) induce
homographies that differ by a fraction of a pixel for a 30 mm step, while a light change
shifts SIFT keypoints systematically by 0.5-1 px per region (measured on the twin under side
light: the true pose leaves mean residuals of 0.5 px on the facade and 1 px on the door). Fitted
separately, each small region's homography absorbs its shift into its own plane vector and the
shared translation direction goes 60-130 deg wrong, while one homography over all of them (De-H)
stays within 4-15 deg. A chi-square test cannot merge them (the shifts are significant, not
noise), so the test is in pixels: two planes merge when one homography over both costs each of
them less than ``merge_px`` (RMS, the size of a lighting shift) beyond its own homography.
Known limit: a homography bends over two side-by-side planes, so distinct planes pass too (a
40 deg wall 1 m nearer under a 100 mm step: 0.77 px; the rendered building's planes under
30 mm: 0.2-0.6 px); hence PoseConfig.merge_px_at_1920 defaults to off.
"""
from __future__ import annotations

import cv2
import numpy as np


def merge_excess_px(pr_a: np.ndarray, pc_a: np.ndarray, pr_b: np.ndarray, pc_b: np.ndarray) -> float:
    """The larger of the two planes' sqrt(RMS^2(union H) - RMS^2(own H)), cur-image pixels.

    Points are pixels (ref, cur) of each plane's inlier correspondences; inf when a fit fails.
    """
    H_u = _ls_homography(np.r_[pr_a, pr_b], np.r_[pc_a, pc_b])
    if H_u is None:
        return float("inf")
    worst = 0.0
    for pr, pc in ((pr_a, pc_a), (pr_b, pc_b)):
        H = _ls_homography(pr, pc)
        if H is None:
            return float("inf")
        excess = _ms(H_u, pr, pc) - _ms(H, pr, pc)
        worst = max(worst, float(np.sqrt(max(excess, 0.0))))
    return worst if np.isfinite(worst) else float("inf")


def _ls_homography(pr: np.ndarray, pc: np.ndarray) -> np.ndarray | None:
    if pr.shape[0] < 5:
        return None
    H, _ = cv2.findHomography(pr.astype(np.float64), pc.astype(np.float64), 0)
    return H if H is not None and np.all(np.isfinite(H)) else None


def _ms(H: np.ndarray, pr: np.ndarray, pc: np.ndarray) -> float:
    """Mean squared transfer error (pixels^2)."""
    q = np.c_[pr, np.ones(pr.shape[0])] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        e = q[:, :2] / q[:, 2:3] - pc
    m = float(np.mean(np.sum(e ** 2, axis=1)))
    return m if np.isfinite(m) else float("inf")
