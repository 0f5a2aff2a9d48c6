"""Two exposures of one view fused for the change map: where the long exposure clips, the short
one mapped into the long one's levels.

A clipped pixel (any channel >= detect.SATURATED) carries no information, so the detector
cannot compare it; a bright surface (white plaster under the inspection light) clips the
inspection image and hides its changes. The rig then takes a second, shorter exposure of the
same view (daemon/inspection.py) and this module fuses the two.

The camera's response is not known in general. The mapping short -> long is estimated per
channel from the pixels valid in both, as a power law in the encoded levels, L = a S^b: it is
monotone (b > 0) and it extends past the top of the long exposure's range, which is where it is
needed. For a camera whose response is a power law (the twin's gamma 2.2) b = 1 and a is the
exposure ratio to the power 1/gamma, so the fit checks itself (``ResponseFit.gamma``).

The fused image is in the long exposure's levels multiplied by one global factor (``scale``,
<= 1) that brings its brightest pixel below detect.SATURATED: for a power-law response that is
the same image as one exposure shorter by scale^gamma that clips nowhere, so its chromaticity
and its locally normalised structure (the detector's cues, cues.py) are those of the long
exposure, and the reference is compared with it as with any image under another light. Pixels
clipped in both exposures stay clipped (255): still no information there.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import EstimationError
from .detect import DARK, SATURATED

# The long exposure's levels that fit the response: above the toe, where read noise through the
# gamma bends the mean (twin: from 24 the fitted power is 1.03-1.06 instead of 1, from 48 it is
# 0.997-0.999), below the shoulder where a channel starts to clip (and the optics' blur spreads it).
FIT_LOW = 48
FIT_HIGH = 235
# From KNEE to SATURATED the long exposure's weight falls linearly to 0 (no seam where the
# sources meet), and every pixel within MARGIN_PX of such a pixel takes the same weight.
KNEE = 230
MARGIN_PX = 2
# A response fit needs this many pixels valid in both exposures, on this many distinct levels.
MIN_FIT_PX = 2000
MIN_FIT_LEVELS = 8
FIT_SAMPLE_STEP = 2          # every 2nd row and column: ~600 000 pixels of a 1920x1280 pair
POWER_RANGE = (0.5, 2.0)     # a response further from a power law than this is refused
MAX_FIT_RMS = 8.0            # levels: the exposures disagree more (something moved)


@dataclass(frozen=True)
class ResponseFit:
    """Long = gain * short ** power per channel (8-bit levels); fitted on ``n_px`` pixels
    valid in both exposures, ``rms`` the residual (long levels) of the per-level means."""

    gain: tuple[float, ...]
    power: tuple[float, ...]
    n_px: int
    rms: float

    def apply(self, short: np.ndarray) -> np.ndarray:
        """``short`` (HxW or HxWxC levels) in the long exposure's levels, float32."""
        s = np.maximum(short.astype(np.float32), np.float32(0.0))
        if s.ndim == 2:
            return np.float32(self.gain[0]) * s ** np.float32(self.power[0])
        return np.stack([np.float32(a) * s[..., c] ** np.float32(b)
                         for c, (a, b) in enumerate(zip(self.gain, self.power))], axis=-1)

    def gamma(self, exposure_ratio: float) -> float:
        """The gamma that the fitted gains imply for an exposure ratio long / short (> 1)
        (the twin's sensor: its own gamma; NaN when it cannot be said)."""
        a = float(np.exp(np.mean(np.log(self.gain))))
        if exposure_ratio <= 1.0 or a <= 1.0:
            return math.nan
        return math.log(exposure_ratio) / math.log(a)


@dataclass(frozen=True)
class FusedExposure:
    """The fused image (uint8, like the inputs) and how it was made: ``scale`` the global
    factor applied to the long exposure's levels, ``from_short`` the share of the pixels taken
    (wholly or partly) from the short exposure, ``clipped_long`` / ``clipped`` the clipped share
    of the long exposure and of the fused image."""

    image: np.ndarray
    fit: ResponseFit
    scale: float
    from_short: float
    clipped_long: float
    clipped: float

    def to_json(self) -> dict:
        return {"scale": round(self.scale, 4), "from_short": round(self.from_short, 5),
                "clipped_long": round(self.clipped_long, 5), "clipped": round(self.clipped, 5),
                "response_gain": [round(g, 4) for g in self.fit.gain],
                "response_power": [round(p, 4) for p in self.fit.power],
                "response_rms": round(self.fit.rms, 3), "response_px": self.fit.n_px}


def _channel_max(image: np.ndarray) -> np.ndarray:
    """The largest channel per pixel (HxW; ndarray.max over a last axis of 3 is ~10x slower)."""
    if image.ndim == 2:
        return image
    return np.maximum(np.maximum(image[..., 0], image[..., 1]), image[..., 2])


def clipped_mask(image: np.ndarray) -> np.ndarray:
    """Pixels with any channel at or above detect.SATURATED (as 8-bit levels)."""
    return _channel_max(image) >= SATURATED


def clipped_fraction(image: np.ndarray) -> float:
    """The share of the image's pixels that clip (``clipped_mask``)."""
    return float(clipped_mask(image).mean())


