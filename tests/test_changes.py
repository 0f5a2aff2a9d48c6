"""Change detector (estimation/changes/): oracles on synthetic images, known/new, real FGCD."""
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from acr.estimation.changes import ChangeConfig, ChangeRegion, classify_regions, detect_changes
from acr.estimation.errors import InputError

W, H = 480, 360
# The former fixed base threshold (3 units, no share cap, no ring test): the cue tests below were
# set at it, and their noiseless scenes' own tails lie far below any floor.
AT_3 = dict(false_alarm_rate=0.01, evidence_min=3.0, evidence_max=6.0, evidence_many=6.0, ring_px=0)
# A known change: a 24 x 30 px patch of different pigment and texture at (300, 120).
PATCH = (300, 120, 24, 30)


def _texture(seed: int, shape=(H, W)) -> np.ndarray:
    """Mural-like colour texture: smooth colour fields times fine grain (BGR float 0..1)."""
    rng = np.random.default_rng(seed)
    fields = cv2.resize(rng.uniform(0.25, 0.85, (6, 8, 3)).astype(np.float32), shape[::-1],
                        interpolation=cv2.INTER_CUBIC)
    grain = cv2.GaussianBlur(rng.standard_normal(shape).astype(np.float32), (0, 0), 1.2)
    grain = grain / grain.std()
    return np.clip(fields * (1 + 0.18 * grain[..., None]), 0.02, 1.0)


def _shade(albedo: np.ndarray, gain: float, tilt: float, tint=(1.0, 1.0, 1.0), bias: float = 0.0) -> np.ndarray:
    """Illumination: gain, a linear shading ramp across the image, a light colour, an ambient bias."""
    ramp = np.linspace(1 - tilt, 1 + tilt, albedo.shape[1], dtype=np.float32)[None, :, None]
    img = albedo * gain * ramp * np.asarray(tint, np.float32)[None, None, :] + bias
    return np.clip(img * 255 + np.random.default_rng(7).normal(0, 1.0, img.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def albedo():
    return _texture(1)


def _changed(albedo):
    a = albedo.copy()
    x, y, w, h = PATCH
    a[y:y + h, x:x + w] = _texture(2, (h, w)) * np.array([0.3, 0.5, 0.9], np.float32)   # a reddish stain
    return a


H_SHIFT = np.array([[1.0, 0.002, 1.5], [-0.001, 1.0, -1.0], [0, 0, 1.0]])   # x_cur ~ H x_ref


def _warp(img):
    return cv2.warpPerspective(img, H_SHIFT, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def test_pasted_change_under_new_light_is_found_with_its_area(albedo):
    ref = _shade(albedo, 0.8, 0.0)
    cur = _warp(_shade(_changed(albedo), 0.55, 0.35, tint=(0.9, 1.0, 1.1), bias=0.02))
    res = detect_changes(ref, cur, H_cur_ref=H_SHIFT)
    assert len(res.regions) == 1, [r.to_json() for r in res.regions]
    r = res.regions[0]
    x, y, w, h = PATCH
    cx, cy = H_SHIFT[:2] @ np.array([x + (w - 1) / 2, y + (h - 1) / 2, 1.0])
    assert np.hypot(r.centroid_cur_px[0] - cx, r.centroid_cur_px[1] - cy) < 2.0
    assert r.area_px == pytest.approx(w * h, rel=0.3)
    truth = np.zeros((H, W), np.uint8)
    truth[y:y + h, x:x + w] = 1
    truth = _warp(truth) > 0
    tp = (res.changed & truth).sum()
    assert 2 * tp / (res.changed.sum() + truth.sum()) > 0.8
    assert res.changed.shape == (H, W) and res.probability.dtype == np.float32


def test_sift_fallback_finds_the_same_change(albedo):
    ref = _shade(albedo, 0.8, 0.0)
    cur = _warp(_shade(_changed(albedo), 0.6, 0.3))
    res = detect_changes(ref, cur)
    assert np.abs(res.H_cur_ref - H_SHIFT).max() < 0.05
    assert len(res.regions) == 1 and res.regions[0].area_px == pytest.approx(PATCH[2] * PATCH[3], rel=0.35)


def test_pure_illumination_change_gives_no_region(albedo):
    ref = _shade(albedo, 0.8, 0.0)
    cur = _warp(_shade(albedo, 0.45, 0.4, tint=(1.1, 1.0, 0.85), bias=0.03))
    res = detect_changes(ref, cur, H_cur_ref=H_SHIFT)
    assert res.regions == [] and not res.changed.any()


@pytest.mark.parametrize("factor, soft_px", [(0.5, 0.0), (0.35, 2.0)])
def test_cast_shadow_is_not_a_change(albedo, factor, soft_px):
    """A cast shadow scales all channels alike: neither its inside nor its edge is a change."""
    yy, xx = np.mgrid[0:H, 0:W]
    shadow = ((xx - 60) ** 2 / 90.0 ** 2 + (yy - 220) ** 2 / 70.0 ** 2 < 1).astype(np.float32)
    if soft_px:
        shadow = cv2.GaussianBlur(shadow, (0, 0), soft_px)
    lit = _shade(albedo, 0.9, 0.1).astype(np.float32)
    cur = _warp(np.clip(lit * (1 - (1 - factor) * shadow[..., None]), 0, 255).astype(np.uint8))
    res = detect_changes(_shade(albedo, 0.8, 0.0), cur, H_cur_ref=H_SHIFT)
    assert res.regions == [] and not res.changed.any()


def test_area_in_mm2_from_depth(albedo):
    ref = _shade(albedo, 0.8, 0.0)
    cur = _warp(_shade(_changed(albedo), 0.6, 0.2))
    f = 600.0
    K = np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]])
    res = detect_changes(ref, cur, H_cur_ref=H_SHIFT, depth_m=3.0, K=K)
    r = res.regions[0]
    assert r.area_mm2 == pytest.approx(r.area_px * (3000.0 / f) ** 2, rel=1e-6)   # 5 mm per px


