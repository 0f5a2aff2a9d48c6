"""SIFT / RootSIFT features at a reduced working resolution, and exact descriptor matching.

Every coordinate returned is in full-resolution pixels of the image handed in (CONTRIBUTING:
"full-resolution pixel coordinates in every output"), whatever working resolution SIFT ran at.
``Features.points`` are the undistorted keypoints (pinhole pixels of the same K); geometry
(homographies, poses) uses those.

Matching is exact brute force (docs/METHOD.md: FLANN changes results between runs). The unguided
matcher computes the whole distance matrix block by block with one BLAS product per block, so a
single pass yields both the two nearest neighbours of every A descriptor (ratio test) and the
nearest neighbour of every B descriptor (mutual check).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from .camera_model import Intrinsics
from .errors import InputError, numerical_errors, TooFewFeaturesError
from .settings import NORMALISATIONS
from .types import Features, Matches

log = logging.getLogger(__name__)

# Iterative undistortion: OpenCV's default is a fixed 5 iterations, which leaves tenths of a
# pixel at the corners of a wide lens; iterate to 1e-6 px or 50 rounds (measured: converges in < 20).
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-6)
# Photometric normalisation before SIFT (FeatureConfig.normalise: NORMALISATIONS). CLAHE: OpenCV's
# usual clip 2.0 on an 8x8 tile grid. "local": (I - mean) / (std + LOCAL_NORM_FLOOR) in a Gaussian window
# of LOCAL_NORM_SIGMA_PX working pixels, mapped to 128 +- LOCAL_NORM_GAIN grey levels.
CLAHE_CLIP = 2.0
CLAHE_TILES = 8
LOCAL_NORM_SIGMA_PX = 8.0
LOCAL_NORM_FLOOR = 4.0
LOCAL_NORM_GAIN = 40.0
# Lowe's values (3 layers per octave, sigma 1.6), OpenCV's defaults.
SIFT_OCTAVE_LAYERS = 3
SIFT_SIGMA = 1.6
# Rows of A matched per BLAS block: 512 x 12k float32 distances = 25 MB; smaller blocks keep the
# four passes after the product closer to cache (1920 px, 7.5k x 7.6k: 2048 rows 0.131 s, 512 0.096 s).
MATCH_BLOCK_ROWS = 512
# Descriptors count as unit-norm (RootSIFT) when | |d|^2 - 1 | is below this.
UNIT_NORM_TOL = 1e-4
# Guided matching: the ratio test's rival is sought in a disc this many times the search radius.
GUIDED_RATIO_RADIUS_FACTOR = 3.0
# RootSIFT: epsilon of the L1 normalisation (Arandjelovic & Zisserman 2012 use L1 then sqrt).
ROOTSIFT_EPS = 1e-7
# Feature supply (FeatureConfig.supply_per_cell): SIFT's contrast threshold is absolute, so a dim,
# flat or low-texture image keeps few keypoints. The working image is cut into cells of about
# SUPPLY_CELL_PX working pixels; when the whole image holds fewer than SUPPLY_TRIGGER_FRACTION x
# cells x supply_per_cell keypoints, the cells with fewer than supply_per_cell get a second SIFT
# pass at contrast_threshold x SUPPLY_CONTRAST_FACTOR, keeping their strongest new keypoints up to
# supply_per_cell. The pass runs on the bounding box of the starved cells, widened by
# SUPPLY_MARGIN_PX so that the pyramid sees their surroundings, masked to the cells. The trigger
# keeps textured images as they were: a detailed facade with sky or blank stone in 30 % of its
# cells (benchmarks/pose_speed.py's pair) would pay 85 % more SIFT time for keypoints it does not
# need. Measured at 1920 on the tune scenes' references and 3h / 9h light: the low-texture
# limestone_below 101-138 keypoints, every other scene 5409-12000 (the trigger: 1920).
SUPPLY_CELL_PX = 160
SUPPLY_CONTRAST_FACTOR = 0.25
SUPPLY_MARGIN_PX = 32
SUPPLY_TRIGGER_FRACTION = 0.5


@dataclass(frozen=True)
class FeatureConfig:
    """Parameters of ``extract_features``, taken as given: the bounds of the user-facing ones are
    the config schema's (daemon/config_schema.py [estimation.features]).

    ``working_max_side``: the image is downscaled (INTER_AREA) so max(w, h) <= this before SIFT;
    SIFT on a full 5760x3840 frame takes ~9 s on the rig's 2 cores, at 1920 about 1 s.
    ``max_features``: keep the strongest N (0 = unlimited). ``contrast_threshold``: OpenCV's
    contrastThreshold (default 0.04; 0.02 keeps weak texture of shaded facades).
    ``min_features``: fewer detections raise TooFewFeaturesError (8 = two homography samples).
    ``supply_per_cell``: keypoints wanted per cell of SUPPLY_CELL_PX working pixels; when the image
    holds less than half of that in all, the cells short of it get a second pass at a lower
    contrast threshold (SUPPLY_CONTRAST_FACTOR, SUPPLY_TRIGGER_FRACTION); 0 = off, the default:
    on a low-texture surface under a new light the added keypoints also led i2PE to wrong poses
    (benchmarks/pose_accuracy.py ``+supply``; the figures are in the commit that made it opt-in).
    ``normalise``: photometric normalisation of the working image before SIFT: "none", "clahe"
    (CLAHE_CLIP, CLAHE_TILES) or "local" (zero-mean, unit-deviation in a LOCAL_NORM_SIGMA_PX
    Gaussian window). Measured on FGCD light 1 vs 2..7 (benchmarks/features_bench.py --fgcd):
    both raise the correct matches by 30-50% on most lightings. In the pose pipeline
    (benchmarks/pose_accuracy.py, both views extracted with it) "local" with an 8 px window cut
    i2PE's FGCD failures from 6.7 % to 0, its median from 0.041 to 0.033 deg and the rendered
    translation-direction error from 2.2 to 0.8 deg (CLAHE: FGCD failures stayed 6.7 %; a 15 px
    window did worse than 8), but the twin under side light got worse (0.22 -> 0.27 deg, 25 %
    failures), tests/test_i2pe.py's lit pair 0.019 -> 0.054 deg, and the 5-point baseline gained
    more than i2PE on FGCD (0.17 -> 0.12 deg). So it stays off by default; i2PE re-runs SIFT
    with it when no model is found (PoseConfig.retry_normalise).
    """

    working_max_side: int = 1920
    max_features: int = 12000
    root_sift: bool = True
    contrast_threshold: float = 0.02
    edge_threshold: float = 10.0
    min_features: int = 8
    normalise: str = "none"
    supply_per_cell: int = 0


@dataclass(frozen=True)
class MatchConfig:
    """Lowe ratio test (on distances, d1 < ratio * d2) and the mutual nearest-neighbour check."""

    ratio: float = 0.8
    mutual: bool = True

    def __post_init__(self) -> None:
        # callers pass constants or the schema-checked guided_ratio (daemon/config_schema.py)
        assert 0.0 < self.ratio <= 1.0, f"matching: ratio {self.ratio} outside (0, 1]"


def to_grey_u8(image: np.ndarray) -> np.ndarray:
    """Grey uint8 view of a grey/BGR/BGRA uint8 or uint16 image (validated)."""
    if not isinstance(image, np.ndarray):
        raise InputError(f"image: expected a numpy array, got {type(image).__name__}")
    if image.dtype not in (np.uint8, np.uint16):
        raise InputError(f"image: dtype must be uint8 or uint16, got {image.dtype}")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] not in (3, 4) or image.ndim not in (2, 3):
        raise InputError(f"image: expected HxW or HxWx3/4, got shape {image.shape}")
    if image.shape[0] < 16 or image.shape[1] < 16:
        raise InputError(f"image: too small or empty ({image.shape[1]}x{image.shape[0]}), need >= 16x16")
    if image.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        image = cv2.cvtColor(np.ascontiguousarray(image), code)
    if image.dtype == np.uint16:
        # 10/12/14-bit sensors stored in uint16 rarely reach 65535: stretch by the image maximum
        # so SIFT's contrast threshold sees the same range as for 8-bit data.
        top = float(image.max())
        image = np.zeros(image.shape, np.uint8) if top == 0 else \
            cv2.convertScaleAbs(image, alpha=255.0 / top)
    return np.ascontiguousarray(image)


def normalise_image(grey: np.ndarray, mode: str) -> np.ndarray:
    """Photometric normalisation of a grey uint8 image (see FeatureConfig.normalise)."""
    if mode == "clahe":
        return cv2.createCLAHE(CLAHE_CLIP, (CLAHE_TILES, CLAHE_TILES)).apply(grey)
    if mode == "local":
        f = grey.astype(np.float32)
        mean = cv2.GaussianBlur(f, (0, 0), LOCAL_NORM_SIGMA_PX)
        sd = np.sqrt(cv2.GaussianBlur((f - mean) ** 2, (0, 0), LOCAL_NORM_SIGMA_PX))
        return np.clip(128.0 + LOCAL_NORM_GAIN * (f - mean) / (sd + LOCAL_NORM_FLOOR), 0, 255).astype(np.uint8)
    assert mode == "none", f"normalisation {mode!r} is not one of {NORMALISATIONS}"
    return grey


def working_scale(width: int, height: int, working_max_side: int) -> float:
    """Factor full -> working resolution (<= 1)."""
    return min(1.0, working_max_side / float(max(width, height)))


def work_to_full(xy_work: np.ndarray, scale: float) -> np.ndarray:
    """Pixel-centre convention (as Intrinsics.scaled): x_full = (x_work + 0.5) / s - 0.5."""
    return (np.asarray(xy_work, np.float64) + 0.5) / scale - 0.5


def undistort_pixels(xy: np.ndarray, intrinsics: Intrinsics | None) -> np.ndarray:
    """Distorted full-res pixels -> undistorted pinhole pixels of the same K."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if intrinsics is None or not intrinsics.has_distortion or xy.shape[0] == 0:
        return xy.copy()
    out = cv2.undistortImagePoints(xy.reshape(-1, 1, 2), intrinsics.K, intrinsics.dist,
                                   criteria=UNDISTORT_CRITERIA)
    return np.asarray(out, np.float64).reshape(-1, 2)


