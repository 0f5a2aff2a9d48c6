"""``detect_changes``: change probability, binary map and regions between a reference and the
relocalized current image, in the current image's full-resolution pixel frame (README.md here)."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import InputError
from ..types import PlaneSegmentation
from .align import DenseWarp, PlaneWarp, align
from .cues import (blur, chroma_difference, chromaticity, colour_gains, in_strips, ln_difference, local_chroma_balance,
                   sample, structure_dissimilarity)
from .noise import Strata, make_strata, pair_threshold, ring_test, stratified_unit
from .regions import ChangeRegion, extract_regions
from .register import Registration, RegistrationMethod, register

# Working resolution (longest side, px): 1920 keeps a 3 px change at 5760 px one working pixel
# and the whole detector within its time budget (README.md: Time).
WORK_MAX_SIDE = 1920
# Sensor limits (8-bit levels): at or above SATURATED a channel is clipped (highlights); below
# DARK the signal is noise (shadow cores). Both are "cannot be compared".
SATURATED = 250
DARK = 8
# Noise strata are formed at this decimation; texture = the current image's grey standard
# deviation over about NOISE_TEXTURE_PX (working px).
NOISE_DECIMATION = 4
NOISE_TEXTURE_PX = 16


@dataclass(frozen=True)
class ChangeConfig:
    """Parameters (tuned on FGCD Db-1/Db-2 and twin/scenes/tune/, see README.md here).

    Sizes in working pixels (WORK_MAX_SIDE). Each cue is divided by its own ``scale_percentile``
    over the comparable pixels of its noise stratum (``noise_brightness_bins`` x
    ``noise_texture_bins``; noise.py), at least its floor: the unit is what the bulk of an image
    pair, mostly unchanged, reaches under its light. Evidence = sum of both. The base threshold is
    what a fraction ``false_alarm_rate`` of unchanged pixels would pass (the evidence's null tail
    extrapolated from its bulk), at least ``evidence_min`` and at most a cap set by the pair's
    estimated changed share: ``evidence_max`` up to ``share_few``, ``evidence_many`` from
    ``share_many`` on (noise.py ``pair_threshold``); ``ring_px``: a region whose surroundings
    (a ring that wide) have a heavier tail than the pair's must pass the base threshold times their
    ratio at its peak (0: off; noise.py ``ring_test``); times
    ``lone_factor`` where one cue is below ``lone_other``; times ``agree_factor`` where both are
    at ``agree_cue`` or more inside a compact blob (evidence >= ``agree_support``, at most
    ``agree_max_px`` across). Probability = logistic(slope * (evidence / threshold - 1)).
    ``fine_chroma_*``: the evidence is also formed with the chroma cue smoothed by
    ``fine_chroma_sigma`` (its own unit), times ``fine_chroma_weight`` (0: off), and the larger
    kept. ``fine_*``: outlines at a finer scale (same units). ``compare_clipped``: pixels
    clipped in one image only are compared (by colour); off, any clipped pixel is not comparable.
    ``chroma_materials``: the local colour balance follows a material's edge that both images
    show, with this many materials (clusters of chromaticity, e.g. 24; 0: off, the default;
    light.py), each material's medians over ``chroma_material_window`` times ``chroma_balance_px``.
    ``min_area_px``: smallest region (full-res px).
    """

    ln_sigma: float = 3.0
    ncc_sigma: float = 6.0
    ln_floor: float = 4.0
    chroma_sigma: float = 2.0
    fine_chroma_sigma: float = 0.7
    fine_chroma_weight: float = 0.9
    chroma_eps: float = 10.0
    chroma_dark_sum: float = 300.0
    chroma_balance_px: float = 41.0
    chroma_balance_max: float = 0.015
    chroma_materials: int = 0
    chroma_material_window: float = 3.0
    chroma_dark_power: float = 1.5
    shift_px: int = 1
    scale_percentile: float = 90.0
    structure_floor: float = 0.15
    chroma_floor: float = 0.015
    false_alarm_rate: float = 3e-5
    evidence_min: float = 1.5
    evidence_max: float = 10.0
    evidence_many: float = 3.0
    share_few: float = 3e-4
    share_many: float = 1e-3
    ring_px: int = 48
    noise_brightness_bins: int = 1
    noise_texture_bins: int = 1
    compare_clipped: bool = False
    slope: float = 4.0
    fine_sigma: float = 1.0
    fine_evidence: float = 2.0
    fine_ln_sigma: float = 1.0
    open_px: int = 1
    min_area_px: float = 8.0
    agree_factor: float = 0.7
    agree_cue: float = 0.9
    agree_support: float = 1.5
    lone_factor: float = 1.2
    lone_other: float = 0.5
    agree_max_px: int = 30
    work_max_side: int = WORK_MAX_SIDE

    def __post_init__(self) -> None:
        for name in ("ln_sigma", "ncc_sigma", "chroma_sigma", "chroma_eps", "chroma_dark_sum", "structure_floor", "chroma_floor",
                     "evidence_min", "slope", "fine_sigma", "fine_evidence", "agree_factor", "agree_cue",
                     "agree_support", "lone_factor", "agree_max_px"):
            if not float(getattr(self, name)) > 0:
                raise InputError(f"changes: {name} must be > 0, got {getattr(self, name)}")
        if not 50.0 <= self.scale_percentile < 100.0:
            raise InputError(f"changes: scale_percentile must be in [50, 100), got {self.scale_percentile}")
        if not 0 <= self.shift_px <= 4 or not 0 <= self.open_px <= 4:
            raise InputError("changes: shift_px and open_px must be 0..4")
        if self.lone_other < 0:
            raise InputError(f"changes: lone_other must be >= 0, got {self.lone_other}")
        if not 0 <= self.fine_chroma_weight <= 1 or not self.fine_chroma_sigma > 0:
            raise InputError("changes: fine_chroma_weight must be in [0, 1] and fine_chroma_sigma > 0")
        if self.chroma_balance_px < 0 or self.chroma_balance_max < 0 or self.chroma_dark_power < 0:
            raise InputError("changes: chroma_balance_px, chroma_balance_max and chroma_dark_power must be >= 0")
        if not 1e-6 <= self.false_alarm_rate <= 0.2:
            raise InputError(f"changes: false_alarm_rate must be in [1e-6, 0.2], got {self.false_alarm_rate}")
        if not self.evidence_min <= self.evidence_many <= self.evidence_max:
            raise InputError("changes: need evidence_min <= evidence_many <= evidence_max")
        if not 0 < self.share_few < self.share_many < 1:
            raise InputError(f"changes: need 0 < share_few < share_many < 1, got {self.share_few}, {self.share_many}")
        if not 0 <= self.ring_px <= 256:
            raise InputError(f"changes: ring_px must be 0..256, got {self.ring_px}")
        if not (1 <= self.noise_brightness_bins <= 16 and 1 <= self.noise_texture_bins <= 16):
            raise InputError("changes: noise_brightness_bins and noise_texture_bins must be 1..16")
        if not 0 <= self.chroma_materials <= 64 or not self.chroma_material_window >= 1:
            raise InputError("changes: chroma_materials must be 0..64 and chroma_material_window >= 1")
        if self.work_max_side < 64:
            raise InputError(f"changes: work_max_side must be >= 64, got {self.work_max_side}")


@dataclass(frozen=True)
class ChangeResult:
    """Maps in the current image's full-resolution frame (H x W of CUR).

    ``probability``: float32 in [0, 1] (0 where not comparable); ``changed``: bool;
    ``comparable``: bool (False: outside the warped reference, plane borders, saturated, dark);
    ``ref_aligned``: the reference warped into the current frame (uint8, like CUR);
    ``H_cur_ref``: the global homography (full-res px, x_cur ~ H x_ref); ``registration``: how
    it was found, with a confidence and a warning (register.py).
    """

    probability: np.ndarray
    changed: np.ndarray
    comparable: np.ndarray
    ref_aligned: np.ndarray
    regions: list[ChangeRegion]
    H_cur_ref: np.ndarray
    planes_warped: int
    seconds: float
    diagnostics: dict = field(default_factory=dict)
    registration: Registration | None = None

    def changed_fraction(self) -> float:
        return float(self.changed.mean())

    def regions_json(self) -> dict:
        return {"regions": [r.to_json() for r in self.regions], "n_regions": len(self.regions),
                "changed_fraction": round(self.changed_fraction(), 6),
                "comparable_fraction": round(float(self.comparable.mean()), 6),
                "H_cur_ref": np.asarray(self.H_cur_ref).tolist(), "planes_warped": self.planes_warped,
                "registration": None if self.registration is None else self.registration.to_json(),
                "seconds": round(self.seconds, 4)}


def _check_image(img: np.ndarray, what: str) -> np.ndarray:
    if not isinstance(img, np.ndarray) or img.dtype not in (np.uint8, np.uint16):
        raise InputError(f"changes: {what} image must be a uint8 or uint16 numpy array")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise InputError(f"changes: {what} image must be HxW or HxWx3, got shape {img.shape}")
    if min(img.shape[:2]) < 32:
        raise InputError(f"changes: {what} image too small ({img.shape[1]}x{img.shape[0]}), need >= 32x32")
    if img.dtype == np.uint16:
        top = float(img.max())
        img = cv2.convertScaleAbs(img, alpha=255.0 / top) if top > 0 else np.zeros(img.shape, np.uint8)
    return np.ascontiguousarray(img)


def _grey_like(img: np.ndarray) -> bool:
    """A 3-channel image whose channels are equal (a grey camera stored as BGR)."""
    return bool(np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 1], img[..., 2]))


def _resize(img: np.ndarray, s: float) -> np.ndarray:
    if s == 1.0:
        return img
    return cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)), interpolation=cv2.INTER_AREA)


def _bgr(img: np.ndarray) -> np.ndarray:
    return img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def _mm2_per_px(depth_m, K: np.ndarray | None, shape_full: tuple[int, int], work_shape: tuple[int, int]) -> np.ndarray | None:
    """Surface area (mm^2) of one full-res pixel at working resolution, fronto-parallel: (Z/fx)(Z/fy)."""
    if depth_m is None or K is None:
        return None
    K = np.asarray(K, np.float64)
    if np.isscalar(depth_m):
        Z = np.full(work_shape, float(depth_m), np.float32)
    else:
        d = np.asarray(depth_m, np.float32)
        if d.shape != shape_full:
            raise InputError(f"changes: depth map shape {d.shape} does not match the current image {shape_full}")
        Z = cv2.resize(d, (work_shape[1], work_shape[0]), interpolation=cv2.INTER_NEAREST)
    Z = np.where(np.isfinite(Z) & (Z > 0), Z, np.nan)
    return (Z / K[0, 0]) * (Z / K[1, 1]) * 1e6


def _drop_small(binary: np.ndarray, min_area: float) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(binary.astype(np.uint8), connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= min_area
    keep[0] = False
    return keep[lab]


def _evidence(st: np.ndarray, ch: np.ndarray | None, units: tuple[float, float]) -> np.ndarray:
    return st / units[0] if ch is None else st / units[0] + ch / units[1]


def _percentile_unit(x: np.ndarray, usable: np.ndarray, q: float, floor: float) -> float:
    return max(float(np.percentile(sample(x)[sample(usable)], q)), floor)


def _refine_extent(binary: np.ndarray, fine: np.ndarray, comparable: np.ndarray, fine_evidence: float) -> np.ndarray:
    """Outlines at a finer scale: the windowed cues spread a change by about their window, so each
    detected region keeps only its pixels (within 2 px of it) whose windowless evidence passes."""
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    near = cv2.dilate(binary.astype(np.uint8), grow) > 0
    keep = near & (fine >= fine_evidence) & comparable
    keep = cv2.morphologyEx(keep.astype(np.uint8), cv2.MORPH_CLOSE, grow) > 0
    return keep & near


def _noise_strata(rg: np.ndarray, cg: np.ndarray, comparable: np.ndarray, config: ChangeConfig) -> Strata:
    """Noise strata: brightness of the darker image x local texture (grey standard deviation over
    ~NOISE_TEXTURE_PX) of the current one, at 1/NOISE_DECIMATION resolution (both vary slowly)."""
    if config.noise_brightness_bins * config.noise_texture_bins <= 1:
        return Strata(np.zeros(rg.shape, np.int32), 1)
    h, w = rg.shape
    f = NOISE_DECIMATION if min(h, w) >= 16 * NOISE_DECIMATION else 1
    small = (max(1, w // f), max(1, h // f))
    down = (lambda x: x) if f == 1 else (lambda x: cv2.resize(x, small, interpolation=cv2.INTER_AREA))
    bright = np.minimum(down(rg), down(cg))
    c = down(cg)
    c2 = down(cg * cg)
    sig = NOISE_TEXTURE_PX / f / 2
    texture = np.sqrt(np.maximum(blur(c2, sig) - blur(c, sig) ** 2, 0))
    usable = down(comparable.astype(np.uint8)) > 0 if f > 1 else comparable
    st = make_strata(bright, texture, usable, config.noise_brightness_bins, config.noise_texture_bins)
    if f == 1:
        return st
    return Strata(cv2.resize(st.labels, (w, h), interpolation=cv2.INTER_NEAREST), st.n)


def _agreeing_compact(st_u: np.ndarray, ch_u: np.ndarray, evidence: np.ndarray, comparable: np.ndarray,
                      agree_threshold: float, config: ChangeConfig) -> np.ndarray:
    """Weak changes both cues see: pixels passing ``agree_threshold`` with each cue at ``agree_cue``
    units or more, inside a compact blob of support (evidence >= ``agree_support``, at most
    ``agree_max_px`` across)."""
    support = (evidence >= config.agree_support) & comparable
    n, lab, stats, _ = cv2.connectedComponentsWithStats(support.astype(np.uint8), connectivity=8)
    compact = np.maximum(stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT]) <= config.agree_max_px
    compact[0] = False
    return compact[lab] & (evidence >= agree_threshold) & (st_u >= config.agree_cue) & (ch_u >= config.agree_cue)


def detect_changes(ref: np.ndarray, cur: np.ndarray, *, H_cur_ref: np.ndarray | None = None,
                   registration: Registration | None = None,
                   ref_planes: PlaneSegmentation | None = None, plane_warps: list[PlaneWarp] | tuple = (),
                   dense_warp: DenseWarp | None = None, depth_m: np.ndarray | float | None = None, K: np.ndarray | None = None,
                   config: ChangeConfig = ChangeConfig()) -> ChangeResult:
    """Changes of ``cur`` against ``ref`` (BGR or grey, uint8/uint16, sizes may differ).

    Geometry, most specific first: ``dense_warp`` (per pixel, where known: align.py), ``plane_warps`` (per reference plane of ``ref_planes``,
    H_cur_ref each) over ``H_cur_ref`` (global, full-res px, x_cur ~ H x_ref); with neither, one
    homography from SIFT matches, else a dense alignment, else identity (register.py: every pair
    gets a map; ``registration`` in the result says which; a ``registration`` given replaces
    ``H_cur_ref``). ``depth_m`` (current-frame Z in metres: HxW of CUR or one
    number) and ``K`` (current camera) give region areas in mm^2. Raises InputError on bad
    input.
    """
    t0 = time.perf_counter()
    ref = _check_image(ref, "reference")
    cur = _check_image(cur, "current")
    if (ref.ndim == 3) != (cur.ndim == 3):
        ref, cur = _bgr(ref), _bgr(cur)
    if ref_planes is not None and ref_planes.labels.ndim != 2:
        raise InputError("changes: reference plane labels must be a 2-D array")
    if registration is not None:
        reg = registration
    elif H_cur_ref is not None:
        reg = Registration(np.asarray(H_cur_ref, np.float64), RegistrationMethod.GIVEN, 1.0)
    else:
        reg = register(ref, cur)
    H = reg.H_cur_ref
    h_full, w_full = cur.shape[:2]
    s = min(1.0, config.work_max_side / float(max(h_full, w_full)))
    cur_w = _resize(cur, s)
    ref_w = _resize(ref, s)
    al = align(ref_w, cur_w.shape[:2], s, H, ref_planes, plane_warps, dense_warp)
    t_align = time.perf_counter() - t0
    rb = [p.astype(np.float32) for p in cv2.split(_bgr(al.ref_in_cur))]
    cb = [p.astype(np.float32) for p in cv2.split(_bgr(cur_w))]
    rg, cg = (rb[0] + rb[1] + rb[2]) / 3, (cb[0] + cb[1] + cb[2]) / 3
    sat = (np.maximum(np.maximum(rb[0], rb[1]), rb[2]) >= SATURATED)
    sat_cur = np.maximum(np.maximum(cb[0], cb[1]), cb[2]) >= SATURATED
    # Clipped in both images: nothing to compare. Clipped in one only is compared: a change to a
    # bright material (white powder, bare plaster) clips the image that shows it.
    clipped_one = (sat ^ sat_cur) if config.compare_clipped else np.zeros_like(sat)
    sat = (sat & sat_cur) if config.compare_clipped else (sat | sat_cur)
    bad = sat | (rg < DARK) | (cg < DARK)
    bad = cv2.dilate(bad.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    comparable = al.valid & ~al.border & ~bad
    if not comparable.any():
        raise InputError("changes: no pixel of the images can be compared (no overlap, or saturated/dark)")
    regions_lab = np.zeros(cg.shape, np.int16)
    if ref_planes is not None and al.per_plane:
        lab_ref = cv2.resize(ref_planes.labels.astype(np.int16), (ref_w.shape[1], ref_w.shape[0]),
                             interpolation=cv2.INTER_NEAREST)
        S = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1.0]])
        regions_lab = cv2.warpPerspective(lab_ref, S @ H @ np.linalg.inv(S), (cg.shape[1], cg.shape[0]),
                                          flags=cv2.INTER_NEAREST)
    colour = ref.ndim == 3 and cur.ndim == 3 and not (_grey_like(ref_w) and _grey_like(cur_w))   # grey: structure only
    st = in_strips(lambda a, b: structure_dissimilarity(a, b, config.ln_sigma, config.ncc_sigma, config.ln_floor,
                                                        config.shift_px), [rg, cg])
    if colour:
        c_ref, c_cur = chromaticity(rb, config.chroma_eps), chromaticity(cb, config.chroma_eps)
        s_ref, s_cur = rb[0] + rb[1] + rb[2], cb[0] + cb[1] + cb[2]
        gains = colour_gains(c_ref, c_cur, regions_lab, comparable)
        if config.chroma_balance_px:
            # Gains per region, then a local additive balance: a highlight adds the illuminant's
            # colour and mixed light tints a surface smoothly; a stain is compact.
            c_ref = local_chroma_balance(c_ref, c_cur, gains, s_ref, s_cur, config.chroma_balance_px,
                                         config.chroma_balance_max, config.chroma_materials,
                                         config.chroma_material_window)
        else:
            c_ref = [c * g for c, g in zip(c_ref, gains)]
        # One shift search serves both scales: only the smoothing differs.
        # Chromaticity noise grows as 1 / brightness (and faster after the camera's gamma): a
        # pixel darker than chroma_dark_sum (b + g + r, both images) weighs in proportionally less.
        dark_w = np.minimum(np.minimum(s_ref, s_cur) / np.float32(config.chroma_dark_sum),
                            np.float32(1.0))
        if config.chroma_dark_power != 1.0:
            dark_w **= np.float32(config.chroma_dark_power)
        chd = in_strips(lambda *x: chroma_difference(x[0:3], x[3:6], config.shift_px, x[6]),
                        c_ref + c_cur + [dark_w])
        ch = blur(chd, config.chroma_sigma)
    else:
        chd = ch = None
    strata = _noise_strata(rg, cg, comparable, config)
    units = (stratified_unit(st, strata, comparable, config.scale_percentile, config.structure_floor),
             np.float32(1.0) if ch is None else
             stratified_unit(ch, strata, comparable, config.scale_percentile, config.chroma_floor))
    st_u = st / units[0]
    if ch is not None and clipped_one.any():
        # Clipping erases the texture of the image it clips: there only the colour is compared
        # (on the clipped pixels themselves: zeroed over the correlation window, the structure
        # cue lost too much elsewhere; README.md here).
        st_u = np.where(clipped_one, np.float32(0.0), st_u)
    evidence = st_u if ch is None else st_u + ch / units[1]
    if ch is not None and config.fine_chroma_weight > 0:
        # Changes 5-12 px across (blisters, small stains) are diluted by the chroma smoothing: the
        # same evidence with a finer smoothing, in its own (noisier) unit, discounted.
        ch_f = blur(chd, config.fine_chroma_sigma)
        unit_f = stratified_unit(ch_f, strata, comparable, config.scale_percentile, config.chroma_floor)
        evidence = np.maximum(evidence, np.float32(config.fine_chroma_weight) * (st_u + ch_f / unit_f))
    pt = pair_threshold(evidence, comparable, config.false_alarm_rate, config.evidence_min, config.evidence_max,
                        config.evidence_many, config.share_few, config.share_many)
    t_pair, t_base = pt.tail, pt.threshold
    threshold = np.float32(t_base)
    if ch is not None:
        ch_u = ch / units[1]
        # One cue alone is also what a new light does to relief (the grain's shading moves the
        # structure cue) and to gloss (a highlight's tint): a cue without the other needs more.
        threshold = np.where(np.minimum(st_u, ch_u) < config.lone_other, np.float32(t_base * config.lone_factor),
                             threshold)
        # A weak change of pigment and surface moves both: less suffices where it is compact.
        threshold = np.where(_agreeing_compact(st_u, ch_u, evidence, comparable, t_base * config.agree_factor, config),
                             np.float32(t_base * config.agree_factor), threshold)
    prob = 1.0 / (1.0 + np.exp(-config.slope * (evidence / threshold - 1.0)))
    prob = np.where(comparable, prob, 0.0).astype(np.float32)
    binary = prob >= 0.5
    if config.open_px:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * config.open_px + 1, 2 * config.open_px + 1))
        binary = cv2.morphologyEx(binary.astype(np.uint8), cv2.MORPH_OPEN, k) > 0
    if binary.any():
        fst = in_strips(lambda a, b: ln_difference(a, b, config.fine_ln_sigma, config.ln_floor, config.fine_sigma,
                                                   config.shift_px), [rg, cg])
        fch = None if chd is None else blur(chd, config.fine_sigma / 2)
        funits = (_percentile_unit(fst, comparable, config.scale_percentile, config.structure_floor),
                  1.0 if fch is None else _percentile_unit(fch, comparable, config.scale_percentile, config.chroma_floor))
        binary = _refine_extent(_drop_small(binary, config.min_area_px * s * s), _evidence(fst, fch, funits),
                                comparable, config.fine_evidence)
    binary = _drop_small(binary, config.min_area_px * s * s)
    if config.ring_px:
        binary = ring_test(binary, evidence, comparable, config.false_alarm_rate, max(t_pair, config.evidence_min), t_base,
                           config.ring_px)
    # What the noise model promised against what was flagged (an upper bound of the false alarms:
    # it includes the true changes); their ratio bounds the expected share of the flagged that is
    # noise (the false discovery rate) where the tail holds.
    flagged = float(binary[comparable].mean())
    noise = {"false_alarm_rate": config.false_alarm_rate, "evidence_threshold": t_base,
             "evidence_tail": pt.tail, "evidence_cap": pt.cap, "changed_share": pt.share,
             "evidence_median": pt.median, "evidence_bulk": pt.bulk,
             "flagged_fraction": flagged, "strata": strata.n,
             "null_rate_at_threshold": pt.null_rate,
             "false_discovery_bound": min(1.0, pt.null_rate / flagged) if flagged else None}
    mm2 = _mm2_per_px(depth_m, K, (h_full, w_full), binary.shape)
    regions = extract_regions(binary, prob, s, H, mm2, reg.confidence)
    full = (w_full, h_full)
    up = (lambda x, interp: x if s == 1.0 else cv2.resize(x, full, interpolation=interp))
    prob_full = up(prob, cv2.INTER_LINEAR)
    changed_full = up(binary.astype(np.uint8), cv2.INTER_NEAREST) > 0
    comparable_full = up(comparable.astype(np.uint8), cv2.INTER_NEAREST) > 0
    if s == 1.0:
        ref_aligned = al.ref_in_cur
    else:
        ref_aligned = cv2.warpPerspective(ref, H, full, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return ChangeResult(prob_full, changed_full, comparable_full, ref_aligned, regions, H, al.per_plane,
                        time.perf_counter() - t0,
                        {"align_seconds": t_align, "work_scale": s,
                         "cue_units": tuple(float(np.median(sample(np.broadcast_to(u, cg.shape)))) for u in units),
                         "noise": noise, "dense_warp_fraction": al.dense_fraction}, reg)