def test_bad_inputs_are_one_line_input_errors(albedo):
    ref = _shade(albedo, 0.8, 0.0)
    with pytest.raises(InputError, match="current image must be"):
        detect_changes(ref, ref.astype(np.float32))
    with pytest.raises(InputError, match="too small"):
        detect_changes(ref, ref[:10, :10])
    with pytest.raises(InputError, match="invertible"):
        detect_changes(ref, ref, H_cur_ref=np.zeros((3, 3)))


def _region(poly, rid=1):
    p = np.asarray(poly, np.float64)
    return ChangeRegion(rid, p, p, 100.0, None, tuple(p.mean(axis=0)), 0.9)


def test_known_and_new_across_inspections():
    last_month = [_region([[10, 10], [30, 10], [30, 30], [10, 30]]), _region([[200, 50], [204, 50], [204, 54]], 2)]
    now = [_region([[12, 11], [31, 11], [31, 29], [12, 29]]),          # the same stain, re-outlined
           _region([[100, 100], [120, 100], [120, 120]], 2),           # somewhere else: new
           _region([[206, 52], [210, 52], [210, 56]], 3)]              # 2 px off a tiny old one
    out = classify_regions(now, last_month)
    assert [r.status for r in out] == ["known", "new", "known"]
    assert [r.status for r in classify_regions(now, [])] == ["new"] * 3


FGCD = Path(os.environ.get("ACR_FGCD_DIR", Path(__file__).resolve().parents[1] / "../shared/data/fgcd-dev"))


