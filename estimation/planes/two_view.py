"""Two-view plane source: planes from the view and its auxiliary image (same light, small known
translation). Matches view <-> aux are split into homographies (multi_homography.py); each
plane's homography warps the aux image onto the view exactly where that plane is, so a
per-pixel photometric residual assigns textured pixels, and the nearest inlier keypoint fills
texture-poor ones. Parallel planes at similar depth induce nearly the same homography and come
out as one plane (see multi_homography.py).
"""
from __future__ import annotations

import logging

import cv2
import numpy as np

from ..camera_model import Intrinsics
from ..errors import InputError, numerical_errors
from ..features import MatchConfig, match_features, to_grey_u8, undistort_pixels
from ..types import Matches, PlaneSegmentation, View
from .base import PlaneConfig, PlaneSource, erode, label_scale, label_shape, resolution_check
from .multi_homography import HomographyModels, clean_labels, fit_homographies, model_hulls_full, seed_labels

log = logging.getLogger(__name__)

# High-pass of the photometric cue: subtracting a Gaussian blur (sigma in label pixels) removes
# slow shading and small exposure differences between the two shots.
HIGHPASS_SIGMA = 3.0
# A pixel counts as explained by a model when the warp residual is below this fraction of the
# local high-pass energy, and as textured when that energy exceeds TEXTURE_MIN grey levels.
PHOTO_EXPLAINED = 0.5
TEXTURE_MIN = 1.0
# Matching view <-> aux: same light, so the usual Lowe ratio (0.8) keeps few outliers.
AUX_MATCH = MatchConfig(ratio=0.8, mutual=True)


class TwoViewPlaneSource(PlaneSource):
    name = "two-view"

    def __init__(self, config: PlaneConfig) -> None:
        self.config = config

    @numerical_errors("two-view planes")
    def segment(self, view: View, intrinsics: Intrinsics, *, partner: View | None = None,
                matches: Matches | None = None) -> PlaneSegmentation:
        if view.aux is None:
            raise InputError("planes: the two-view source needs view.aux (auxiliary image under the same light)")
        w, h = resolution_check(view, intrinsics)
        resolution_check(view.aux, intrinsics)
        seg, _ = segment_two_view(view.image, view.aux.image, view.features, view.aux.features,
                                  intrinsics, self.config)
        return erode(seg, self.config.erosion_px)


def segment_two_view(image, aux_image, feat, feat_aux, intrinsics: Intrinsics,
                     config: PlaneConfig, matches: Matches | None = None) -> tuple[PlaneSegmentation, HomographyModels]:
    """Un-eroded segmentation of ``image`` and the homographies: ``models.H[k]`` maps undistorted
    full-res pixels of the view to the aux image on the plane labelled k + 1 (the aux camera
    shares K and the distortion). ``matches`` (idx_a -> feat, idx_b -> feat_aux) are computed
    with AUX_MATCH when not given."""
    w, h = intrinsics.width, intrinsics.height
    m = match_features(feat, feat_aux, AUX_MATCH) if matches is None else matches
    thr = config.inlier_threshold(w, h)
    models = fit_homographies(feat.points[m.idx_a], feat_aux.points[m.idx_b], thr, config)
    s = label_scale(w, h, config.label_max_side)
    shape = label_shape(w, h, s)
    if models.n_models == 0:
        log.info("two-view planes: no homography with %d inliers among %d matches", config.min_model_inliers, len(m))
        return PlaneSegmentation(np.zeros(shape, np.int16), s, "two-view"), models
    hulls = model_hulls_full(feat.keypoints[m.idx_a], models.assignment, shape, s, config)
    seeds = seed_labels(feat.keypoints[m.idx_a], models.assignment, w, h, s, config, hulls=hulls)
    labels = _photometric_labels(image, aux_image, models, hulls, seeds, intrinsics, s, config)
    return PlaneSegmentation(clean_labels(labels, config), s, "two-view"), models