def root_sift(desc: np.ndarray) -> np.ndarray:
    """RootSIFT: L1-normalise then square root (Hellinger kernel); rows have unit L2 norm."""
    d = np.asarray(desc, np.float32)
    d = d / (np.abs(d).sum(axis=1, keepdims=True) + ROOTSIFT_EPS)
    return np.sqrt(d).astype(np.float32)


@numerical_errors("features")
def extract_features(image: np.ndarray, intrinsics: Intrinsics | None = None,
                     config: FeatureConfig = FeatureConfig(), mask: np.ndarray | None = None) -> Features:
    """SIFT (or RootSIFT) of a full-resolution image; coordinates reported at full resolution.

    ``mask``: optional (H, W) array at full resolution, nonzero where features may be detected.
    Raises InputError on a bad image/mask or a size mismatch with ``intrinsics`` and
    TooFewFeaturesError when fewer than ``config.min_features`` keypoints are found.
    """
    grey = to_grey_u8(image)
    h, w = grey.shape
    if intrinsics is not None and (intrinsics.width, intrinsics.height) != (w, h):
        raise InputError(f"image: size {w}x{h} does not match intrinsics {intrinsics.width}x{intrinsics.height}")
    s = working_scale(w, h, config.working_max_side)
    work = grey if s == 1.0 else cv2.resize(grey, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    work = normalise_image(work, config.normalise)
    work_mask = None
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape[:2] != (h, w) or mask.ndim != 2:
            raise InputError(f"mask: shape {mask.shape} does not match image {h}x{w}")
        work_mask = (mask != 0).astype(np.uint8) * 255
        if s != 1.0:
            work_mask = cv2.resize(work_mask, (work.shape[1], work.shape[0]), interpolation=cv2.INTER_NEAREST)
    # enable_precise_upscale: without it OpenCV's 2x upsampled first octave shifts keypoints by
    # -0.25 px (measured here: -0.250 px between full and half working resolution, 0.0002 with it).
    sift = cv2.SIFT_create(config.max_features, SIFT_OCTAVE_LAYERS, config.contrast_threshold,
                           config.edge_threshold, SIFT_SIGMA, enable_precise_upscale=True)
    kps, desc = sift.detectAndCompute(work, work_mask)
    kps = list(kps)
    desc = np.zeros((0, 128), np.float32) if desc is None else desc
    responses = np.array([k.response for k in kps], np.float32)
    n_found = len(kps)
    if config.max_features and len(kps) > config.max_features:
        # OpenCV keeps ties at the cut (and one keypoint per orientation): enforce the cap.
        keep = np.sort(np.argsort(-responses, kind="stable")[:config.max_features])
        kps = [kps[i] for i in keep]
        desc, responses = desc[keep], responses[keep]
    if config.supply_per_cell:
        extra, extra_desc = _supply(work, work_mask, kps, n_found, config)
        kps, desc = kps + extra, np.concatenate([desc, extra_desc]) if extra else desc
        responses = np.r_[responses, np.array([k.response for k in extra], np.float32)]
    n = len(kps)
    if n < config.min_features:
        raise TooFewFeaturesError(f"features: only {n} keypoints found (need {config.min_features}); "
                                  "image blank, out of focus or masked out?")
    xy_work = np.array([k.pt for k in kps], np.float64)
    keypoints = work_to_full(xy_work, s)
    desc = np.asarray(desc, np.float32)
    return Features(
        keypoints=keypoints,
        points=undistort_pixels(keypoints, intrinsics),
        descriptors=root_sift(desc) if config.root_sift else desc,
        sizes=(np.array([k.size for k in kps], np.float32) / np.float32(s)),
        angles=np.array([k.angle for k in kps], np.float32),
        responses=responses,
        image_width=w, image_height=h,
        descriptor="rootsift" if config.root_sift else "sift",
    )


def supply_cells(shape: tuple[int, int]) -> tuple[int, int]:
    """(rows, cols) of the supply grid of a working image of ``shape`` (h, w)."""
    return max(1, round(shape[0] / SUPPLY_CELL_PX)), max(1, round(shape[1] / SUPPLY_CELL_PX))


def _cell_of(xy: np.ndarray, shape: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
    """Flat cell index of working-pixel positions (N, 2)."""
    cy = np.clip((xy[:, 1] * grid[0] / shape[0]).astype(np.int64), 0, grid[0] - 1)
    cx = np.clip((xy[:, 0] * grid[1] / shape[1]).astype(np.int64), 0, grid[1] - 1)
    return cy * grid[1] + cx


def _supply(work: np.ndarray, work_mask: np.ndarray | None, kps: list, n_found: int, config: FeatureConfig):
    """Keypoints (working pixels) and descriptors added in the cells that have fewer than
    ``config.supply_per_cell`` (see SUPPLY_CELL_PX): a SIFT pass at the lower contrast threshold
    over the starved cells only, its strongest new keypoints per cell up to the shortfall, and
    no more than ``max_features`` in all. ``n_found``: what the first pass found before the cap
    (a small cap is not starvation)."""
    h, w = work.shape
    grid = supply_cells((h, w))
    room = config.max_features - len(kps) if config.max_features else np.iinfo(np.int64).max
    if n_found >= SUPPLY_TRIGGER_FRACTION * grid[0] * grid[1] * config.supply_per_cell or room <= 0:
        return [], np.zeros((0, 128), np.float32)
    xy = np.array([k.pt for k in kps], np.float64).reshape(-1, 2)
    counts = np.bincount(_cell_of(xy, (h, w), grid), minlength=grid[0] * grid[1])
    ys = np.round(np.arange(grid[0] + 1) * h / grid[0]).astype(int)
    xs = np.round(np.arange(grid[1] + 1) * w / grid[1]).astype(int)
    cell_mask = np.zeros((h, w), np.uint8)
    starved = np.flatnonzero(counts < config.supply_per_cell)
    for c in starved:
        r, q = divmod(int(c), grid[1])
        cell_mask[ys[r]:ys[r + 1], xs[q]:xs[q + 1]] = 255
    if work_mask is not None:
        cell_mask &= work_mask
    if not starved.size or not cell_mask.any():
        return [], np.zeros((0, 128), np.float32)
    rows, cols = np.flatnonzero(cell_mask.any(axis=1)), np.flatnonzero(cell_mask.any(axis=0))
    y0, y1 = max(0, rows[0] - SUPPLY_MARGIN_PX), min(h, rows[-1] + 1 + SUPPLY_MARGIN_PX)
    x0, x1 = max(0, cols[0] - SUPPLY_MARGIN_PX), min(w, cols[-1] + 1 + SUPPLY_MARGIN_PX)
    sift = cv2.SIFT_create(0, SIFT_OCTAVE_LAYERS, config.contrast_threshold * SUPPLY_CONTRAST_FACTOR,
                           config.edge_threshold, SIFT_SIGMA, enable_precise_upscale=True)
    new, desc = sift.detectAndCompute(np.ascontiguousarray(work[y0:y1, x0:x1]),
                                      np.ascontiguousarray(cell_mask[y0:y1, x0:x1]))
    if not new or desc is None:
        return [], np.zeros((0, 128), np.float32)
    pts = np.array([k.pt for k in new], np.float64) + (x0, y0)
    resp = np.array([k.response for k in new], np.float32)
    cell = _cell_of(pts, (h, w), grid)
    # The weaker pass re-finds the first pass's keypoints: only those below its threshold are new.
    fresh = resp * SIFT_OCTAVE_LAYERS < config.contrast_threshold
    order = np.lexsort((-resp, cell))
    order = order[fresh[order]]
    rank = np.arange(order.size) - np.searchsorted(cell[order], cell[order])
    keep = order[rank < (config.supply_per_cell - counts[cell[order]])]
    keep = keep[np.argsort(-resp[keep], kind="stable")[:room]]
    out = []
    for i in np.sort(keep):
        k = new[i]
        out.append(cv2.KeyPoint(float(pts[i, 0]), float(pts[i, 1]), k.size, k.angle, k.response, k.octave, k.class_id))
    return out, np.asarray(desc[np.sort(keep)], np.float32)


def _subset(n: int, subset: np.ndarray | None, name: str) -> np.ndarray:
    if subset is None:
        return np.arange(n, dtype=np.int64)
    idx = np.asarray(subset)
    if idx.dtype == bool:
        if idx.shape != (n,):
            raise InputError(f"matching: boolean {name} has shape {idx.shape}, features have {n}")
        return np.flatnonzero(idx).astype(np.int64)
    idx = idx.astype(np.int64).reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() >= n):
        raise InputError(f"matching: {name} indexes outside 0..{n - 1}")
    return idx


def _check_pair(fa: Features, fb: Features) -> None:
    if fa.descriptor != fb.descriptor:
        raise InputError(f"matching: descriptor kinds differ ({fa.descriptor} vs {fb.descriptor})")


@numerical_errors("matching")
def match_features(fa: Features, fb: Features, config: MatchConfig = MatchConfig(),
                   subset_a: np.ndarray | None = None, subset_b: np.ndarray | None = None) -> Matches:
    """Exact nearest-neighbour matching A -> B with ratio test and optional mutual check.

    ``subset_a``/``subset_b`` (index or boolean arrays) restrict the search; the returned
    ``idx_a``/``idx_b`` are global indices into ``fa``/``fb``; ``distance`` is the L2 distance.
    """
    _check_pair(fa, fb)
    ia = _subset(len(fa), subset_a, "subset_a")
    ib = _subset(len(fb), subset_b, "subset_b")
    if ia.size == 0 or ib.size == 0:
        return Matches.empty()
    A = np.ascontiguousarray(fa.descriptors[ia], np.float32)
    B = np.ascontiguousarray(fb.descriptors[ib], np.float32)
    nb = B.shape[0]
    b2 = np.einsum("ij,ij->i", B, B)
    a2 = np.einsum("ij,ij->i", A, A)
    best = np.empty(A.shape[0], np.int64)
    d1 = np.empty(A.shape[0], np.float32)
    d2 = np.full(A.shape[0], np.inf, np.float32)
    # Unit-norm descriptors (RootSIFT): d^2 = 2 - 2 a.b, so the extremes of the raw products
    # decide and the element-wise passes per block are skipped (~30% of the non-BLAS time).
    unit = bool(np.all(np.abs(a2 - 1.0) < UNIT_NORM_TOL) and np.all(np.abs(b2 - 1.0) < UNIT_NORM_TOL))

    def blocks(r_start: int, r_stop: int) -> np.ndarray:
        """Rows [r_start, r_stop) block by block; returns these rows' column minima."""
        col = np.full(nb, np.inf, np.float32)
        for r0 in range(r_start, r_stop, MATCH_BLOCK_ROWS):
            blk = A[r0:min(r0 + MATCH_BLOCK_ROWS, r_stop)]
            D = blk @ B.T
            sl = slice(r0, r0 + blk.shape[0])
            r = np.arange(blk.shape[0])
            if unit:                 # similarities: the largest is the nearest
                j = np.argmax(D, axis=1)
                best[sl] = j
                d1[sl] = -D[r, j]
                if config.mutual:
                    np.minimum(col, -D.max(axis=0), out=col)
                if nb > 1:
                    D[r, j] = -np.inf
                    d2[sl] = -D.max(axis=1)
                continue
            D *= -2.0                # squared distance = a2 + b2 - 2 a.b, built in place
            D += b2[None, :]
            D += a2[sl, None]
            j = np.argmin(D, axis=1)
            best[sl] = j
            d1[sl] = D[r, j]
            if config.mutual:
                # Column minima only (a column argmin on a row-major block costs 3x more): a
                # row's best is mutual when it equals its column's minimum (same float, same element).
                np.minimum(col, D.min(axis=0), out=col)
            if nb > 1:
                D[r, j] = np.inf
                d2[sl] = D.min(axis=1)
        return col

    col_best = blocks(0, A.shape[0])
    if unit:   # back from -a.b to squared distances, monotone: comparisons below unchanged
        d1, d2, col_best = (2.0 + 2.0 * v for v in (d1, d2, col_best))
    keep = d1 < (config.ratio ** 2) * d2 if nb > 1 else np.ones(A.shape[0], bool)
    if config.mutual:
        keep &= d1 <= col_best[best]
        # Exact ties in a column: keep only the first row, as a column argmin would.
        sel = np.flatnonzero(keep)
        _, first = np.unique(best[sel], return_index=True)
        keep = np.zeros_like(keep)
        keep[sel[first]] = True
    d1 = np.sqrt(np.maximum(d1, 0.0))
    sel = np.flatnonzero(keep)
    return Matches(ia[sel], ib[best[sel]], d1[sel].astype(np.float32))


# Descriptor pairs per chunk in guided matching: two gathered 16k x 128 float32 blocks stay in
# cache (one pass over all 620k pairs of a 20 px prior at 1920 px cost 0.65 s, by chunks 0.07 s).
PAIR_CHUNK = 16384


def _pair_distances(da: np.ndarray, db: np.ndarray, pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """L2 distances between descriptor rows da[pa] and db[pb], chunk by chunk (float32)."""
    out = np.empty(pa.size, np.float32)
    unit = bool(np.all(np.abs(np.einsum("ij,ij->i", da, da) - 1.0) < UNIT_NORM_TOL) and
                np.all(np.abs(np.einsum("ij,ij->i", db, db) - 1.0) < UNIT_NORM_TOL))
    for s in range(0, pa.size, PAIR_CHUNK):
        a, b = da[pa[s:s + PAIR_CHUNK]], db[pb[s:s + PAIR_CHUNK]]
        if unit:            # |a - b|^2 = 2 - 2 a.b for unit rows (RootSIFT)
            out[s:s + PAIR_CHUNK] = np.sqrt(np.maximum(2.0 - 2.0 * np.einsum("ij,ij->i", a, b), 0.0))
        else:
            d = a - b
            out[s:s + PAIR_CHUNK] = np.sqrt(np.einsum("ij,ij->i", d, d))
    return out


def _sort_by(key: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Order by (integer key, distance): one float64 argsort (a lexsort cost 3x more)."""
    if key.size == 0:
        return np.zeros(0, np.int64)
    span = float(dist.max()) + 1.0
    return np.argsort(key.astype(np.float64) * span + dist.astype(np.float64), kind="stable")


def _predict(predict_b: Callable[[np.ndarray], np.ndarray] | np.ndarray, pts: np.ndarray) -> np.ndarray:
    if callable(predict_b):
        out = np.asarray(predict_b(pts), np.float64)
    else:
        H = np.asarray(predict_b, np.float64)
        if H.shape != (3, 3) or not np.all(np.isfinite(H)):
            raise InputError(f"guided matching: predict_b must be a finite 3x3 homography or a function, got shape {H.shape}")
        q = pts @ H[:, :2].T + H[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            out = q[:, :2] / q[:, 2:3]
    if out.shape != pts.shape:
        raise InputError(f"guided matching: prediction has shape {out.shape}, expected {pts.shape}")
    return out


@numerical_errors("guided matching")
def match_features_guided(fa: Features, fb: Features, predict_b: Callable[[np.ndarray], np.ndarray] | np.ndarray,
                          radius_px: float, config: MatchConfig = MatchConfig(ratio=0.9),
                          subset_a: np.ndarray | None = None, subset_b: np.ndarray | None = None,
                          ratio_radius_px: float | None = None) -> Matches:
    """Matching restricted to B keypoints within ``radius_px`` of where A's keypoints are predicted.

    ``predict_b``: 3x3 homography on undistorted full-res pixels (``points``) a -> b, or a function
    (N,2) -> (N,2). The best candidate is taken within ``radius_px``; the ratio test compares it
    with the second best within ``ratio_radius_px`` (default GUIDED_RATIO_RADIUS_FACTOR x radius):
    with the ratio taken inside the small disc alone, lone candidates passed by default and on
    FGCD side-light pairs most guided matches were chance. A candidate with no rival in the wide
    disc passes. The mutual check keeps a pair only if A is also the best A predicted within
    ``radius_px`` of that B. Global indices returned.
    """
    _check_pair(fa, fb)
    if not radius_px > 0:
        raise InputError(f"guided matching: radius_px must be > 0, got {radius_px}")
    outer = GUIDED_RATIO_RADIUS_FACTOR * radius_px if ratio_radius_px is None else float(ratio_radius_px)
    if outer < radius_px:
        raise InputError(f"guided matching: ratio_radius_px {outer} must be >= radius_px {radius_px}")
    ia = _subset(len(fa), subset_a, "subset_a")
    ib = _subset(len(fb), subset_b, "subset_b")
    if ia.size == 0 or ib.size == 0:
        return Matches.empty()
    pred = _predict(predict_b, fa.points[ia])
    ok = np.all(np.isfinite(pred), axis=1)
    ia, pred = ia[ok], pred[ok]
    if ia.size == 0:
        return Matches.empty()
    from scipy.spatial import cKDTree     # here: SciPy's import is ~0.3 s of `acr estimate changes`

    pairs = cKDTree(pred).sparse_distance_matrix(cKDTree(fb.points[ib]), outer, output_type="ndarray")
    if pairs.size == 0:
        return Matches.empty()
    pa = ia[pairs["i"].astype(np.int64)]
    pb = ib[pairs["j"].astype(np.int64)]
    inner = pairs["v"] <= radius_px
    dist = _pair_distances(fa.descriptors, fb.descriptors, pa, pb)
    # Sort by (a, distance): per A the rows run from the best descriptor to the worst.
    order = _sort_by(pa, dist)
    pa, pb, dist, inner = pa[order], pb[order], dist[order], inner[order]
    first = np.ones(pa.size, bool)
    first[1:] = pa[1:] != pa[:-1]
    group = np.cumsum(first) - 1
    starts = np.flatnonzero(first)
    ends = np.r_[starts[1:], pa.size]
    inner_rows = np.flatnonzero(inner)
    g_in, pos = np.unique(group[inner_rows], return_index=True)
    best_row = inner_rows[pos]                        # best inner candidate of group g_in
    s0 = starts[g_in]
    # Rival: the group's best row if that is not ours (then it beats ours), else the next row.
    rival = np.where(best_row == s0, s0 + 1, s0)
    has_rival = rival < ends[g_in]
    second = np.full(best_row.size, np.inf, np.float32)
    second[has_rival] = dist[rival[has_rival]]
    keep = (dist[best_row] < config.ratio * second) | ~has_rival
    sel = best_row[keep]
    cand_a, cand_b, cand_d = pa[sel], pb[sel], dist[sel]
    if config.mutual and cand_a.size:
        # Among the inner candidate pairs, the best A for each B.
        rows_b = inner_rows[_sort_by(pb[inner_rows], dist[inner_rows])]
        pb_s, pa_s = pb[rows_b], pa[rows_b]
        first_b = np.ones(pb_s.size, bool)
        first_b[1:] = pb_s[1:] != pb_s[:-1]
        lut = np.full(len(fb), -1, np.int64)
        lut[pb_s[first_b]] = pa_s[first_b]
        m = lut[cand_b] == cand_a
        cand_a, cand_b, cand_d = cand_a[m], cand_b[m], cand_d[m]
    order = np.argsort(cand_a, kind="stable")
    return Matches(cand_a[order], cand_b[order], cand_d[order])