@pytest.mark.skipif(not (FGCD / "Db-3" / "GT.png").is_file(), reason=f"FGCD data absent ({FGCD})")
def test_real_fgcd_group_beats_the_oracle_threshold_difference():
    """Db-3 (validation half), environment light vs a side light: F1 above the plain difference
    with its best threshold for this very pair (oracle), both inside mask.png."""
    g = FGCD / "Db-3"
    ref, cur = cv2.imread(str(g / "1-1.png")), cv2.imread(str(g / "2-4.png"))
    gt = cv2.imread(str(g / "GT.png"), 0) > 127
    mask = cv2.imread(str(g / "mask.png"), 0) > 127
    H_ = __import__("acr.estimation.changes", fromlist=["x"]).register_homography(
        cv2.imread(str(g / "1-1.png")), cv2.imread(str(g / "2-1.png")))
    res = detect_changes(ref, cur, H_cur_ref=H_)
    tp = (res.changed & gt & mask).sum()
    f1 = 2 * tp / ((res.changed & mask).sum() + (gt & mask).sum())
    diff = np.abs(res.ref_aligned.astype(np.float32).mean(2) - cur.astype(np.float32).mean(2))[mask]
    g_ = gt[mask]
    o = np.argsort(-diff)
    tpc = np.cumsum(g_[o])
    base = np.max(2 * tpc / (np.arange(1, len(o) + 1) + g_.sum()))
    assert f1 > base, (f1, base)


def test_cues_in_parallel_strips_equal_the_whole_image():
    """The strips' halo covers every filter's reach: the same numbers as one pass."""
    from acr.estimation.changes.cues import in_strips, ln_difference, structure_dissimilarity
    rng = np.random.default_rng(3)
    a = cv2.GaussianBlur(rng.uniform(0, 255, (600, 300)).astype(np.float32), (0, 0), 1.5)
    b = (a * 0.7 + rng.normal(0, 3, a.shape)).astype(np.float32)
    b[300:310, 100:120] += 40                       # a change across the cut between the strips
    for fn in (lambda x, y: structure_dissimilarity(x, y, 3.0, 6.0, 4.0, 1),
               lambda x, y: ln_difference(x, y, 1.0, 4.0, 1.0, 1)):
        assert np.abs(in_strips(fn, [a, b]) - fn(a, b)).max() < 1e-5
    st = structure_dissimilarity(a, b, 3.0, 6.0, 4.0, 1)
    short = in_strips(lambda x, y: structure_dissimilarity(x, y, 3.0, 6.0, 4.0, 1), [a, b], halo=4)
    assert np.abs(short - st).max() > 1e-2          # a halo short of the filters' reach shows


def test_shift_views_move_the_image_with_edge_replication():
    from acr.estimation.changes.cues import shifted
    x = np.arange(20, dtype=np.float32).reshape(4, 5)
    views = list(shifted(x, 1))
    assert len(views) == 9
    right_down = views[8]                           # (dx, dy) = (1, 1): view[y, x] = x[y - 1, x - 1]
    assert right_down[2, 3] == x[1, 2] and right_down[0, 0] == x[0, 0]
    assert np.array_equal(views[4], x)


