"""Registration of the reference onto the current image when no geometry is given: a map for every pair.

Frames: ``H_cur_ref`` maps full-resolution reference pixels to current pixels (x_cur ~ H x_ref).
Most trusted first: a homography from RootSIFT matches (at FEATURE_MAX_SIDE: it only seeds the
dense stages), refined by a dense alignment (ECC, coarse-to-fine) of the two images' normalised
gradient magnitude, which a new light changes far less than the grey levels (the texture's
edges stay where they are): twenty inliers can still be a wrong or a loose homography. When too
few matches agree (a strong change of light leaves some fifty matches, most of them wrong), the
dense alignment alone, from identity and from phase correlation's shift (a relocalized pair is
close); at worst the images' frames are taken as they are (identity up to the size ratio), with
a warning and confidence 0. A dense result is refined last at the detector's working resolution
(LK of the same representation at corners, ``refine_by_flow``) when ECC's finest level was
coarser.
"""
from __future__ import annotations

import logging
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np

from ..errors import TooFewFeaturesError
from ..features import FeatureConfig, extract_features
from ..types import Features
from .align import register_homography

log = logging.getLogger(__name__)

# Coarse-to-fine levels of the dense alignment (longest side, px; capped by the image): the
# coarsest finds a few pixels' shift, the finest gives ~0.5 px at DENSE_MAX_SIDE.
DENSE_LEVELS = (240, 480, 960)
# ECC iterations per level and the step (of the correlation) that ends a level.
ECC_ITERATIONS = 50
ECC_EPS = 1e-5
# Gradient magnitude: pre-smoothing (px at the level) and the window (px) of the local
# normalisation, so that a strongly lit part does not rule the correlation.
GRAD_SIGMA = 1.0
GRAD_NORM_SIGMA = 8.0
# A dense result is kept when its correlation reaches DENSE_MIN_CORRELATION (FGCD's strongest
# light changes give 0.37-0.63 with a correct alignment; wrong ones fall apart below 0.1) and it
# moves no image corner by more than DENSE_MAX_SHIFT of the image's longest side (a relocalized
# pair is close; more means ECC ran away).
DENSE_MIN_CORRELATION = 0.15
DENSE_MAX_SHIFT = 0.15
# RootSIFT for the coarse homography at this working resolution (longest side) and cap: the
# dense stages refine it, so finer features only cost time (1920x1280: SIFT and matching 3 CPU s
# at 1920 px / 12000 features, ~0.7 s at 960 / 4000, ~0.45 s at 720; the refined result is the
# same at 960 and 720 on benchmarks/register_bench.py's 98 pairs, at 480 ten more pairs lose the
# feature seed).
FEATURE_MAX_SIDE = 720
FEATURE_MAX = 4000
# Last refinement at the detector's working resolution (detect.WORK_MAX_SIDE, whose shift
# tolerance is 1 px there): LK of the gradient representation at up to FLOW_POINTS corners
# FLOW_SPACING_PX apart, window FLOW_WINDOW_PX, forward-backward within FLOW_FB_PX, one
# homography (RANSAC FLOW_RANSAC_PX, >= FLOW_MIN_POINTS inliers) moving no corner by more than
# FLOW_MAX_MOVE_PX (px at that resolution). ECC at 960 px leaves ~0.5-2 px at 1920; an ECC
# level at 1920 px costs ~0.8 CPU s, this ~0.2 s.
FLOW_MAX_SIDE = 1920
FLOW_POINTS = 800
FLOW_SPACING_PX = 12
FLOW_WINDOW_PX = 21
FLOW_FB_PX = 0.5
FLOW_RANSAC_PX = 1.0
FLOW_MIN_POINTS = 20
FLOW_MAX_MOVE_PX = 4.0
# Confidence of a feature homography: its inliers over this many (100 inliers: 1).
FEATURE_FULL_INLIERS = 100


class RegistrationMethod(Enum):
    GIVEN = "given"          # the caller's geometry (the final estimate's inliers)
    POSE_DEPTH = "pose+depth"    # the final stage's measured pose and the survey's dense depth, per pixel
    FEATURES = "features"    # RootSIFT matches, one homography (the dense refinement failed)
    REFINED = "features+dense"   # RootSIFT matches, refined by ECC on normalised gradient magnitude
    DENSE = "dense"          # ECC on normalised gradient magnitude
    IDENTITY = "identity"    # nothing found: frames taken as they are


