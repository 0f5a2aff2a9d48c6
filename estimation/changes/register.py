"""Registration of the reference onto the current image when no geometry is given: a map for every pair.

Frames: ``H_cur_ref`` maps full-resolution reference pixels to current pixels (x_cur ~ H x_ref).
Most trusted first: a homography from RootSIFT matches, refined by a dense alignment (ECC,
coarse-to-fine) of the two images' normalised gradient magnitude, which a new light changes far
less than the grey levels (the texture's edges stay where they are): twenty inliers can still
be a wrong or a loose homography. When too few matches agree (a strong change of light leaves
some fifty matches, most of them wrong), the dense alignment alone, from identity (a relocalized
pair is close); at worst the images' frames are taken as they are (identity up to the size
ratio), with a warning and confidence 0.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import Enum

import cv2
import numpy as np

from ..errors import TooFewFeaturesError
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
# Confidence of a feature homography: its inliers over this many (100 inliers: 1).
FEATURE_FULL_INLIERS = 100


class RegistrationMethod(Enum):
    GIVEN = "given"          # the caller's geometry (the final estimate's inliers)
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
    g = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return g.astype(np.float32)


def gradient_representation(grey: np.ndarray, scale: float) -> np.ndarray:
    """Gradient magnitude at ``scale`` of the image, divided by its local mean (GRAD_NORM_SIGMA):
    edges of the texture, about independent of the light's strength and direction."""
    g = grey if scale == 1.0 else cv2.resize(grey, (max(8, round(grey.shape[1] * scale)),
                                                    max(8, round(grey.shape[0] * scale))),
                                             interpolation=cv2.INTER_AREA)
    b = cv2.GaussianBlur(g, (0, 0), GRAD_SIGMA)
    m = cv2.magnitude(cv2.Sobel(b, cv2.CV_32F, 1, 0), cv2.Sobel(b, cv2.CV_32F, 0, 1))
    return m / (cv2.GaussianBlur(m, (0, 0), GRAD_NORM_SIGMA) + np.float32(1.0))


def _scaling(from_shape: tuple[int, int], to_shape: tuple[int, int]) -> np.ndarray:
    """The homography taking pixel centres of an image of ``from_shape`` to one of ``to_shape``
    covering the same field of view."""
    sx, sy = to_shape[1] / from_shape[1], to_shape[0] / from_shape[0]
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def _corner_shift(H: np.ndarray, H0: np.ndarray, shape: tuple[int, int]) -> float:
    h, w = shape
    c = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], np.float64).reshape(-1, 1, 2)
    return float(np.abs(cv2.perspectiveTransform(c, H) - cv2.perspectiveTransform(c, H0)).max())


def dense_homography(ref: np.ndarray, cur: np.ndarray, H_init: np.ndarray | None = None
                     ) -> tuple[np.ndarray, float] | None:
    """(H_cur_ref, correlation) by ECC on the gradient representation, coarse-to-fine from
    ``H_init`` (default: identity up to the size ratio), or None when it diverges, correlates
    below DENSE_MIN_CORRELATION or moves a corner by more than DENSE_MAX_SHIFT."""
    gr, gc = _grey(ref), _grey(cur)
    H0 = _scaling(gr.shape, gc.shape) if H_init is None else np.asarray(H_init, np.float64)
    side = max(gc.shape)
    levels = sorted({min(1.0, L / side) for L in DENSE_LEVELS})
    H_ref_cur = np.linalg.inv(H0)                       # ECC warps the template (cur) into the input (ref)
    cc = 0.0
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, ECC_ITERATIONS, ECC_EPS)
    for s in levels:
        a = gradient_representation(gc, s)
        b = gradient_representation(gr, s * gc.shape[1] / gr.shape[1])
        Sa, Sb = _scaling(gc.shape, a.shape), _scaling(gr.shape, b.shape)
        W = (Sb @ H_ref_cur @ np.linalg.inv(Sa)).astype(np.float32)
        W /= W[2, 2]
        try:
            cc, W = cv2.findTransformECC(a, b, W, cv2.MOTION_HOMOGRAPHY, crit, None, 5)
        except cv2.error:
            return None                                  # did not converge (singular Hessian)
        H_ref_cur = np.linalg.inv(Sb) @ W.astype(np.float64) @ Sa
    if not np.all(np.isfinite(H_ref_cur)) or abs(np.linalg.det(H_ref_cur)) < 1e-12:
        return None
    H = np.linalg.inv(H_ref_cur)
    H /= H[2, 2]
    if cc < DENSE_MIN_CORRELATION or _corner_shift(H, H0, gr.shape) > DENSE_MAX_SHIFT * side:
        return None
    return H, float(cc)


def register(ref: np.ndarray, cur: np.ndarray, ref_features: Features | None = None,
             cur_features: Features | None = None) -> Registration:
    """The best available H_cur_ref: features, else dense, else identity (see the module).
    Never raises for lack of texture or matches."""
    try:
        H, inliers = register_homography(ref, cur, ref_features, cur_features, with_inliers=True)
    except TooFewFeaturesError as exc:
        reason = str(exc)
    else:
        refined = dense_homography(ref, cur, H)
        if refined is not None:
            return Registration(refined[0], RegistrationMethod.REFINED, refined[1])
        return Registration(H, RegistrationMethod.FEATURES, min(1.0, inliers / FEATURE_FULL_INLIERS))
    dense = dense_homography(ref, cur)
    if dense is not None:
        log.info("%s; dense alignment instead (correlation %.2f)", reason, dense[1])
        return Registration(dense[0], RegistrationMethod.DENSE, dense[1])
    warning = f"{reason} and no dense alignment: images compared as they are (identity)"
    log.warning("%s", warning)
    return Registration(_scaling(ref.shape[:2], cur.shape[:2]), RegistrationMethod.IDENTITY, 0.0, warning)