def _highlight(img: np.ndarray, centre, sigma: float, peak: float) -> np.ndarray:
    """A specular lobe: the illuminant's colour (white) added, brightest at ``centre``."""
    yy, xx = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    lobe = peak * np.exp(-((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2) / (2 * sigma ** 2))
    return np.clip(img.astype(np.float32) + lobe[..., None], 0, 255).astype(np.uint8)


def _saturated_albedo():
    """Saturated pigments (red, green, blue fields): a white highlight moves their chromaticity most."""
    a = _texture(4)
    return a * np.array([0.25, 0.35, 1.0], np.float32)


@pytest.mark.parametrize("in_ref", [True, False])
def test_specular_highlight_is_not_a_change(in_ref):
    """A highlight lobe (white added, 120 levels at its peak, sigma 25 px) in either image."""
    alb = _saturated_albedo()
    ref, cur = _shade(alb, 0.8, 0.0), _shade(alb, 0.7, 0.2)
    if in_ref:
        ref = _highlight(ref, (200, 170), 25.0, 120.0)
    else:
        cur = _highlight(cur, (200, 170), 25.0, 120.0)
    res = detect_changes(ref, _warp(cur), H_cur_ref=H_SHIFT)
    assert res.regions == [] and not res.changed.any()
    # Without the local balance (and the ring test, which drops a blob in a noisy halo) the
    # highlight is a change.
    plain = detect_changes(ref, _warp(cur), H_cur_ref=H_SHIFT, config=ChangeConfig(chroma_balance_px=0, ring_px=0))
    assert plain.changed.any()


@pytest.mark.parametrize("materials", [0, 24])
def test_stain_on_a_highlight_is_still_found(materials):
    """A brown stain of the twin's size (16 x 14 px) on the flank of the reference's highlight lobe
    (45 px from its peak, 24 levels of white added there): the local balance follows the lobe,
    not the stain. (At the lobe's peak such a stain is lost: README.md here.) With the materials
    (an option, ``chroma_materials``) the lobe over this smooth gradient of colour costs one extra
    region of ~43 px beside the stain and a wider outline (README.md here: a known cost)."""
    alb = _saturated_albedo()
    x, y, w, h = 437, 93, 16, 14
    changed = alb.copy()
    changed[y:y + h, x:x + w] = alb[y:y + h, x:x + w] * 0.35 + np.array([0.10, 0.16, 0.24], np.float32) * 0.65
    ref = _highlight(_shade(alb, 0.8, 0.0), (400, 100), 25.0, 120.0)
    res = detect_changes(ref, _warp(_shade(changed, 0.7, 0.2)), H_cur_ref=H_SHIFT,
                         config=ChangeConfig(**AT_3, chroma_materials=materials))
    cx, cy = H_SHIFT[:2] @ np.array([x + w / 2, y + h / 2, 1.0])
    on = [r for r in res.regions if abs(r.centroid_cur_px[0] - cx) < w / 2 and abs(r.centroid_cur_px[1] - cy) < h / 2]
    assert len(on) == 1, [r.to_json() for r in res.regions]
    assert on[0].area_px == pytest.approx(w * h, rel=0.35 if materials == 0 else 0.6)
    others = sum(r.area_px for r in res.regions if r is not on[0])
    assert others == 0 if materials == 0 else others < 60


def test_dark_coloured_shadow_core_is_discounted():
    """Saturated pigment in a cast shadow (half the light, b + g + r ~ 70-100, sensor noise 3
    levels): the chromaticity of its weak channels is noise. The dark weight falling faster than
    linearly (chroma_dark_power 1.5) keeps the false alarms to a few pixels of noise."""
    alb = _saturated_albedo()
    yy, xx = np.mgrid[0:H, 0:W]
    shadow = ((np.abs(xx - 150) < 80) & (np.abs(yy - 180) < 120)).astype(np.float32)
    lit = _shade(alb, 0.9, 0.1).astype(np.float32)
    rng = np.random.default_rng(11)
    cur = lit * (1 - 0.5 * shadow[..., None]) + rng.normal(0, 3.0, lit.shape) * shadow[..., None]
    cur = _warp(np.clip(cur, 0, 255).astype(np.uint8))
    ref = _shade(alb, 0.8, 0.0)
    res = detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(**AT_3))
    linear = detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(**AT_3, chroma_dark_power=1.0))
    assert res.changed.mean() < 0.001
    assert res.changed.sum() * 3 < linear.changed.sum()


def _weak_change(albedo, w: int, h: int):
    """A faint change of texture (15 % grain) and colour (+-6 % red/blue) at (300, 120): each cue
    alone stays at about 1.3 units, below the threshold of 3."""
    a = albedo.copy()
    grain = cv2.GaussianBlur(np.random.default_rng(3).standard_normal((h, w)).astype(np.float32), (0, 0), 1.2)
    a[120:120 + h, 300:300 + w] *= (1 + 0.15 * grain / grain.std())[..., None] * np.array([0.94, 1.0, 1.06], np.float32)
    return _warp(_shade(a, 0.55, 0.35, tint=(0.9, 1.0, 1.1), bias=0.02))


