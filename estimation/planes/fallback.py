"""Fallback plane source: cluster the ref <-> cur matches themselves into homographies.

No auxiliary image and no model: the matches between the view and its partner (the other image
of the pose problem, under another light) are split by multi_homography.fit_homographies, and
each cluster's keypoints grow a region in *both* images (same cluster ids, so plane k of the
view corresponds to plane k of the partner by construction). Under a pure rotation every plane
induces the same homography and the whole scene is one plane - which is all a rotation needs.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..camera_model import Intrinsics
from ..errors import InputError, numerical_errors
from ..types import Matches, PlaneSegmentation, View
from .base import PlaneConfig, PlaneSource, erode, label_scale, label_shape
from .multi_homography import HomographyModels, clean_labels, fit_homographies, seed_labels


class FallbackPlaneSource(PlaneSource):
    name = "fallback"

    def __init__(self, config: PlaneConfig) -> None:
        self.config = config

    @numerical_errors("fallback planes")
    def segment(self, view: View, intrinsics: Intrinsics, *, partner: View | None = None,
                matches: Matches | None = None) -> PlaneSegmentation:
        if partner is None or matches is None:
            raise InputError("planes: the fallback source needs partner and matches (idx_a -> view, idx_b -> partner)")
        seg, _, _ = segment_pair(view, partner, matches, intrinsics, self.config)
        return seg


def segment_pair(view: View, partner: View, matches: Matches, intrinsics: Intrinsics,
                 config: PlaneConfig, partner_intrinsics: Intrinsics | None = None,
                 ) -> tuple[PlaneSegmentation, PlaneSegmentation, HomographyModels]:
    """Eroded segmentations of the view and of the partner from the same clusters, and the
    models (``H[k]`` maps view points to partner points, undistorted full-res pixels, label k+1)."""
    fa, fb = view.features, partner.features
    if len(matches) and (matches.idx_a.max() >= len(fa) or matches.idx_b.max() >= len(fb)):
        raise InputError("planes: matches index outside the view's or the partner's features")
    pi = partner_intrinsics or intrinsics
    thr = config.inlier_threshold(intrinsics.width, intrinsics.height)
    models = fit_homographies(fa.points[matches.idx_a], fb.points[matches.idx_b], thr, config)
    def one(intr: Intrinsics, kp: np.ndarray) -> PlaneSegmentation:
        s = label_scale(intr.width, intr.height, config.label_max_side)
        if models.n_models == 0:
            labels = np.zeros(label_shape(intr.width, intr.height, s), np.int16)
        else:
            labels = clean_labels(seed_labels(kp, models.assignment, intr.width, intr.height, s, config), config)
        return erode(PlaneSegmentation(labels, s, "fallback"), config.erosion_px)

    # The two views on the rig's two cores: the label work is OpenCV, which releases the GIL
    # (1920 px: 0.12 s for both views in sequence).
    with ThreadPoolExecutor(2) as pool:
        f_view = pool.submit(one, intrinsics, fa.keypoints[matches.idx_a])
        seg_partner = one(pi, fb.keypoints[matches.idx_b])
        seg_view = f_view.result()
    return seg_view, seg_partner, models
