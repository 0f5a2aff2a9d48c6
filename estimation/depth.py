"""Metric depth at points of the reference image: the one type the policy, the final stage, the
reference store and the recorder share.

Frames: depths are Z of the reference camera frame (metres along the optical axis); a point's
reference-frame position is X_ref = Z K^-1 [u, v, 1] with (u, v) its undistorted pixel.

Where depths come from: the reference's aux pair ("ref-aux", a pure stage translation of known
length, acr_policy.pure_translation_depth), the paper's initialization ("init", Eq. 14), the
reference survey ("survey", estimation/survey.py), or a twin's true depth ("oracle", tests and
benchmarks). The survey's dense depth (``ReferenceSurvey.depth_m``) is another thing: a raster on
the image's own distorted label grid with a plane label per pixel, that answers the depth of any
pixel; what it hands to the consumers (at the keypoints, or sampled on a grid) is a
``ReferenceDepth``.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .camera_model import Intrinsics
from .errors import InputError
from .types import Features


@dataclass(frozen=True)
class ReferenceDepth:
    """Reference points with metric depth.

    ``pts``: (N,2) undistorted full-resolution pixels of the reference image (as
    ``Features.points``); ``depth``: (N,) metres along the optical axis; ``sigma``: (N,) metres
    (1-sigma) or None; ``source``: where it came from ("ref-aux", "init", "survey", "oracle");
    ``idx``: (N,) indices into the reference Features when the points are its keypoints (the
    policy looks depths up by keypoint, the store persists them by index), None for points
    elsewhere (the survey's grid samples).
    """

    pts: np.ndarray
    depth: np.ndarray
    sigma: np.ndarray | None = None
    source: str = "ref-aux"
    idx: np.ndarray | None = None

    @staticmethod
    def at_keypoints(features: Features, idx: np.ndarray, depth_m: np.ndarray, source: str,
                     sigma_m: np.ndarray | None = None) -> "ReferenceDepth":
        """Depth at reference keypoints ``idx`` (indices into ``features``)."""
        idx = np.asarray(idx).reshape(-1)
        if not np.issubdtype(idx.dtype, np.integer) and idx.size:
            raise InputError(f"depth: keypoint indices must be integers, got {idx.dtype}")
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(features)):
            raise InputError(f"depth: keypoint indices outside the {len(features)} reference features")
        return ReferenceDepth(features.points[idx], depth_m, sigma_m, source, idx)

    @staticmethod
    def from_image_points(pts_px: np.ndarray, depth_m: np.ndarray, sigma_m: np.ndarray | None,
                          intrinsics: Intrinsics, source: str) -> "ReferenceDepth":
        """From pixels of the reference image's own (distorted) grid, e.g. the survey's dense
        depth (estimation/survey.py ReferenceSurvey.sample)."""
        return ReferenceDepth(undistort_points(np.asarray(pts_px, dtype=np.float64).reshape(-1, 2), intrinsics),
                              depth_m, sigma_m, source)

    def __post_init__(self) -> None:
        p = np.asarray(self.pts, dtype=np.float64).reshape(-1, 2)
        d = np.asarray(self.depth, dtype=np.float64).reshape(-1)
        if len(p) != len(d) or (self.sigma is not None and np.asarray(self.sigma).reshape(-1).shape != d.shape):
            raise InputError(f"depth: {len(p)} points, {len(d)} depths"
                             + ("" if self.sigma is None else f", {np.asarray(self.sigma).size} sigmas"))
        if self.idx is not None and np.asarray(self.idx).reshape(-1).shape != d.shape:
            raise InputError(f"depth: {len(d)} depths, {np.asarray(self.idx).size} keypoint indices")
        object.__setattr__(self, "pts", p)
        object.__setattr__(self, "depth", d)
        if self.idx is not None:
            object.__setattr__(self, "idx", np.asarray(self.idx).reshape(-1).astype(np.int64))

    def __len__(self) -> int:
        return int(self.depth.size)

    def lookup(self, ref_idx: np.ndarray) -> np.ndarray:
        """(P,) depths for the given reference keypoint indices, nan where unknown (all nan when
        the points are not keypoints)."""
        ref_idx = np.asarray(ref_idx, dtype=np.int64)
        out = np.full(len(ref_idx), np.nan)
        if self.idx is None or not len(self.idx):
            return out
        order = np.argsort(self.idx)
        sorted_idx = self.idx[order]
        pos = np.clip(np.searchsorted(sorted_idx, ref_idx), 0, len(sorted_idx) - 1)
        hit = sorted_idx[pos] == ref_idx
        out[hit] = self.depth[order][pos[hit]]
        return out


def undistort_points(pts: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """(N,2) distorted full-resolution pixels -> undistorted pixels of the same K."""
    if not intr.has_distortion:
        return pts
    xy = cv2.undistortPoints(pts.reshape(-1, 1, 2), intr.K, intr.dist,
                             criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)).reshape(-1, 2)
    return xy @ intr.K[:2, :2].T + intr.K[:2, 2]