def test_weak_compact_change_both_cues_see_is_found(albedo):
    ref = _shade(albedo, 0.8, 0.0)
    cur = _weak_change(albedo, 14, 12)
    res = detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(**AT_3))
    assert len(res.regions) == 1, [r.to_json() for r in res.regions]
    cx, cy = H_SHIFT[:2] @ np.array([300 + 6.5, 120 + 5.5, 1.0])
    dx, dy = res.regions[0].centroid_cur_px[0] - cx, res.regions[0].centroid_cur_px[1] - cy
    assert abs(dx) < 7 and abs(dy) < 6                       # inside the 14 x 12 px change
    assert not detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(**AT_3, agree_factor=1.0)).changed.any()


def test_weak_extended_difference_is_not_taken_for_a_compact_change(albedo):
    """The same faint difference over 40 x 34 px: its support is wider than agree_max_px."""
    ref, cur = _shade(albedo, 0.8, 0.0), _weak_change(albedo, 40, 34)
    assert not detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(**AT_3)).changed.any()
    assert detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(**AT_3, agree_max_px=1000)).changed.any()


def test_one_cue_alone_needs_more_evidence(albedo):
    """A 24 x 20 px change of grain only (25 %, no colour): the structure cue alone reaches about
    3.3 units, between the base threshold (3) and its ``lone_factor`` x (3.6), as relief shading
    does under a new light on the twin."""
    a = albedo.copy()
    grain = cv2.GaussianBlur(np.random.default_rng(3).standard_normal((20, 24)).astype(np.float32), (0, 0), 1.2)
    a[120:140, 300:324] *= (1 + 0.25 * grain / grain.std())[..., None]
    ref, cur = _shade(albedo, 0.8, 0.0), _warp(_shade(a, 0.55, 0.35, tint=(0.9, 1.0, 1.1), bias=0.02))
    assert not detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(**AT_3)).changed.any()
    assert detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(**AT_3, lone_factor=1.0)).changed.any()


def _bright_albedo(seed: int = 5) -> np.ndarray:
    """Pale plaster-like texture (grey, fine grain): a strong light clips part of it."""
    rng = np.random.default_rng(seed)
    grain = cv2.GaussianBlur(rng.standard_normal((H, W)).astype(np.float32), (0, 0), 1.2)
    base = 0.8 + 0.12 * grain / grain.std()
    return np.clip(np.repeat(base[..., None], 3, axis=2), 0.02, 1.0)


def test_change_to_a_clipped_white_is_found(albedo):
    """A 30 x 26 px patch turned white and clipped in the current image (FGCD Db-2's white
    powder): with ``compare_clipped`` a pixel clipped in one image only is compared; with it off
    (the default) it is not."""
    ref = _shade(albedo, 0.8, 0.0)
    a = albedo.copy()
    a[120:146, 300:330] = 1.6                                # white, clipped at 255 by _shade
    cur = _warp(_shade(a, 0.8, 0.1))
    truth = _warp(np.pad(np.ones((26, 30), np.uint8), ((120, H - 146), (300, W - 330)))) > 0
    res = detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(compare_clipped=True))
    tp = (res.changed & truth).sum()
    assert 2 * tp / (res.changed.sum() + truth.sum()) > 0.6
    off = detect_changes(ref, cur, H_cur_ref=H_SHIFT)
    assert (off.changed & truth).sum() < 0.1 * truth.sum()


def test_texture_a_strong_light_clips_is_not_a_change():
    """A light 2.6 times stronger on a band clips the pale texture there (the twin's lit facets):
    its texture is gone from the current image, its colour is not; compared with
    ``compare_clipped``, no change (the structure cue is zeroed where one image clips)."""
    alb = _bright_albedo()
    ref = _shade(alb, 0.85, 0.0)
    ramp = 1 / (1 + np.exp(-(np.arange(W) - 0.93 * W) / 4.0))       # a lit facet's soft edge
    gain = (0.95 + 1.55 * ramp).astype(np.float32)[None, :, None]
    cur = _warp(_shade(alb * gain, 0.85, 0.0))
    assert ((cur.max(axis=2) >= 250).mean()) > 0.04
    assert not detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(compare_clipped=True)).changed.any()


