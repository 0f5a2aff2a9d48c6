"""Illumination-robust comparison cues between the aligned reference and the current image.

All arrays at working resolution, float32. Two cues, each tolerant to a residual misalignment
of ``shift_px`` (the best of the integer shifts within it is kept):
- structure: 1 - local normalised cross-correlation of locally normalised grey images (gain,
  bias and smooth shading cancel; texture must match);
- chroma: L1 difference of chromaticity (b, g, r) / (b + g + r), after a per-region colour
  balance (von Kries gains, median over the region): shadows and shading scale all channels
  alike and cancel, a new pigment, stain or lost paint does not.
"""
from __future__ import annotations

import cv2
import numpy as np


def blur(x: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(x, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)


def local_normalise(grey: np.ndarray, sigma: float, floor: float) -> np.ndarray:
    """(g - local mean) / local std in a Gaussian window; ``floor`` (grey levels^2) keeps flat
    regions from amplifying noise."""
    d = grey - blur(grey, sigma)
    return d / np.sqrt(blur(d * d, sigma) + floor)


def _shifts(r: int) -> list[tuple[int, int]]:
    return [(dx, dy) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]


def _shift(x: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """x moved by (dx, dy) px with edge replication (no wrap-around)."""
    if dx == 0 and dy == 0:
        return x
    h, w = x.shape[:2]
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(x, M, (w, h), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)


def structure_dissimilarity(ref_grey: np.ndarray, cur_grey: np.ndarray, ln_sigma: float, ncc_sigma: float,
                            floor: float, shift_px: int) -> np.ndarray:
    """1 - max over shifts of the windowed NCC of the locally normalised images, in [0, 2]."""
    a = local_normalise(ref_grey, ln_sigma, floor)
    b = local_normalise(cur_grey, ln_sigma, floor)
    bb = blur(b * b, ncc_sigma)
    best = None
    for dx, dy in _shifts(shift_px):
        a_s = _shift(a, dx, dy)
        ncc = blur(a_s * b, ncc_sigma) / np.sqrt(blur(a_s * a_s, ncc_sigma) * bb + 1e-3)
        best = ncc if best is None else np.maximum(best, ncc)
    return (1.0 - best).astype(np.float32)


def chromaticity(bgr: np.ndarray, eps: float) -> np.ndarray:
    return bgr / (bgr.sum(axis=2, keepdims=True) + eps)


def colour_gains(ref_bgr: np.ndarray, cur_bgr: np.ndarray, regions: np.ndarray, usable: np.ndarray,
                 eps: float) -> np.ndarray:
    """Per-pixel von Kries gains (HxWx3) mapping the reference chromaticity to the current
    one: the ratio of medians per region label (0 = everything not in a plane: one region)."""
    c_ref, c_cur = chromaticity(ref_bgr, eps), chromaticity(cur_bgr, eps)
    gains = np.ones_like(c_ref)
    for k in np.unique(regions):
        sel = (regions == k) & usable
        if sel.sum() < 100:
            sel = usable
        if not sel.any():
            continue
        g = np.median(c_cur[sel], axis=0) / np.maximum(np.median(c_ref[sel], axis=0), 1e-6)
        gains[regions == k] = g
    return gains


def chroma_dissimilarity(ref_bgr: np.ndarray, cur_bgr: np.ndarray, gains: np.ndarray, eps: float, sigma: float,
                         shift_px: int) -> np.ndarray:
    """min over shifts of |gains * chroma(ref) - chroma(cur)|_1, smoothed by ``sigma``, in [0, 2]."""
    cr = chromaticity(ref_bgr, eps) * gains
    cc = chromaticity(cur_bgr, eps)
    best = None
    for dx, dy in _shifts(shift_px):
        d = np.abs(_shift(cr, dx, dy) - cc).sum(axis=2)
        best = d if best is None else np.minimum(best, d)
    return blur(best.astype(np.float32), sigma)
