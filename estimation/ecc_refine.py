"""Direct (pixel) refinement of one plane's homography by ECC on locally normalised images.

Frames: ``H_cur_ref`` maps undistorted full-resolution reference pixels to current pixels.
ECC (cv2.findTransformECC, MOTION_HOMOGRAPHY) maximises the zero-mean normalised correlation of
the warped current image with the reference inside the plane's mask; it is invariant to gain and
bias, and local normalisation (subtract a Gaussian mean, divide by the local standard deviation)
removes slow shading too (docs/METHOD.md "Where the accuracy is lost"). The result is handed back as
virtual correspondences (a grid of reference points of the plane and their images under the
refined H), so the joint refinement treats it like matches. Distortion is ignored here: the
images are used as they are, so this stage is meant for undistorted (or distortion-free) input.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from .features import to_grey_u8

log = logging.getLogger(__name__)

# Working size of ECC (longest side, px): ECC cost grows with pixels; 960 px keeps it ~0.1 s per
# plane and the warp precision (~0.05 working px) is still 0.3 full-res px at 5760 wide.
ECC_MAX_SIDE = 960
# Local-normalisation scale (working px): large enough to keep texture, small enough to remove
# the shading gradient across a facade.
LN_SIGMA = 4.0
ECC_ITERS = 50
ECC_EPS = 1e-6
# Gaussian pre-filter of findTransformECC (its gaussFiltSize).
ECC_GAUSS = 3
# ECC correlation below this is not trusted (the warp may have drifted).
ECC_MIN_CC = 0.3
# ECC may move no grid point by more than this (full-res px at 1920) from the feature homography.
ECC_MAX_SHIFT_PX_AT_1920 = 3.0
# Plane masks are eroded by this many working px: ECC near an occlusion edge sees another surface
# in the current image (the mask lives in the reference).
ECC_ERODE_PX = 8
# Virtual correspondences per plane.
GRID_POINTS = 200


@dataclass(frozen=True)
class EccResult:
    H_cur_ref: np.ndarray
    cc: float
    x_ref_px: np.ndarray     # (P,2) grid of the plane in the reference (full-res px)
    x_cur_px: np.ndarray     # (P,2) their images under H_cur_ref


def local_normalise(image: np.ndarray, scale: float) -> np.ndarray:
    g = to_grey_u8(image)
    if scale != 1.0:
        g = cv2.resize(g, (round(g.shape[1] * scale), round(g.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    g = g.astype(np.float32)
    d = g - cv2.GaussianBlur(g, (0, 0), LN_SIGMA)
    v = cv2.GaussianBlur(d * d, (0, 0), LN_SIGMA)
    return d / np.sqrt(v + 1.0)


def _S(scale: float) -> np.ndarray:
    """Full-res -> working pixels (pixel-centre convention)."""
    return np.array([[scale, 0, 0.5 * scale - 0.5], [0, scale, 0.5 * scale - 0.5], [0, 0, 1.0]])


def refine_plane_ecc(ref_ln: np.ndarray, cur_ln: np.ndarray, scale: float, mask_work: np.ndarray,
                     H_cur_ref: np.ndarray, side: float, rng: np.random.Generator) -> EccResult | None:
    """ECC-refined H_cur_ref inside ``mask_work`` (uint8 at working size), or None if untrusted."""
    S = _S(scale)
    Hw = S @ H_cur_ref @ np.linalg.inv(S)
    Hw = (Hw / Hw[2, 2]).astype(np.float32)
    try:
        cc, Hw2 = cv2.findTransformECC(ref_ln, cur_ln, Hw, cv2.MOTION_HOMOGRAPHY,
                                       (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, ECC_ITERS, ECC_EPS),
                                       mask_work, ECC_GAUSS)
    except cv2.error as exc:
        log.debug("ECC did not converge: %s", exc)
        return None
    if not np.isfinite(cc) or cc < ECC_MIN_CC:
        return None
    H = np.linalg.inv(S) @ Hw2.astype(np.float64) @ S
    H /= H[2, 2]
    ys, xs = np.nonzero(mask_work)
    if xs.size < 4:
        return None
    pick = rng.choice(xs.size, size=min(GRID_POINTS, xs.size), replace=False)
    pw = np.c_[xs[pick], ys[pick]].astype(np.float64)
    pf = (pw + 0.5) / scale - 0.5
    q = pf @ H[:, :2].T + H[:, 2]
    q0 = pf @ H_cur_ref[:, :2].T + H_cur_ref[:, 2]
    cur = q[:, :2] / q[:, 2:3]
    shift = np.linalg.norm(cur - q0[:, :2] / q0[:, 2:3], axis=1)
    if np.max(shift) > ECC_MAX_SHIFT_PX_AT_1920 * side:
        return None
    return EccResult(H, float(cc), pf, cur)