def test_tail_threshold_extrapolates_the_null_from_its_bulk():
    """Exponential null evidence plus 1 % changed pixels far out: the threshold for a stated rate
    is the null's own quantile (within 10 %), not pulled by the changes."""
    from acr.estimation.changes.noise import tail_threshold
    rng = np.random.default_rng(0)
    e = rng.exponential(0.5, (400, 500)).astype(np.float32)
    e[:4] = 20.0
    t, median, bulk = tail_threshold(e, np.ones(e.shape, bool), 0.001)
    assert t == pytest.approx(0.5 * np.log(1 / 0.001), rel=0.1)


def _null_with_changes(share: float, seed: int = 0) -> np.ndarray:
    """Exponential null evidence (scale 0.5) over 400 x 500 px with ``share`` of it changed (8)."""
    e = np.random.default_rng(seed).exponential(0.5, (400, 500)).astype(np.float32)
    n = int(round(share * e.size))
    e.reshape(-1)[np.random.default_rng(seed + 1).choice(e.size, n, replace=False)] = 8.0
    return e


def test_pair_threshold_follows_the_changed_share():
    """The same null, a few changed pixels (0.01 %) or many (3 %): the share is estimated, the few
    keep the far tail's threshold (rate 3e-5), the many get the share's cap; with one cap for all
    shares (the mechanism off) both would be the tail."""
    from acr.estimation.changes.noise import pair_threshold
    args = dict(rate=3e-5, floor=1.5, cap_few=10.0, cap_many=3.0, share_few=3e-4, share_many=1e-3)
    ones = np.ones((400, 500), bool)
    few = pair_threshold(_null_with_changes(1e-4), ones, **args)
    many = pair_threshold(_null_with_changes(0.03), ones, **args)
    assert few.share < 3e-4 and many.share == pytest.approx(0.03, rel=0.15)
    assert few.threshold == pytest.approx(0.5 * np.log(1 / 3e-5), rel=0.1) and few.cap == 10.0
    assert many.threshold == 3.0 < few.threshold
    assert few.null_rate == pytest.approx(3e-5, rel=1e-6) and many.null_rate > 10 * 3e-5
    off = pair_threshold(_null_with_changes(0.03), ones, **{**args, "cap_many": 10.0})
    assert off.threshold > 4.5


def test_detector_threshold_moves_with_how_much_changed(albedo):
    """One small change of hue against 88 of them on the same pair (sensor noise 3 levels): the
    many (5 % of the pair) inflate the bulk the null tail is fitted on; the estimated share caps
    the threshold at ``evidence_many`` below that tail, and more of them are found than with the
    cap off (``evidence_many`` = ``evidence_max``). The one change keeps its tail's threshold."""
    ref = _shade(albedo, 0.8, 0.0)
    cur = np.clip(_shade(albedo, 0.8, 0.0) + np.random.default_rng(2).normal(0, 3.0, ref.shape), 0, 255)
    def stained(spots):
        img = cur.astype(np.float32)
        for x, y in spots:
            img[y:y + 10, x:x + 10] *= np.array([0.9, 1.0, 1.1], np.float32)
        return _warp(np.clip(img, 0, 255).astype(np.uint8))
    many = [(x, y) for x in range(30, 440, 40) for y in range(30, 330, 40)]
    one = detect_changes(ref, stained([(300, 200)]), H_cur_ref=H_SHIFT)
    res = detect_changes(ref, stained(many), H_cur_ref=H_SHIFT)
    off = detect_changes(ref, stained(many), H_cur_ref=H_SHIFT, config=ChangeConfig(evidence_many=10.0))
    n1, nm, no = (r.diagnostics["noise"] for r in (one, res, off))
    assert nm["changed_share"] > 0.03 > 1e-3 > n1["changed_share"]
    assert nm["evidence_threshold"] == ChangeConfig().evidence_many < nm["evidence_tail"] == no["evidence_threshold"]
    assert n1["evidence_threshold"] == n1["evidence_tail"] and len(one.regions) == 1
    assert len(res.regions) >= 0.7 * len(many) and len(off.regions) < 0.6 * len(many)


