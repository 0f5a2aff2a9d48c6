"""Light-robust image representations and sub-pixel displacement measurements between two views
(pure computation on the images handed in).

A *cue* is one way of measuring where a reference pixel went in the current image: a
representation of both images (intensity, locally normalized intensity, log-chromaticity of
linearized colour, normalized gradient, rank transform) and a matcher (OpenCV's DIS optical flow,
per-patch ECC, per-patch phase correlation). ``measure`` returns, at given reference pixels
(full-resolution, as seen in the image: distorted), the displacement to the current image with a
validity flag (forward-backward consistency for dense flow, convergence for patches).

Which cue to trust under a new light is a measurement, not a belief: benchmarks/light_floor.py
measures each against the twin's true displacement and FGCD same-pose pairs.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import InputError

# Display gamma undone before chromaticity: the twin encodes with gamma 2.2 (twin/scenes/*.toml
# [camera] gamma); sRGB cameras are within a few % of it over the mid-tones.
LINEARIZE_GAMMA = 2.2
# Below this linear level a channel is noise: its chromaticity is not used (twin read noise 0.002).
CHROMA_MIN_LINEAR = 0.01
# Local normalization window (px at the working size): a few texture periods.
NORMALIZE_SIGMA_PX = 6.0
# Forward-backward consistency of a dense flow (px at the working size): larger = an occlusion,
# a moved shadow or a flow that did not converge.
FB_MAX_PX = 0.5
# A point is measured only where both images have texture in the representation: mean squared
# gradient above this (8-bit levels^2 per px, TEXTURE_WINDOW_PX window): a blank image has 0;
# on tune/barrel_vault at 1920 the chromaticity's is 0.23 / 1.3 / 65 at its 5 / 50 / 75 %
# (uniform paint below, patterns above). Our choice.
TEXTURE_MIN = 0.5
TEXTURE_WINDOW_PX = 9
# DIS's finest pyramid level (0: full resolution). On tune/barrel_vault at 1920x1280 under the
# inspection light (chromaticity, fwd + bwd, one loaded core): level 0 3.4-3.7 CPU s, median
# error 0.16-0.17 px, shared 0.004-0.010 px; level 1 0.6-1.0 s, 0.10-0.13 px, 0.003-0.013 px;
# level 2 0.3 s, 0.07-0.11 px, 0.011-0.014 px. Level 1: as precise, four times faster.
DIS_FINEST_SCALE = 1
# Per-patch matchers: half size (px) and the largest displacement they search.
PATCH_HALF_PX = 16
PATCH_MARGIN_PX = 6


class Cue(enum.Enum):
    """A representation + matcher (see the module docstring)."""

    SIFT = "sift"                       # keypoint positions (measured by the caller's matcher)
    DIS_INTENSITY = "dis-intensity"
    DIS_NORMALIZED = "dis-normalized"
    DIS_CHROMA = "dis-chroma"           # log-chromaticity of linearized colour, 1st principal axis
    DIS_GRADIENT = "dis-gradient"       # unit gradient direction (cos, sin) of smoothed intensity
    DIS_RANK = "dis-rank"               # 5x5 rank (census count) transform
    ECC_NORMALIZED = "ecc-normalized"   # per-patch ECC, translation, on normalized intensity
    PHASE_NORMALIZED = "phase-normalized"   # per-patch phase correlation on normalized intensity


DENSE_CUES = (Cue.DIS_INTENSITY, Cue.DIS_NORMALIZED, Cue.DIS_CHROMA, Cue.DIS_GRADIENT, Cue.DIS_RANK)
PATCH_CUES = (Cue.ECC_NORMALIZED, Cue.PHASE_NORMALIZED)


@dataclass(frozen=True)
class CueMeasurement:
    """Displacements (N,2) px at the working size's full-resolution equivalent (cur - ref, in
    full-resolution pixels) at the N reference pixels asked for, and which are valid."""

    cue: Cue
    displacement: np.ndarray
    valid: np.ndarray


def grey(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        return image
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def linear(image: np.ndarray) -> np.ndarray:
    """Float32 linear-light image in [0, 1] (gamma LINEARIZE_GAMMA undone)."""
    return np.power(image.astype(np.float32) / 255.0, LINEARIZE_GAMMA, dtype=np.float32)


def _log_linear_lut() -> np.ndarray:
    """log of the linear level of each 8-bit code; nan below CHROMA_MIN_LINEAR."""
    lin = np.power(np.arange(256, dtype=np.float64) / 255.0, LINEARIZE_GAMMA)
    with np.errstate(divide="ignore"):
        out = np.log(lin)
    out[lin < CHROMA_MIN_LINEAR] = np.nan
    return out.astype(np.float32)


def log_chromaticity(image: np.ndarray) -> np.ndarray:
    """(h, w, 2) float32: log(R/G), log(B/G) of linearized colour (a shading factor common to the
    channels cancels); nan where a channel is below CHROMA_MIN_LINEAR. InputError on grey images."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError("chromaticity needs an 8-bit colour (BGR) image")
    lut = _log_linear_lut()
    b, g, r = lut[image[..., 0]], lut[image[..., 1]], lut[image[..., 2]]
    return np.stack([r - g, b - g], axis=-1)


