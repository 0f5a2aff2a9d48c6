"""Noise of the comparison cues, estimated from the pair itself, and the threshold for a stated
false-alarm rate.

A relocalized pair is mostly unchanged, so the bulk of each cue's values is what noise and the
new light do to it. The noise is measured per stratum of the comparable pixels (brightness of the
darker image x local texture of the current one: a dark or flat pixel's cues are noisier), as a
robust percentile; each cue is divided by its stratum's unit. The evidence's null tail is then
extrapolated from its bulk (between its median and its ``BULK_Q`` percentile, an exponential tail)
to the threshold that the stated fraction of unchanged pixels would pass. Changes, a few percent
of a pair at most, barely move either percentile. How much of the pair changed (its excess over
that tail) caps the threshold: a few small changes need the far tail, many can afford the bulk
(``pair_threshold``). A region whose own surroundings have a heavier tail than the pair's (where
the light moved) must stand out of them (``ring_test``).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .cues import sample

# Pixels per stratum below which the stratum falls back to the pair's global unit.
MIN_STRATUM_SAMPLES = 500
# The evidence's bulk: its median and this percentile fit the exponential null tail.
BULK_Q = 90.0


@dataclass(frozen=True)
class Strata:
    """Per-pixel stratum label (int32, 0..n-1) at working resolution and the number of strata."""

    labels: np.ndarray
    n: int


def _quantile_bins(x: np.ndarray, usable: np.ndarray, n_bins: int) -> np.ndarray:
    """Bin index 0..n_bins-1 of every pixel of ``x`` by the quantiles of its usable pixels."""
    if n_bins <= 1:
        return np.zeros(x.shape, np.int32)
    xs = sample(x)[sample(usable)]
    if xs.size == 0:
        return np.zeros(x.shape, np.int32)
    edges = np.percentile(xs, np.linspace(0, 100, n_bins + 1)[1:-1])
    return np.searchsorted(edges, x, side="right").astype(np.int32)


def make_strata(brightness: np.ndarray, texture: np.ndarray, usable: np.ndarray, n_brightness: int,
                n_texture: int) -> Strata:
    """Strata of equal population: ``n_brightness`` bins of ``brightness`` x ``n_texture`` bins of
    ``texture`` (both per-pixel maps), quantiles over the usable pixels."""
    b = _quantile_bins(brightness, usable, n_brightness)
    t = _quantile_bins(texture, usable, n_texture)
    return Strata(b * max(1, n_texture) + t, max(1, n_brightness) * max(1, n_texture))


def stratified_unit(cue: np.ndarray, strata: Strata, usable: np.ndarray, q: float,
                    floor: float) -> np.ndarray | np.float32:
    """Per-pixel unit of ``cue``: its ``q``-th percentile over the usable pixels of the pixel's
    stratum (at least ``floor``; a stratum with too few samples takes the global percentile). One
    stratum: a scalar."""
    cs, ls, us = sample(cue), sample(strata.labels), sample(usable)
    cu, lu = cs[us], ls[us]
    glob = max(float(np.percentile(cu, q)), floor) if cu.size else floor
    lut = np.full(strata.n, glob, np.float32)
    if strata.n > 1 and cu.size:
        order = np.argsort(lu, kind="stable")
        bounds = np.searchsorted(lu[order], np.arange(strata.n + 1))
        for k in range(strata.n):
            vals = cu[order[bounds[k]:bounds[k + 1]]]
            if vals.size >= MIN_STRATUM_SAMPLES:
                lut[k] = max(float(np.percentile(vals, q)), floor)
    return lut[0] if strata.n == 1 else lut[strata.labels]


# The excess over the null tail that estimates the changed share is counted at this tail rate:
# far enough out that the bulk's fit holds, near enough that most changes are beyond it.
SHARE_RATE = 1e-3


@dataclass(frozen=True)
class PairThreshold:
    """The base evidence threshold of a pair and what set it.

    ``tail``: where the pair's null tail (exponential through the evidence's median and BULK_Q
    percentile) passes ``rate``; ``share``: the estimated changed share of the comparable pixels
    (those beyond the tail at SHARE_RATE less the null's SHARE_RATE, at least 0); ``cap``: the
    upper bound the share allows; ``threshold``: the tail within [floor, cap]; ``null_rate``: the
    fraction of unchanged pixels the tail says pass ``threshold`` (``rate`` unless floor or cap
    bound it)."""

    threshold: float
    tail: float
    share: float
    cap: float
    median: float
    bulk: float
    null_rate: float


def _bulk(evidence: np.ndarray, usable: np.ndarray) -> tuple[np.ndarray, float, float]:
    """The usable evidence's regular subsample with its median and BULK_Q percentile."""
    es = sample(evidence)[sample(usable)]
    m, hi = (float(v) for v in np.percentile(es, [50.0, BULK_Q]))
    return es, m, hi


def tail_threshold(evidence: np.ndarray, usable: np.ndarray, rate: float) -> tuple[float, float, float]:
    """Threshold that a fraction ``rate`` of unchanged pixels passes, with the bulk's (median, BULK_Q
    percentile): an exponential tail P(E > t) = 0.5 exp(-(t - m) / b) through both."""
    _, m, hi = _bulk(evidence, usable)
    return float(_exponential_tail(m, hi, rate)), m, hi


def pair_threshold(evidence: np.ndarray, usable: np.ndarray, rate: float, floor: float, cap_few: float,
                   cap_many: float, share_few: float, share_many: float) -> PairThreshold:
    """The pair's base threshold: its null tail at ``rate``, at least ``floor``, at most a cap set by
    the estimated changed share: ``cap_few`` up to ``share_few``, ``cap_many`` from ``share_many``
    on, log-interpolated between.

    Precision is 1 - the false discovery rate, about (rate) / (rate + recall x share): a pair with a
    few small changes needs the far tail's rate, one with many can afford the bulk's."""
    es, m, hi = _bulk(evidence, usable)                  # sampled once for the tail and the share
    tail = float(_exponential_tail(m, hi, rate))
    beyond = np.count_nonzero(es > float(_exponential_tail(m, hi, SHARE_RATE))) / max(1, es.size)
    share = max(0.0, float(beyond) - SHARE_RATE)
    w = float(np.clip(np.log(max(share, 1e-9) / share_few) / np.log(share_many / share_few), 0.0, 1.0))
    cap = cap_few if w <= 0.0 else cap_many if w >= 1.0 else float(np.exp((1.0 - w) * np.log(cap_few) + w * np.log(cap_many)))
    t = float(np.clip(tail, floor, max(floor, cap)))
    return PairThreshold(t, tail, share, cap, m, hi, float(min(1.0, 0.5 * np.exp(-(t - m) / _tail_scale(m, hi)))))


def _tail_scale(m: np.ndarray | float, hi: np.ndarray | float) -> np.ndarray | float:
    """The scale b of the exponential tail P(E > t) = 0.5 exp(-(t - m) / b) through the median
    ``m`` and the BULK_Q percentile ``hi``."""
    return np.maximum(np.asarray(hi) - m, 1e-6) / np.log(0.5 / (1.0 - BULK_Q / 100.0))


def _exponential_tail(m: np.ndarray | float, hi: np.ndarray | float, rate: float) -> np.ndarray | float:
    """The threshold at ``rate`` of that tail."""
    return m + _tail_scale(m, hi) * np.log(0.5 / rate)


def ring_test(binary: np.ndarray, evidence: np.ndarray, comparable: np.ndarray, rate: float, t_pair: float,
              t_base: float, ring_px: int, gap_px: int = 1, min_ring: int = 50) -> np.ndarray:
    """``binary`` without the regions that do not stand out of their own surroundings.

    A region's surroundings (a ring ``gap_px``..``ring_px`` around it, comparable, outside every
    region) give a local exponential tail and its threshold at ``rate``; where that is above the
    pair's ``t_pair`` (a cast shadow's edge, a highlight's halo: the light moved there), the
    region's peak evidence must pass ``t_base`` times their ratio, elsewhere ``t_base`` (a region
    grown from the lowered thresholds only, ``agree_factor`` / fine outlines, must reach the base
    somewhere). A region with fewer than
    ``min_ring`` ring pixels is kept."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(binary.astype(np.uint8), connectivity=8)
    if n <= 1:
        return binary
    h, w = binary.shape
    keep = np.ones(n, bool)
    keep[0] = False
    free = comparable & ~binary
    r = ring_px + 1
    for k in range(1, n):
        x, y, bw, bh = stats[k, :4]
        x0, y0, x1, y1 = max(0, x - r), max(0, y - r), min(w, x + bw + r), min(h, y + bh + r)
        own = lab[y0:y1, x0:x1] == k
        # Distance to the region (cheaper than dilating by a disk ring_px wide).
        dist = cv2.distanceTransform((~own).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        ring = (dist > gap_px) & (dist <= ring_px) & free[y0:y1, x0:x1]
        if ring.sum() < min_ring:
            continue
        e = evidence[y0:y1, x0:x1]
        m, hi = np.percentile(e[ring], [50.0, BULK_Q])
        need = t_base * max(1.0, float(_exponential_tail(m, hi, rate)) / max(t_pair, 1e-6))
        keep[k] = float(e[own].max()) >= need
    return keep[lab]