@dataclass(frozen=True)
class Registration:
    """``H_cur_ref`` (full-res px), how it was found, a confidence in [0, 1] (features: inliers /
    FEATURE_FULL_INLIERS; refined or dense: the ECC correlation; identity: 0) and a warning ("" if
    none)."""

    H_cur_ref: np.ndarray
    method: RegistrationMethod
    confidence: float
    warning: str = ""

    def to_json(self) -> dict:
        return {"method": self.method.value, "confidence": round(float(self.confidence), 4),
                "warning": self.warning}


def _grey(img: np.ndarray) -> np.ndarray:
    """Float32 grey of a BGR or grey image; one already float32 grey is returned as it is."""
    g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return np.asarray(g, np.float32)


def gradient_representation(grey: np.ndarray, scale: float) -> np.ndarray:
    """Gradient magnitude at ``scale`` of the image, divided by its local mean (GRAD_NORM_SIGMA):
    edges of the texture, about independent of the light's strength and direction."""
    g = grey if scale == 1.0 else cv2.resize(grey, (max(8, round(grey.shape[1] * scale)),
                                                    max(8, round(grey.shape[0] * scale))),
                                             interpolation=cv2.INTER_AREA)
    b = cv2.GaussianBlur(g, (0, 0), GRAD_SIGMA)
    with _without_ipp():
        m = cv2.magnitude(cv2.Sobel(b, cv2.CV_32F, 1, 0), cv2.Sobel(b, cv2.CV_32F, 0, 1))
    return m / (cv2.GaussianBlur(m, (0, 0), GRAD_NORM_SIGMA) + np.float32(1.0))


@contextmanager
def _without_ipp() -> Iterator[None]:
    """OpenCV's plain code instead of Intel IPP in this thread (the flag is thread-local). IPP's
    magnitude, and its sums inside findTransformECC and phaseCorrelate, depend on where their
    buffers happen to lie in memory (16-byte heap alignment): the same pair gave homographies
    ~1e-7 apart from run to run, now and then more (ECC's stopping test compares changes of
    correlation with ECC_EPS). Without IPP registration is reproducible, whatever the allocator."""
    was = cv2.ipp.useIPP()
    cv2.ipp.setUseIPP(False)
    try:
        yield
    finally:
        cv2.ipp.setUseIPP(was)


def _scaling(from_shape: tuple[int, int], to_shape: tuple[int, int]) -> np.ndarray:
    """The homography taking pixel centres of an image of ``from_shape`` to one of ``to_shape``
    covering the same field of view."""
    sx, sy = to_shape[1] / from_shape[1], to_shape[0] / from_shape[0]
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def _corner_shift(H: np.ndarray, H0: np.ndarray, shape: tuple[int, int]) -> float:
    h, w = shape
    c = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64).reshape(-1, 1, 2)
    return float(np.abs(cv2.perspectiveTransform(c, H) - cv2.perspectiveTransform(c, H0)).max())