def _check(long: np.ndarray, short: np.ndarray) -> None:
    for what, im in (("long", long), ("short", short)):
        if not isinstance(im, np.ndarray) or im.dtype != np.uint8 or im.ndim not in (2, 3):
            raise EstimationError(f"exposure fusion: the {what} exposure must be an HxW or HxWx3 uint8 array")
    if long.shape != short.shape:
        raise EstimationError(f"exposure fusion: the exposures differ in shape ({long.shape} vs {short.shape})")


def fit_response(long: np.ndarray, short: np.ndarray) -> ResponseFit:
    """Long = a * short^b per channel from the pixels valid in both (uint8, same view).

    Pixels with every channel within [FIT_LOW, FIT_HIGH] in the long exposure and above DARK,
    below SATURATED in the short; per long level the mean short level; a weighted line in
    log-log through them. EstimationError when too few pixels agree, or the response is not
    a monotone power law near b = 1 within POWER_RANGE, or the fit is worse than MAX_FIT_RMS.
    """
    _check(long, short)
    k = FIT_SAMPLE_STEP
    lo = long[::k, ::k].reshape(-1, 1 if long.ndim == 2 else long.shape[2]).astype(np.int32)
    sh = short[::k, ::k].reshape(lo.shape).astype(np.int32)
    ok = (lo.min(1) >= FIT_LOW) & (lo.max(1) <= FIT_HIGH) & (sh.min(1) > DARK) & (sh.max(1) < SATURATED)
    n = int(ok.sum())
    if n < MIN_FIT_PX:
        raise EstimationError(f"exposure fusion: {n} pixels valid in both exposures, need {MIN_FIT_PX}")
    gains, powers, sq, cnt = [], [], 0.0, 0
    for c in range(lo.shape[1]):
        # Binned on the long exposure's levels (its noise is the smaller): the mean short level
        # per long level (a median of integer levels is off by up to half a level). Binned the
        # other way, a level of the noisier short exposure collects the noise tails of a
        # populous neighbour and bends the curve.
        l, s = lo[ok, c], sh[ok, c]
        counts = np.bincount(l, minlength=256)
        sums = np.bincount(l, weights=s.astype(np.float64), minlength=256)
        keep = counts >= 20
        if int(keep.sum()) < MIN_FIT_LEVELS:
            raise EstimationError(f"exposure fusion: channel {c} spans {int(keep.sum())} levels in both exposures, "
                                  f"need {MIN_FIT_LEVELS}")
        levels = np.arange(256)
        med = sums[keep] / counts[keep]
        if med.min() <= 0:
            raise EstimationError(f"exposure fusion: channel {c} of the short exposure is black where the long is not")
        x, y, w = np.log(levels[keep].astype(np.float64)), np.log(med), np.sqrt(counts[keep].astype(np.float64))
        inv_b, c0 = np.polyfit(x, y, 1, w=w)              # log S = c0 + log L / b
        b = 1.0 / inv_b if inv_b > 0 else math.inf
        if not POWER_RANGE[0] <= b <= POWER_RANGE[1]:
            raise EstimationError(f"exposure fusion: channel {c}'s response power {b:.2f} is outside "
                                  f"[{POWER_RANGE[0]:g}, {POWER_RANGE[1]:g}]")
        log_a = -c0 * b
        res = levels[keep] - np.exp(log_a + b * y)
        sq += float(np.sum(counts[keep] * res ** 2))
        cnt += int(counts[keep].sum())
        gains.append(float(np.exp(log_a)))
        powers.append(float(b))
    rms = math.sqrt(sq / max(cnt, 1))
    fit = ResponseFit(tuple(gains), tuple(powers), n, rms)
    if rms > MAX_FIT_RMS:
        raise EstimationError(f"exposure fusion: the exposures disagree by {rms:.1f} levels rms after the fit "
                              f"(> {MAX_FIT_RMS:g}: did the view move between them?)")
    if any(a * 200.0 ** b <= 200.0 for a, b in zip(gains, powers)):
        raise EstimationError("exposure fusion: the second exposure is not the shorter one")
    return fit


def fuse_exposures(long: np.ndarray, short: np.ndarray) -> FusedExposure:
    """The long exposure where it is below KNEE (and MARGIN_PX from a pixel that is not), the
    short one mapped into its levels (``fit_response``) where it clips, blended in between;
    then one global factor brings the fused levels below SATURATED (module docstring).
    EstimationError (from the fit) when the two exposures cannot be related."""
    fit = fit_response(long, short)
    L = long.astype(np.float32)
    M = fit.apply(short)
    top = _channel_max(long).astype(np.float32)
    w = np.clip((np.float32(SATURATED) - top) / np.float32(SATURATED - KNEE), 0.0, 1.0)
    w = cv2.erode(w, np.ones((2 * MARGIN_PX + 1, 2 * MARGIN_PX + 1), np.uint8), borderType=cv2.BORDER_REPLICATE)
    wc = w[..., None] if long.ndim == 3 else w
    F = wc * L + (np.float32(1.0) - wc) * M
    # where the short exposure is needed but clips too, nothing is known: it stays clipped
    lost = clipped_mask(short) & (w < 1.0)
    F_known = _channel_max(F)[~lost]
    peak = float(F_known.max()) if F_known.size else 0.0
    scale = min(1.0, (SATURATED - 1) / peak) if peak > 0 else 1.0
    out = np.clip(np.rint(F * np.float32(scale)), 0, SATURATED - 1).astype(np.uint8)
    out[lost] = 255
    return FusedExposure(out, fit, scale, float((w < 1.0).mean()), float((top >= SATURATED).mean()),
                         float(lost.mean()))
