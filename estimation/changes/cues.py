"""Illumination-robust comparison cues between the aligned reference and the current image.

All arrays at working resolution, float32. Two cues (plus a windowless variant of the first for
outlines, ``ln_difference``), each tolerant to a residual misalignment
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
    aa = blur(a * a, ncc_sigma)          # shifting after the blur = blurring the shifted square
    best = None
    for dx, dy in _shifts(shift_px):
        ncc = blur(_shift(a, dx, dy) * b, ncc_sigma) / np.sqrt(_shift(aa, dx, dy) * bb + 1e-3)
        best = ncc if best is None else np.maximum(best, ncc)
    return (1.0 - best).astype(np.float32)


def ln_difference(ref_grey: np.ndarray, cur_grey: np.ndarray, ln_sigma: float, floor: float, sigma: float,
                  shift_px: int) -> np.ndarray:
    """Per-pixel structure cue for outlines: min over shifts of |LN(ref) - LN(cur)|, smoothed by
    ``sigma`` (no correlation window, so a change is not spread by one)."""
    a = local_normalise(ref_grey, ln_sigma, floor)
    b = local_normalise(cur_grey, ln_sigma, floor)
    best = None
    for dx, dy in _shifts(shift_px):
        d = np.abs(_shift(a, dx, dy) - b)
        best = d if best is None else np.minimum(best, d)
    return blur(best.astype(np.float32), sigma)


def chromaticity(planes: list[np.ndarray], eps: float) -> list[np.ndarray]:
    """(b, g, r) / (b + g + r + eps) as three planes (planes, not HxWx3: channel sums over a
    last axis of 3 are several times slower in numpy)."""
    inv = 1.0 / (planes[0] + planes[1] + planes[2] + np.float32(eps))
    return [p * inv for p in planes]


def colour_gains(ref_planes: list[np.ndarray], cur_planes: list[np.ndarray], regions: np.ndarray,
                 usable: np.ndarray, eps: float) -> list[np.ndarray]:
    """Per-pixel von Kries gains (three planes) mapping the reference chromaticity to the current
    one: the ratio of medians per region label (0 = everything not in a plane: one region)."""
    c_ref, c_cur = chromaticity(ref_planes, eps), chromaticity(cur_planes, eps)
    labels = np.unique(regions)
    lut = np.ones((3, int(labels.max()) + 1), np.float32)
    for k in labels:
        sel = (regions == k) & usable
        if sel.sum() < 100:
            sel = usable
        if not sel.any():
            continue
        for c in range(3):
            lut[c, k] = np.median(c_cur[c][sel]) / max(float(np.median(c_ref[c][sel])), 1e-6)
    if len(labels) == 1:
        return [np.full(regions.shape, lut[c, labels[0]], np.float32) for c in range(3)]
    return [lut[c][regions] for c in range(3)]


def chroma_dissimilarity(ref_planes: list[np.ndarray], cur_planes: list[np.ndarray], gains: list[np.ndarray],
                         eps: float, sigma: float, shift_px: int) -> np.ndarray:
    """min over shifts of |gains * chroma(ref) - chroma(cur)|_1, smoothed by ``sigma``, in [0, 2]."""
    cr = [c * g for c, g in zip(chromaticity(ref_planes, eps), gains)]
    cc = chromaticity(cur_planes, eps)
    best = None
    for dx, dy in _shifts(shift_px):
        d = sum(cv2.absdiff(_shift(a, dx, dy), b) for a, b in zip(cr, cc))
        best = d if best is None else np.minimum(best, d)
    return blur(best.astype(np.float32), sigma)