def label_grey(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    g = to_grey_u8(image)
    if g.shape != shape:
        g = cv2.resize(g, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    g = g.astype(np.float32)
    return g - cv2.GaussianBlur(g, (0, 0), HIGHPASS_SIGMA)


def aux_maps(H: np.ndarray, und_full: tuple[np.ndarray, np.ndarray], intrinsics: Intrinsics, s: float,
              shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """remap() maps: label pixel of the view -> label pixel of the aux image under H (full-res,
    undistorted pixels view -> aux), re-distorted when the intrinsics have distortion."""
    X, Y = und_full
    # Element-wise (not an (N,2) @ (2,3) product): 5x faster on 600k pixels, measured.
    with np.errstate(divide="ignore", invalid="ignore"):
        w = H[2, 0] * X + H[2, 1] * Y + H[2, 2]
        qx = (H[0, 0] * X + H[0, 1] * Y + H[0, 2]) / w
        qy = (H[1, 0] * X + H[1, 1] * Y + H[1, 2]) / w
    if intrinsics.has_distortion:
        ok = np.isfinite(qx) & np.isfinite(qy)
        xn = np.c_[(qx[ok] - intrinsics.K[0, 2]) / intrinsics.K[0, 0],
                   (qy[ok] - intrinsics.K[1, 2]) / intrinsics.K[1, 1], np.ones(int(ok.sum()))]
        proj, _ = cv2.projectPoints(xn.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intrinsics.K, intrinsics.dist)
        proj = proj.reshape(-1, 2)
        qx[ok], qy[ok] = proj[:, 0], proj[:, 1]
    maps = []
    for q in (qx, qy):
        q = (q + 0.5) * s - 0.5
        maps.append(np.where(np.isfinite(q), q, -1e6).astype(np.float32).reshape(shape))
    return maps[0], maps[1]


def _photometric_labels(image, aux_image, models: HomographyModels, hulls: list[np.ndarray],
                        seeds: np.ndarray, intrinsics: Intrinsics, s: float, config: PlaneConfig) -> np.ndarray:
    shape = seeds.shape
    gv = label_grey(image, shape)
    ga = label_grey(aux_image, shape)
    ys, xs = np.mgrid[0:shape[0], 0:shape[1]]
    full = np.c_[xs.ravel(), ys.ravel()].astype(np.float64)
    full = (full + 0.5) / s - 0.5
    und = undistort_pixels(full, intrinsics)
    und = (np.ascontiguousarray(und[:, 0]), np.ascontiguousarray(und[:, 1]))
    win = (config.photo_window_px, config.photo_window_px)
    energy = cv2.boxFilter(np.abs(gv), -1, win)
    costs = np.full((models.n_models,) + shape, np.inf, np.float32)
    for k, H in enumerate(models.H):
        mx, my = aux_maps(H, und, intrinsics, s, shape)
        valid = cv2.remap(np.ones(shape, np.float32), mx, my, cv2.INTER_NEAREST, borderValue=0.0) > 0
        warped = cv2.remap(ga, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        c = cv2.boxFilter(np.abs(gv - warped), -1, win)
        c[~valid | (hulls[k] == 0)] = np.inf
        costs[k] = c
    order = np.argsort(costs, axis=0)
    best = order[0]
    c1 = np.take_along_axis(costs, order[:1], axis=0)[0]
    c2 = np.take_along_axis(costs, order[1:2], axis=0)[0] if models.n_models > 1 else np.full(shape, np.inf, np.float32)
    explained = np.isfinite(c1) & (c1 < PHOTO_EXPLAINED * energy)
    distinct = c1 < config.photo_ratio * c2
    textured = energy >= TEXTURE_MIN
    labels = np.zeros(shape, np.int16)
    labels[explained & distinct] = best[explained & distinct] + 1
    # Ambiguous between models (e.g. along the intersection line of two planes): nearest inlier.
    amb = explained & ~distinct
    labels[amb] = seeds[amb]
    # No texture to judge by: nearest inlier decides, within its reach.
    # No texture to judge by, or the aux camera does not see the pixel: nearest inlier decides.
    blind = ~textured | ~np.isfinite(c1)
    labels[blind] = seeds[blind]
    # Thin unexplained seams (the residual window straddling a plane border): close them with
    # the label of the nearest inlier when that label is already next to the seam.
    r = config.photo_window_px
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    seam = labels == 0
    for k in range(1, models.n_models + 1):
        near = cv2.dilate((labels == k).astype(np.uint8), kernel) > 0
        fill = seam & near & (seeds == k)
        labels[fill] = k
    return labels