def test_ring_test_drops_a_blob_in_a_noisy_halo():
    """Two blobs of the same peak (6 units, base threshold 4): one in clean surroundings, one inside
    a patch whose null tail is 3x heavier (the light moved there). Only the clean one stays."""
    from acr.estimation.changes.noise import ring_test, tail_threshold
    rng = np.random.default_rng(3)
    e = rng.exponential(0.5, (300, 400)).astype(np.float32)
    e[20:140, 220:380] *= 3.0
    binary = np.zeros(e.shape, bool)
    for y, x in ((200, 100), (80, 300)):
        e[y:y + 8, x:x + 8] = 6.0
        binary[y:y + 8, x:x + 8] = True
    ones = np.ones(e.shape, bool)
    t_pair = tail_threshold(e, ones, 3e-5)[0]
    kept = ring_test(binary, e, ones, 3e-5, t_pair, 4.0, 32)
    assert kept[200:208, 100:108].all() and not kept[80:88, 300:308].any()


def test_threshold_follows_the_pairs_noise(albedo):
    """The same pair with 4x the sensor noise: a higher threshold from its noise, and the weak
    change is still not flagged where the noise would make false alarms of it."""
    ref = _shade(albedo, 0.8, 0.0)
    cur = _warp(_shade(albedo, 0.6, 0.2))
    noisy = np.clip(cur + np.random.default_rng(2).normal(0, 6.0, cur.shape), 0, 255).astype(np.uint8)
    cfg = ChangeConfig(evidence_min=0.5)
    quiet = detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=cfg).diagnostics["noise"]
    loud = detect_changes(ref, noisy, H_cur_ref=H_SHIFT, config=cfg).diagnostics["noise"]
    assert loud["evidence_threshold"] > 1.2 * quiet["evidence_threshold"]
    assert loud["flagged_fraction"] <= cfg.false_alarm_rate and quiet["flagged_fraction"] <= cfg.false_alarm_rate


def test_noise_strata_give_each_stratum_its_own_unit():
    """Cue noise 3x larger on the dark half: with brightness strata each half gets its own unit
    (ratio ~3), with one stratum both share the pair's."""
    from acr.estimation.changes.noise import make_strata, stratified_unit
    rng = np.random.default_rng(1)
    bright = np.repeat(np.linspace(10, 200, 400, dtype=np.float32)[None, :], 300, axis=0)
    cue = np.abs(rng.normal(0, 1, bright.shape)).astype(np.float32) * np.where(bright < 105, 3.0, 1.0)
    usable = np.ones(cue.shape, bool)
    split = stratified_unit(cue, make_strata(bright, bright, usable, 2, 1), usable, 90.0, 1e-3)
    assert split[0, 0] / split[0, -1] == pytest.approx(3.0, rel=0.1)
    one = stratified_unit(cue, make_strata(bright, bright, usable, 1, 1), usable, 90.0, 1e-3)
    assert np.ndim(one) == 0 and split[0, -1] < one < split[0, 0]


def test_small_stain_is_found_at_the_fine_chroma_scale(albedo):
    """A 5 x 5 px change of hue (a blister's size, blue up and red down by 15 %) under a new
    light: the chroma cue smoothed at ``chroma_sigma`` dilutes it below the threshold; the finer
    scale finds it."""
    a = albedo.copy()
    a[150:155, 200:205] *= np.array([1.15, 1.0, 0.85], np.float32)
    ref, cur = _shade(albedo, 0.8, 0.0), _warp(_shade(a, 0.6, 0.2))
    res = detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(**AT_3))
    assert len(res.regions) == 1
    cx, cy = H_SHIFT[:2] @ np.array([202.0, 152.0, 1.0])
    assert np.hypot(res.regions[0].centroid_cur_px[0] - cx, res.regions[0].centroid_cur_px[1] - cy) < 3
    assert not detect_changes(ref, cur, H_cur_ref=H_SHIFT, config=ChangeConfig(**AT_3, fine_chroma_weight=0.0)).changed.any()