def normalized(gray: np.ndarray, sigma: float = NORMALIZE_SIGMA_PX) -> np.ndarray:
    """Locally zero-mean, unit-variance intensity (float32): removes a slowly varying gain and offset."""
    x = gray.astype(np.float32)
    m = cv2.GaussianBlur(x, (0, 0), sigma)
    v = cv2.GaussianBlur(x * x, (0, 0), sigma) - m * m
    return (x - m) / np.sqrt(np.maximum(v, 0.0) + 4.0)


def _stretch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both float images to uint8 with one mapping (the reference's 1-99 % range)."""
    sub = a[::4, ::4]
    fin = sub[np.isfinite(sub)]
    if fin.size == 0:
        raise InputError("cue: the representation is empty (no valid pixel)")
    lo, hi = np.percentile(fin, [1, 99])
    scale = 255.0 / max(float(hi - lo), 1e-6)

    def u8(x: np.ndarray) -> np.ndarray:
        x = np.where(np.isfinite(x), x, (lo + hi) / 2)
        return np.clip((x - lo) * scale, 0, 255).astype(np.uint8)

    return u8(a), u8(b)


def _chroma_axis(image_ref: np.ndarray, image_cur: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both images' log-chromaticity projected on the reference's first principal chroma axis
    (DIS takes one channel; the axis keeps the most colour contrast)."""
    ca, cb = log_chromaticity(image_ref), log_chromaticity(image_cur)
    v = ca[::4, ::4].reshape(-1, 2)
    v = v[np.isfinite(v).all(axis=1)]
    if len(v) < 16:
        raise InputError("cue: too few pixels with colour for chromaticity")
    v = v[:: max(1, len(v) // 200000)]
    _, _, vt = np.linalg.svd(v - v.mean(axis=0), full_matrices=False)
    axis = vt[0].astype(np.float32)
    return ca @ axis, cb @ axis


def _rank(gray: np.ndarray) -> np.ndarray:
    """5x5 rank transform: how many neighbours are darker than the centre (0-24, x10)."""
    g = cv2.GaussianBlur(gray, (0, 0), 0.7).astype(np.int16)
    p = np.pad(g, 2, mode="edge")
    h, w = g.shape
    out = np.zeros((h, w), np.uint8)
    for dy in range(5):
        for dx in range(5):
            if dx == 2 and dy == 2:
                continue
            out += (p[dy:dy + h, dx:dx + w] < g).astype(np.uint8)
    return out * np.uint8(10)


def _gradient_dir(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.0)
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1)
    m = np.sqrt(gx * gx + gy * gy) + 8.0
    return gx / m, gy / m


def representation(cue: Cue, image_ref: np.ndarray, image_cur: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """uint8 single-channel image pairs (reference, current) a dense matcher runs on for ``cue``
    (one pair, or two for the two gradient components)."""
    ga, gb = grey(image_ref), grey(image_cur)
    if cue is Cue.DIS_INTENSITY:
        return [(ga, gb)]
    if cue in (Cue.DIS_NORMALIZED, Cue.ECC_NORMALIZED, Cue.PHASE_NORMALIZED):
        return [_stretch(normalized(ga), normalized(gb))]
    if cue is Cue.DIS_CHROMA:
        return [_stretch(*_chroma_axis(image_ref, image_cur))]
    if cue is Cue.DIS_RANK:
        return [(_rank(ga), _rank(gb))]
    if cue is Cue.DIS_GRADIENT:
        (ax, ay), (bx, by) = _gradient_dir(ga), _gradient_dir(gb)
        return [(np.clip(128 + 127 * ax, 0, 255).astype(np.uint8), np.clip(128 + 127 * bx, 0, 255).astype(np.uint8)),
                (np.clip(128 + 127 * ay, 0, 255).astype(np.uint8), np.clip(128 + 127 * by, 0, 255).astype(np.uint8))]
    raise InputError(f"cue {cue.value} has no dense representation")


def dis_flow(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(h, w, 2) float32 flow a -> b (b(x + f) ~ a(x)) by OpenCV's DIS (full-resolution pixels)."""
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    dis.setFinestScale(DIS_FINEST_SCALE)
    return dis.calc(a, b, None)


def sample(field: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear samples (N, C) of an (h, w, C) field at (N,2) pixel positions."""
    p = np.asarray(pts, dtype=np.float32).reshape(-1, 1, 2)
    out = cv2.remap(field, p[..., 0], p[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(len(pts), -1)


def texture(img: np.ndarray) -> np.ndarray:
    """Local texture (float32): the mean squared gradient (8-bit levels^2 per px) over a
    TEXTURE_WINDOW_PX window; a flat, blank or saturated region has none and its flow is no
    measurement (DIS returns zero there, and zero passes the forward-backward check)."""
    g = img.astype(np.float32)
    gx, gy = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0, cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return cv2.boxFilter(gx * gx + gy * gy, -1, (TEXTURE_WINDOW_PX, TEXTURE_WINDOW_PX))


def _dense(cue: Cue, image_ref: np.ndarray, image_cur: np.ndarray, pts: np.ndarray, fb_max_px: float) -> CueMeasurement:
    d_sum = np.zeros((len(pts), 2))
    valid = np.ones(len(pts), bool)
    pairs = representation(cue, image_ref, image_cur)
    for a, b in pairs:
        tex = np.minimum(sample(texture(a)[..., None], pts), sample(texture(b)[..., None], pts))[:, 0]
        valid &= tex > TEXTURE_MIN
        fwd = dis_flow(a, b)
        bwd = dis_flow(b, a)
        d = sample(fwd, pts).astype(np.float64)
        back = sample(bwd, pts + d).astype(np.float64)
        valid &= np.linalg.norm(d + back, axis=1) < fb_max_px
        d_sum += d
    return CueMeasurement(cue, d_sum / len(pairs), valid)


def _patches(cue: Cue, image_ref: np.ndarray, image_cur: np.ndarray, pts: np.ndarray) -> CueMeasurement:
    (a, b), = representation(cue, image_ref, image_cur)
    a, b = a.astype(np.float32), b.astype(np.float32)
    h, w = a.shape
    r, m = PATCH_HALF_PX, PATCH_MARGIN_PX
    d = np.zeros((len(pts), 2))
    valid = np.zeros(len(pts), bool)
    win = cv2.createHanningWindow((2 * r + 1, 2 * r + 1), cv2.CV_32F)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-4)
    for i, (x, y) in enumerate(np.asarray(pts, dtype=np.float64)):
        xi, yi = int(round(x)), int(round(y))
        if not (r + m <= xi < w - r - m and r + m <= yi < h - r - m):
            continue
        tpl = a[yi - r:yi + r + 1, xi - r:xi + r + 1]
        if cue is Cue.PHASE_NORMALIZED:
            (dx, dy), resp = cv2.phaseCorrelate(tpl, b[yi - r:yi + r + 1, xi - r:xi + r + 1], win)
            d[i], valid[i] = (dx, dy), resp > 0.1
            continue
        inp = b[yi - r - m:yi + r + m + 1, xi - r - m:xi + r + m + 1]
        warp = np.array([[1, 0, m], [0, 1, m]], np.float32)
        try:
            _, warp = cv2.findTransformECC(tpl, inp, warp, cv2.MOTION_TRANSLATION, crit, None, 1)
        except cv2.error:
            continue
        d[i] = (warp[0, 2] - m, warp[1, 2] - m)
        valid[i] = bool(np.all(np.abs(d[i]) < m - 1))
    return CueMeasurement(cue, d, valid)


def measure(cue: Cue, image_ref: np.ndarray, image_cur: np.ndarray, pts: np.ndarray,
            fb_max_px: float = FB_MAX_PX) -> CueMeasurement:
    """Displacement ref -> cur (px) at the (N,2) reference pixels ``pts`` (as seen in the
    reference image) by ``cue``; dense cues are valid where their forward-backward error is
    below ``fb_max_px``. InputError for images of different size or a cue that needs
    colour on a grey image."""
    if image_ref.shape != image_cur.shape:
        raise InputError(f"cue: images differ in size ({image_ref.shape[:2]} vs {image_cur.shape[:2]})")
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    if cue in DENSE_CUES:
        return _dense(cue, image_ref, image_cur, pts, fb_max_px)
    if cue in PATCH_CUES:
        return _patches(cue, image_ref, image_cur, pts)
    raise InputError(f"cue {cue.value} is measured by the keypoint matcher, not here")
