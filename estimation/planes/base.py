"""Plane sources: the interface, their configuration, and erosion of plane regions.

A plane source turns one view into a ``PlaneSegmentation`` (estimation/types.py): an int16 label
image, 0 = no plane, stored at ``label_max_side`` resolution with ``scale`` = label / full-res.
The labels live on the image's own (distorted) pixel grid, so look them up with
``seg.label_of(features.keypoints)``; the homographies behind them act on ``features.points``.
"""
from __future__ import annotations

import abc
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..camera_model import Intrinsics
from ..errors import InputError
from ..types import Matches, PlaneSegmentation, View

SOURCES = ("two-view", "learned", "fallback")


@dataclass(frozen=True)
class PlaneConfig:
    """Parameters of the plane sources; every threshold named with its source.

    Robust fitting (shared by two-view and fallback):
    ``inlier_px_min`` / ``inlier_frac_of_side``: homography inlier threshold in full-res pixels,
    max(inlier_px_min, inlier_frac_of_side * max(w, h)) - about 2 px at the default 1920 px SIFT
    working resolution whatever the sensor size (SIFT keypoints are good to ~0.3 working px).
    ``min_model_inliers``: a plane needs this many matches (our choice: below ~15 a USAC
    homography from SIFT is unstable, and the pose helper rejects such planes anyway).
    ``max_models``: stop the sequential search after this many planes.
    ``refine_rounds``: reassignment + refit + merge rounds (Progressive-X-like polishing).
    ``merge_factor``: two models merge when the median transfer error of one's inliers under
    the other is below merge_factor * inlier threshold.
    ``spatial_weight``/``spatial_neighbours``/``spatial_rounds``: Potts weight on the k-NN graph of
    the matches when assigning them to models (PEARL / Graph-Cut RANSAC's spatial coherence:
    neighbouring keypoints usually lie on the same plane), 0 = per-match best residual only.
    ``proposals``/``proposal_patch``: homographies fitted to this many seeded neighbourhoods of
    ``proposal_patch`` matches, added to the sequential USAC models as candidates.
    Region growing (label image, at label resolution):
    ``photo_window_px``: box window of the photometric warp residual (two-view only).
    ``photo_ratio``: a pixel takes the photometrically best model only if its residual is below
    photo_ratio x the second best (else the nearest inlier decides).
    ``seed_reach_frac``: pixels farther than this fraction of the label-image diagonal from
    every inlier keypoint stay 0 (no evidence there).
    ``min_region_frac``: connected pieces smaller than this fraction of the image are dropped.
    """

    source: str = "two-view"
    erosion_px: float = 6.0
    model_path: str = ""
    label_max_side: int = 960
    inlier_px_min: float = 1.5
    inlier_frac_of_side: float = 1.0e-3
    min_model_inliers: int = 15
    max_models: int = 12
    refine_rounds: int = 3
    merge_factor: float = 1.0
    usac_max_iters: int = 5000
    usac_confidence: float = 0.999
    spatial_weight: float = 1.0
    spatial_neighbours: int = 8
    spatial_rounds: int = 5
    proposals: int = 200
    proposal_patch: int = 16
    photo_window_px: int = 11
    photo_ratio: float = 0.6
    seed_reach_frac: float = 0.08
    min_region_frac: float = 0.003

    def __post_init__(self) -> None:
        if self.source not in SOURCES:
            raise InputError(f"planes: unknown source '{self.source}' (known: {', '.join(SOURCES)})")
        if self.erosion_px < 0:
            raise InputError(f"planes: erosion_px must be >= 0, got {self.erosion_px}")
        if self.label_max_side < 32:
            raise InputError(f"planes: label_max_side must be >= 32, got {self.label_max_side}")
        if self.min_model_inliers < 4:
            raise InputError(f"planes: min_model_inliers must be >= 4, got {self.min_model_inliers}")
        if not 0.0 < self.photo_ratio <= 1.0:
            raise InputError(f"planes: photo_ratio must be in (0, 1], got {self.photo_ratio}")

    def inlier_threshold(self, width: int, height: int) -> float:
        return max(self.inlier_px_min, self.inlier_frac_of_side * max(width, height))


def label_scale(width: int, height: int, label_max_side: int) -> float:
    return min(1.0, label_max_side / float(max(width, height)))


def label_shape(width: int, height: int, scale: float) -> tuple[int, int]:
    return max(1, round(height * scale)), max(1, round(width * scale))


class PlaneSource(abc.ABC):
    """Segments one view into plane instances."""

    name: str = ""

    @abc.abstractmethod
    def segment(self, view: View, intrinsics: Intrinsics, *, partner: View | None = None,
                matches: Matches | None = None) -> PlaneSegmentation:
        """Plane labels of ``view``. ``matches.idx_a`` index ``view.features`` and
        ``matches.idx_b`` index ``partner.features`` (used by the fallback source only)."""


def erode(seg: PlaneSegmentation, radius_px: float) -> PlaneSegmentation:
    """Shrink every plane region by ``radius_px`` FULL-resolution pixels (also away from each other).

    Descriptors near plane borders mix two surfaces whose shading changes differently with
    the light (docs/METHOD.md): eroding keeps matches on one plane only.
    """
    if radius_px < 0:
        raise InputError(f"erode: radius_px must be >= 0, got {radius_px}")
    r = radius_px * seg.scale
    if r <= 0 or seg.labels.size == 0:
        return seg
    out = np.zeros_like(seg.labels)
    # A pixel stays when no pixel of a *different* label (or none) lies within r: a binary erosion
    # of each region on its own by the disc of integer offsets |d| <= r (the image border does not
    # erode). Same pixels as thresholding an exact distance transform at > r, 3x faster.
    R = int(np.floor(r))
    y, x = np.mgrid[-R:R + 1, -R:R + 1]
    disc = (x * x + y * y <= r * r).astype(np.uint8)
    for k in seg.plane_ids():
        inside = (seg.labels == k).astype(np.uint8)
        sl = bbox_slices(inside, R + 1)
        if sl is None:
            continue
        kept = cv2.erode(inside[sl], disc, borderType=cv2.BORDER_CONSTANT, borderValue=1)
        out[sl][kept > 0] = k
    return replace(seg, labels=out)


def bbox_slices(mask: np.ndarray, pad: int) -> tuple[slice, slice] | None:
    """Bounding box of the nonzero pixels grown by ``pad`` (clipped to the image), None if empty.

    Why: an exact distance transform restricted to this box equals the full one inside it (the
    nearest zero pixel of a point in the box, clamped to the box, is a zero of the 1-px ring or
    no farther), and the regions are much smaller than the image (1920 px pose: 66 full-image
    transforms were 0.19 s of 0.97 s).
    """
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None
    h, w = mask.shape
    return (slice(max(0, rows[0] - pad), min(h, rows[-1] + pad + 1)),
            slice(max(0, cols[0] - pad), min(w, cols[-1] + pad + 1)))


def resolution_check(view: View, intrinsics: Intrinsics) -> tuple[int, int]:
    """(width, height) of the view, checked against intrinsics and its features."""
    h, w = view.image.shape[:2]
    if (intrinsics.width, intrinsics.height) != (w, h):
        raise InputError(f"planes: image {w}x{h} does not match intrinsics {intrinsics.width}x{intrinsics.height}")
    f = view.features
    if (f.image_width, f.image_height) != (w, h):
        raise InputError(f"planes: features were extracted from a {f.image_width}x{f.image_height} image, view is {w}x{h}")
    return w, h
