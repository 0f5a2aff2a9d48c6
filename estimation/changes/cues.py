"""Illumination-robust comparison cues between the aligned reference and the current image.

All arrays at working resolution, float32. Two cues (plus a windowless variant of the first for
outlines, ``ln_difference``), each tolerant to a residual misalignment
of ``shift_px`` (the best of the integer shifts within it is kept):
- structure: 1 - local normalised cross-correlation of locally normalised grey images (gain,
  bias and smooth shading cancel; texture must match);
- chroma: L1 difference of chromaticity (b, g, r) / (b + g + r), after a per-region colour
  balance (von Kries gains, median over the region) and a local one (``local_chroma_balance``:
  highlights and smooth tints): shadows and shading scale all channels alike and cancel, a new
  pigment, stain or lost paint does not.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from .light import Pieces, material_pieces, piecewise_median, upsample_within

# The correlation window is applied at half resolution from this sigma (working px) on: a
# Gaussian that wide passes nothing a 2x decimation (after pyrDown's own sigma-1 kernel) loses,
# and the window's blurs are most of the detector's time at full resolution.
DECIMATE_FROM_SIGMA = 4.0
# The cues are computed in horizontal strips, one per core (numpy and OpenCV release the GIL),
# each with this many rows of context above and below: the widest chain of filters (local
# normalisation, two Gaussians of sigma 3 truncated at 4 sigma; the window, sigma 6; a shift)
# reaches 24 + 24 + 1 px, so each strip's own rows are the same as on the whole image.
STRIP_HALO = 64
WORKERS = 2
# Medians and percentiles over large maps use a regular subsample of about this many pixels
# (a quantile of 250 000 samples is within ~0.1 % rank of the full map's).
QUANTILE_SAMPLES = 250_000
# The local chromaticity balance (``local_chroma_balance``) runs at this decimation on 8-bit
# quantised maps: the signed chromaticity difference in steps of OFFSET_LEVEL (a seventh of the
# smallest chroma unit, 0.015; +-0.256 is beyond any lighting offset), log saturation ratios in
# steps of LOG_LAMBDA_LEVEL (+-2.56: ratios 0.08-13), log brightness ratios in BRIGHTNESS_LEVEL.
OFFSET_DECIMATION = 4
OFFSET_LEVEL = 0.002
LOG_LAMBDA_LEVEL = 0.02
BRIGHTNESS_LEVEL = 0.01
# Highlight tests (tuned on twin/scenes/tune and FGCD Db-1/Db-2): the local brightness (log of
# b + g + r against the pair's median ratio) moved with the matching sign by at least
# HIGHLIGHT_LOG_RATIO and HIGHLIGHT_CONSISTENCY of what the dichromatic model predicts (0.2: the
# pair's median ratio also holds the new light's shading, which differs per surface); a remaining
# offset within acos(HIGHLIGHT_COS) = 45 deg of the line to grey. Elsewhere the saturation ratio
# stays within 1 +- LAMBDA_FREE. Pixels closer to grey than SATURATION_MIN (chromaticity, L2)
# have no usable saturation ratio.
HIGHLIGHT_LOG_RATIO = 0.03
HIGHLIGHT_CONSISTENCY = 0.2
HIGHLIGHT_COS = 0.7
LAMBDA_FREE = 0.05
# Resizing the corrections within the materials (light.py) is needed only where they step by
# more than this between neighbouring cells: the saturation ratio, the offset (chromaticity).
LAMBDA_STEP = 0.02
OFFSET_STEP = 0.004
SATURATION_MIN = 0.03


def blur(x: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(x, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)


def sample(x: np.ndarray) -> np.ndarray:
    """A regular subsample (every k-th row and column) of about QUANTILE_SAMPLES pixels."""
    k = max(1, int(np.sqrt(x.size / QUANTILE_SAMPLES)))
    return x if k == 1 else x[::k, ::k]


def in_strips(fn: Callable[..., np.ndarray], arrays: list[np.ndarray], halo: int = STRIP_HALO,
              workers: int = WORKERS) -> np.ndarray:
    """``fn(*arrays)`` (same-sized 2-D maps in, one map out) computed in ``workers`` horizontal
    strips in parallel. Strips start on even rows (the window's 2x decimation stays aligned)."""
    h = arrays[0].shape[0]
    if workers < 2 or h < 4 * halo:
        return fn(*arrays)
    cuts = [0] + [(h * i // workers) // 2 * 2 for i in range(1, workers)] + [h]
    jobs = [(max(0, a - halo), a, b, min(h, b + halo)) for a, b in zip(cuts[:-1], cuts[1:])]
    with ThreadPoolExecutor(workers) as pool:
        outs = list(pool.map(lambda j: fn(*[x[j[0]:j[3]] for x in arrays]), jobs))
    return np.concatenate([o[a - lo:b - lo] for o, (lo, a, b, _) in zip(outs, jobs)])


def local_normalise(grey: np.ndarray, sigma: float, floor: float) -> np.ndarray:
    """(g - local mean) / local std in a Gaussian window; ``floor`` (grey levels^2) keeps flat
    regions from amplifying noise."""
    d = grey - blur(grey, sigma)
    return d / np.sqrt(blur(d * d, sigma) + floor)


def shifted(x: np.ndarray, r: int) -> Iterator[np.ndarray]:
    """Views of ``x`` moved by every integer (dx, dy) with |dx|, |dy| <= r (edge replication):
    view[y, x] = x[y - dy, x - dx]. Views of one padded copy, nothing else is allocated."""
    if r == 0:
        yield x
        return
    h, w = x.shape[:2]
    p = cv2.copyMakeBorder(x, r, r, r, r, cv2.BORDER_REPLICATE)
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            yield p[r - dy:r - dy + h, r - dx:r - dx + w]


class _Window:
    """A Gaussian window of ``sigma`` px, applied at half resolution when it is wide enough
    (``down``/``up`` convert between the two grids; pyrDown's pixel i sits on full-res pixel 2i)."""

    def __init__(self, shape: tuple[int, int], sigma: float):
        self.shape = shape
        self.half = sigma >= DECIMATE_FROM_SIGMA
        # pyrDown's 5-tap kernel is a Gaussian of sigma ~1 full-res px; the rest at half resolution.
        self.sigma = np.sqrt(sigma ** 2 - 1.0) / 2 if self.half else sigma

    def apply(self, x: np.ndarray) -> np.ndarray:
        return blur(cv2.pyrDown(x, borderType=cv2.BORDER_REFLECT) if self.half else x, self.sigma)

    def up(self, x: np.ndarray) -> np.ndarray:
        if not self.half:
            return x
        h, w = self.shape
        M = np.float32([[0.5, 0, 0], [0, 0.5, 0]])      # full-res (x, y) -> half-res (x/2, y/2)
        return cv2.warpAffine(x, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)


def structure_dissimilarity(ref_grey: np.ndarray, cur_grey: np.ndarray, ln_sigma: float, ncc_sigma: float,
                            floor: float, shift_px: int) -> np.ndarray:
    """1 - max over shifts of the windowed NCC of the locally normalised images, in [0, 2]."""
    a = local_normalise(ref_grey, ln_sigma, floor)
    b = local_normalise(cur_grey, ln_sigma, floor)
    win = _Window(b.shape, ncc_sigma)
    bb = win.apply(b * b)
    best = None
    for a_s in shifted(a, shift_px):
        ncc = win.apply(a_s * b)
        ncc /= np.sqrt(win.apply(a_s * a_s) * bb + np.float32(1e-3))
        best = ncc if best is None else np.maximum(best, ncc, out=best)
    return win.up((1.0 - best).astype(np.float32))


def ln_difference(ref_grey: np.ndarray, cur_grey: np.ndarray, ln_sigma: float, floor: float, sigma: float,
                  shift_px: int) -> np.ndarray:
    """Per-pixel structure cue for outlines: min over shifts of |LN(ref) - LN(cur)|, smoothed by
    ``sigma`` (no correlation window, so a change is not spread by one)."""
    a = local_normalise(ref_grey, ln_sigma, floor)
    b = local_normalise(cur_grey, ln_sigma, floor)
    best = None
    for a_s in shifted(a, shift_px):
        d = cv2.absdiff(a_s, b)
        best = d if best is None else np.minimum(best, d, out=best)
    return blur(best, sigma)


def chromaticity(planes: list[np.ndarray], eps: float) -> list[np.ndarray]:
    """(b, g, r) / max(b + g + r, eps) as three planes. No bias added to the sum: with one, a
    pixel's chromaticity would shrink as it darkens and every cast shadow would read as a
    colour change. (Planes, not HxWx3: channel sums over a last axis of 3 are slow in numpy.)"""
    inv = 1.0 / np.maximum(planes[0] + planes[1] + planes[2], np.float32(eps))
    return [p * inv for p in planes]


def colour_gains(c_ref: list[np.ndarray], c_cur: list[np.ndarray], regions: np.ndarray,
                 usable: np.ndarray) -> list[np.ndarray]:
    """Per-pixel von Kries gains (three planes) mapping the reference chromaticity ``c_ref`` to
    the current one ``c_cur``: the ratio of medians per region label (0 = everything not in a
    plane: one region), over a regular subsample of the usable pixels."""
    rs, us = sample(regions), sample(usable)
    cr, cc = [sample(c) for c in c_ref], [sample(c) for c in c_cur]
    labels = np.unique(regions)
    lut = np.ones((3, int(labels.max()) + 1), np.float32)
    for k in labels:
        sel = (rs == k) & us
        if sel.sum() < 100:
            sel = us
        if not sel.any():
            continue
        for c in range(3):
            lut[c, k] = np.median(cc[c][sel]) / max(float(np.median(cr[c][sel])), 1e-6)
    if len(labels) == 1:
        return [np.full(regions.shape, lut[c, labels[0]], np.float32) for c in range(3)]
    return [lut[c][regions] for c in range(3)]


def _median(x: np.ndarray, k: int, step: float, pieces: tuple[Pieces, Pieces] | None = None,
            k_own: int = 0) -> np.ndarray:
    """Running k x k median of ``x`` (8-bit, quantised to ``step`` around 0), within each
    material of ``pieces`` if given (light.py)."""
    q = np.clip(x * np.float32(1.0 / step) + 128.0, 0, 255).astype(np.uint8)
    m = cv2.medianBlur(q, k) if pieces is None else piecewise_median(q, k, pieces, k_own)
    return (m.astype(np.float32) - 128.0) * np.float32(step)


def local_chroma_balance(c_ref: list[np.ndarray], c_cur: list[np.ndarray], gains: list[np.ndarray],
                         s_ref: np.ndarray, s_cur: np.ndarray, window_px: float, limit: float,
                         materials: int = 0, material_window: float = 1.0) -> list[np.ndarray]:
    """The reference chromaticity ``gains * c_ref`` predicted into the current image (three
    planes), with two local corrections, each the running median over a ``window_px`` square (so
    that what is compact against its surroundings, a change, is not followed):

    - highlights (dichromatic model: a highlight adds the illuminant's colour, about grey after
      the gains): adding a fraction a of grey light pulls a pixel's chromaticity toward grey by a
      of its own distance, so the prediction is grey + lam (c - grey), lam the local median of
      the per-pixel saturation ratio. lam is kept only where the brightness (b + g + r against
      the pair's median ratio) moved the matching way by at least HIGHLIGHT_CONSISTENCY |log lam|
      (current darker when more saturated: the highlight was in the reference; and the reverse);
      elsewhere it stays within 1 +- LAMBDA_FREE;
    - what remains smooth (mixed light, a tinted surface): the median of the signed difference,
      clipped to +-``limit`` unless it too points at grey with the matching brightness, so that
      a large change of pigment keeps its contrast.
    With ``materials`` > 1 (light.py) the medians follow a material's edge where both images show
    it (a highlight's share steps there): the middle of the plain median and the medians within
    the reference's and within the current image's materials (over ``material_window`` times the
    window), and the corrections are resized within the reference's materials. The medians run
    at 1/OFFSET_DECIMATION resolution (on block means) on quantised maps (an 8-bit median filter
    takes any size); only the prediction is formed at full resolution."""
    h, w = c_cur[0].shape
    f = OFFSET_DECIMATION if window_px >= 2 * OFFSET_DECIMATION and min(h, w) >= 8 * OFFSET_DECIMATION else 1
    k = max(3, int(round(window_px / f)) | 1)
    small = (max(1, w // f), max(1, h // f))
    down = (lambda x: x) if f == 1 else (lambda x: cv2.resize(x, small, interpolation=cv2.INTER_AREA))
    up = (lambda x: x) if f == 1 else (lambda x: cv2.resize(x, (w, h), interpolation=cv2.INTER_LINEAR))
    bal = [down(a) * g if np.ndim(g) == 0 or g.size == 1 else down(a * g) for a, g in zip(c_ref, gains)]
    cc = [down(b) for b in c_cur]
    k_own = max(3, int(round(material_window * window_px / f)) | 1)
    pieces = (material_pieces(bal, materials, k_own), material_pieces(cc, materials, k_own)) if materials > 1 else None
    g_ref = (bal[0] + bal[1] + bal[2]) / 3
    g_cur = (cc[0] + cc[1] + cc[2]) / 3
    u = [a - g_ref for a in bal]
    uu = u[0] * u[0] + u[1] * u[1] + u[2] * u[2]
    uv = u[0] * (cc[0] - g_cur) + u[1] * (cc[1] - g_cur) + u[2] * (cc[2] - g_cur)
    # Near grey the ratio is noise: those pixels vote for lam = 1.
    coloured = uu >= np.float32(SATURATION_MIN ** 2)
    log_lam = np.where(coloured, np.log(np.clip(uv / np.maximum(uu, np.float32(1e-9)), 0.05, 20.0)), np.float32(0.0))
    lam = np.exp(_median(log_lam.astype(np.float32), k, LOG_LAMBDA_LEVEL, pieces, k_own))
    lr = np.log(down(s_cur) + np.float32(1.0)) - np.log(down(s_ref) + np.float32(1.0))
    lr -= np.float32(np.median(sample(lr)))
    bright = _median(lr, k, BRIGHTNESS_LEVEL, pieces, k_own)
    ok = (((lam > 1) & (bright < 0)) | ((lam < 1) & (bright > 0))) & \
        (np.abs(bright) >= np.maximum(HIGHLIGHT_CONSISTENCY * np.abs(np.log(lam)), HIGHLIGHT_LOG_RATIO))
    lam = np.where(ok, lam, np.clip(lam, 1 - LAMBDA_FREE, 1 + LAMBDA_FREE)).astype(np.float32)
    med = [_median(b - (g_ref + lam * x), k, OFFSET_LEVEL, pieces, k_own) for x, b in zip(u, cc)]
    # The remaining offset is free where it too points along the line to grey with the matching
    # brightness (a highlight the saturation ratio did not follow: its pixels differ in colour).
    along = -(med[0] * u[0] + med[1] * u[1] + med[2] * u[2])
    tt = uu + np.float32(1e-9)
    norm = np.sqrt((med[0] ** 2 + med[1] ** 2 + med[2] ** 2) * tt)
    free = (along * bright > 0) & (np.abs(along) >= HIGHLIGHT_COS * norm) & \
        (np.abs(bright) >= np.maximum(HIGHLIGHT_LOG_RATIO, HIGHLIGHT_CONSISTENCY * np.abs(along) / tt))
    lim = np.where(free, np.float32(np.inf), np.float32(limit))
    full = [a * g for a, g in zip(c_ref, gains)]
    grey = (full[0] + full[1] + full[2]) / 3
    small_maps = [lam] + [np.clip(m, -lim, lim) for m in med]
    if pieces is None or f == 1:
        lam_full, *offsets = [up(m) for m in small_maps]
    else:
        lam_full, *offsets = upsample_within(small_maps, pieces[0], full, [LAMBDA_STEP] + [OFFSET_STEP] * 3)
    return [grey + lam_full * (a - grey) + o for a, o in zip(full, offsets)]


def chroma_difference(c_ref: list[np.ndarray], c_cur: list[np.ndarray], shift_px: int,
                      weight: np.ndarray | None = None) -> np.ndarray:
    """min over shifts of |c_ref - c_cur|_1 (chromaticities, the reference's already balanced),
    unsmoothed, in [0, 2], times ``weight`` (per pixel) if given."""
    views = [shifted(c, shift_px) for c in c_ref]
    best = None
    for a in zip(*views):
        d = cv2.absdiff(a[0], c_cur[0])
        for k in (1, 2):
            d += cv2.absdiff(a[k], c_cur[k])
        best = d if best is None else np.minimum(best, d, out=best)
    return best if weight is None else best * weight