def _representations(gr: np.ndarray, gc: np.ndarray, s: float
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(a, b, Sa, Sb): the current and reference gradient representations at ``s`` of the
    current image's size (the reference's at the same field of view) and their scalings."""
    a = gradient_representation(gc, s)
    b = gradient_representation(gr, s * gc.shape[1] / gr.shape[1])
    return a, b, _scaling(gc.shape, a.shape), _scaling(gr.shape, b.shape)


def dense_homography(ref: np.ndarray, cur: np.ndarray, H_init: np.ndarray | None = None,
                     levels_px: tuple[int, ...] | None = None) -> tuple[np.ndarray, float] | None:
    """(H_cur_ref, correlation) by ECC on the gradient representation, coarse-to-fine from
    ``H_init`` (default: identity up to the size ratio), or None when it diverges, correlates
    below DENSE_MIN_CORRELATION or moves a corner by more than DENSE_MAX_SHIFT."""
    gr, gc = _grey(ref), _grey(cur)
    H0 = _scaling(gr.shape, gc.shape) if H_init is None else np.asarray(H_init, np.float64)
    side = max(gc.shape)
    levels = sorted({min(1.0, L / side) for L in (DENSE_LEVELS if levels_px is None else levels_px)})
    with ThreadPoolExecutor(1) as pool:
        # The levels' representations do not depend on the homography: the finer ones are made
        # while ECC runs on the coarser (it releases the GIL).
        reps = [pool.submit(_representations, gr, gc, s) for s in levels]
        found = _ecc_levels(reps, H0, H_init is None)
        for f in reps:
            f.cancel()                                  # a level diverged: the finer ones are not needed
    if found is None:
        return None
    H_ref_cur, cc = found
    if not np.all(np.isfinite(H_ref_cur)) or abs(np.linalg.det(H_ref_cur)) < 1e-12:
        return None
    H = np.linalg.inv(H_ref_cur)
    H /= H[2, 2]
    if cc < DENSE_MIN_CORRELATION or _corner_shift(H, H0, gr.shape) > DENSE_MAX_SHIFT * side:
        return None
    return H, float(cc)


def _ecc_levels(reps: list, H0: np.ndarray, from_identity: bool) -> tuple[np.ndarray, float] | None:
    """(H_ref_cur, correlation) after ECC on each level's representations (futures of
    ``_representations``, coarse to fine) from H0 (H_cur_ref), or None when a level diverges."""
    H_ref_cur = np.linalg.inv(H0)                       # ECC warps the template (cur) into the input (ref)
    cc = 0.0
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, ECC_ITERATIONS, ECC_EPS)
    for k, level in enumerate(reps):
        a, b, Sa, Sb = level.result()
        starts = [Sb @ H_ref_cur @ np.linalg.inv(Sa)]
        if k == 0 and from_identity and a.shape == b.shape:
            # From identity ECC catches a few pixels at the coarsest level; a shift found by
            # phase correlation is a second start (a pair relocalized less well).
            with _without_ipp():
                (dx, dy), _ = cv2.phaseCorrelate(a, b)
            starts.append(np.array([[1, 0, dx], [0, 1, dy], [0, 0, 1.0]]) @ starts[0])
        best = None
        for W0 in starts:
            W = (W0 / W0[2, 2]).astype(np.float32)
            try:
                with _without_ipp():
                    c, W = cv2.findTransformECC(a, b, W, cv2.MOTION_HOMOGRAPHY, crit, None, 5)
            except cv2.error:
                continue                                 # did not converge (singular Hessian)
            if best is None or c > best[0]:
                best = (c, W)
        if best is None:
            return None
        cc, W = best
        H_ref_cur = np.linalg.inv(Sb) @ W.astype(np.float64) @ Sa
    return H_ref_cur, cc


def refine_by_flow(ref: np.ndarray, cur: np.ndarray, H: np.ndarray, max_side: int = FLOW_MAX_SIDE,
                   reps: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
                   ) -> tuple[np.ndarray, int] | None:
    """(H_cur_ref, tracked points) refined at up to ``max_side`` px (the detector's working
    resolution): the reference's gradient representation warped by ``H``, pyramidal LK of it on
    the current one's at corners (forward-backward checked), one homography on the tracked
    points (RANSAC FLOW_RANSAC_PX). None with fewer than FLOW_MIN_POINTS or when it moves a
    corner by more than FLOW_MAX_MOVE_PX (the coarse stages are within ~2 px). ``reps``: the
    two representations at that resolution (``_representations``) when already made."""
    gr, gc = _grey(ref), _grey(cur)
    s = min(1.0, max_side / max(gc.shape))
    a, b, Sa, Sb = _representations(gr, gc, s) if reps is None else reps
    bw = cv2.warpPerspective(b, Sa @ H @ np.linalg.inv(Sb), (a.shape[1], a.shape[0]), flags=cv2.INTER_LINEAR)
    # 8 bits for LK: the representation is ~1 on texture, a few units on strong edges.
    A, B = (np.clip(x * np.float32(64.0), 0, 255).astype(np.uint8) for x in (a, bw))
    p = cv2.goodFeaturesToTrack(B, FLOW_POINTS, 0.01, FLOW_SPACING_PX, blockSize=7)
    if p is None or len(p) < FLOW_MIN_POINTS:
        return None
    lk = dict(winSize=(FLOW_WINDOW_PX, FLOW_WINDOW_PX), maxLevel=2,
              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
    q, st, _ = cv2.calcOpticalFlowPyrLK(B, A, p, None, **lk)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(A, B, q, None, **lk)
    ok = (st.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((back - p).reshape(-1, 2), axis=1) < FLOW_FB_PX)
    if ok.sum() < FLOW_MIN_POINTS:
        return None
    x_ref = cv2.perspectiveTransform(p[ok].reshape(-1, 1, 2).astype(np.float64), np.linalg.inv(Sa @ H))
    x_cur = cv2.perspectiveTransform(q[ok].reshape(-1, 1, 2).astype(np.float64), np.linalg.inv(Sa))
    Hn, inl = cv2.findHomography(x_ref, x_cur, cv2.USAC_MAGSAC, FLOW_RANSAC_PX / s, maxIters=2000, confidence=0.999)
    if Hn is None or inl is None or int(inl.sum()) < FLOW_MIN_POINTS:
        return None
    Hn /= Hn[2, 2]
    if _corner_shift(Hn, H, gr.shape) > FLOW_MAX_MOVE_PX / s:
        return None
    return Hn, int(inl.sum())


@dataclass(frozen=True)
class RegisterConfig:
    """``feature_max_side``/``max_features``: RootSIFT's working resolution and cap (the coarse
    homography only seeds the dense stages); ``flow_max_side``: resolution of the last
    refinement (0: none, the ECC levels' result is kept)."""

    feature_max_side: int = FEATURE_MAX_SIDE
    max_features: int = FEATURE_MAX
    flow_max_side: int = FLOW_MAX_SIDE


def _features(ref: np.ndarray, cur: np.ndarray, ref_features: Features | None, cur_features: Features | None,
              config: RegisterConfig) -> tuple[Features, Features]:
    """Both images' features, the missing ones extracted side by side (SIFT releases the GIL)."""
    cfg = FeatureConfig(working_max_side=config.feature_max_side, max_features=config.max_features)
    todo = [img for img, f in ((ref, ref_features), (cur, cur_features)) if f is None]
    with ThreadPoolExecutor(2) as pool:
        got = list(pool.map(lambda im: extract_features(im, None, cfg), todo))
    fr = ref_features if ref_features is not None else got.pop(0)
    fc = cur_features if cur_features is not None else got.pop(0)
    return fr, fc


def _dense_refined(gr: np.ndarray, gc: np.ndarray, H_init: np.ndarray | None, config: RegisterConfig
                   ) -> tuple[np.ndarray, float] | None:
    """``dense_homography`` from H_init, refined by ``refine_by_flow`` unless ECC's finest level
    already ran at that resolution; the refinement's representations (independent of the
    homography) are made while ECC runs."""
    if min(max(gc.shape), config.flow_max_side) <= max(DENSE_LEVELS):
        return dense_homography(gr, gc, H_init)
    with ThreadPoolExecutor(1) as pool:
        reps = pool.submit(_representations, gr, gc, min(1.0, config.flow_max_side / max(gc.shape)))
        dense = dense_homography(gr, gc, H_init)
        if dense is None:
            return None
        f = refine_by_flow(gr, gc, dense[0], config.flow_max_side, reps.result())
    return dense if f is None else (f[0], dense[1])


def register(ref: np.ndarray, cur: np.ndarray, ref_features: Features | None = None,
             cur_features: Features | None = None, config: RegisterConfig = RegisterConfig()) -> Registration:
    """The best available H_cur_ref: features, else dense, else identity (see the module).
    Never raises for lack of texture or matches."""
    gr, gc = _grey(ref), _grey(cur)           # once for every dense stage
    try:
        fr, fc = _features(ref, cur, ref_features, cur_features, config)
        H, inliers = register_homography(ref, cur, fr, fc, with_inliers=True)
    except TooFewFeaturesError as exc:
        reason = str(exc)
    else:
        refined = _dense_refined(gr, gc, H, config)
        if refined is not None:
            return Registration(refined[0], RegistrationMethod.REFINED, refined[1])
        return Registration(H, RegistrationMethod.FEATURES, min(1.0, inliers / FEATURE_FULL_INLIERS))
    dense = _dense_refined(gr, gc, None, config)
    if dense is not None:
        log.info("%s; dense alignment instead (correlation %.2f)", reason, dense[1])
        return Registration(dense[0], RegistrationMethod.DENSE, dense[1])
    warning = f"{reason} and no dense alignment: images compared as they are (identity)"
    log.warning("%s", warning)
    return Registration(_scaling(ref.shape[:2], cur.shape[:2]), RegistrationMethod.IDENTITY, 0.0, warning)
