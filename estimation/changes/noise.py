"""Noise of the comparison cues, estimated from the pair itself, and the threshold for a stated
false-alarm rate.

A relocalized pair is mostly unchanged, so the bulk of each cue's values is what noise and the
new light do to it. The noise is measured per stratum of the comparable pixels (brightness of the
darker image x local texture of the current one: a dark or flat pixel's cues are noisier), as a
robust percentile; each cue is divided by its stratum's unit. The evidence's null tail is then
extrapolated from its bulk (between its median and its ``BULK_Q`` percentile, an exponential tail)
to the threshold that the stated fraction of unchanged pixels would pass. Changes, a few percent
of a pair at most, barely move either percentile.
"""
from __future__ import annotations

from dataclasses import dataclass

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


def tail_threshold(evidence: np.ndarray, usable: np.ndarray, rate: float) -> tuple[float, float, float]:
    """Threshold that a fraction ``rate`` of unchanged pixels passes, with the bulk's (median, BULK_Q
    percentile): an exponential tail P(E > t) = 0.5 exp(-(t - m) / b) through both."""
    es = sample(evidence)[sample(usable)]
    m, hi = (float(v) for v in np.percentile(es, [50.0, BULK_Q]))
    b = max(hi - m, 1e-6) / np.log(0.5 / (1.0 - BULK_Q / 100.0))
    return m + b * float(np.log(0.5 / rate)), m, hi
