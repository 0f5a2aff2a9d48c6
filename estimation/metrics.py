"""Alignment metric of the paper: average feature distance (AFD, Eq. 21).

As the baseline's authors compute it (NOTES.md): SIFT on both images, Lowe ratio 0.7, the
matches that also pass a 2 px RANSAC homography, and the mean L2 distance between matched
keypoints, in full-resolution pixels. Plain SIFT (not RootSIFT) as in their code.
"""
from __future__ import annotations

import cv2
import numpy as np

from .errors import TooFewFeaturesError
from .features import FeatureConfig, MatchConfig, extract_features, match_features

# NOTES.md (baseline code): ratio 0.7 and a 2 px homography RANSAC.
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
                        contrast_threshold=AFD_CONTRAST, min_features=MIN_AFD_MATCHES)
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
