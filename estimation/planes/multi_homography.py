"""Multi-homography fitting of point pairs and growing of plane regions from the inliers.

Shared by the two-view source (view <-> aux, same light) and the fallback source (ref <-> cur).
Fitting: sequential USAC (MAGSAC++) homographies with inlier removal, then a few rounds of
reassigning every pair to the model that explains it best, refitting, merging near-equal models
and discarding small ones (the polishing step of Progressive-X / J-linkage, done greedily).

Limit: planes that induce (nearly) the same homography cannot be told apart from the point
pairs. With a pure small translation b between the views, H = K (I - b n^T / d) K^-1 depends on
n / d only: parallel planes at similar depth (a facade and a slightly recessed panel) merge into
one model, and any plane seen with b almost parallel to it (b . n ~ 0) looks like the plane at
infinity. The photometric cue of the two-view source still separates them only where
the residual differs, i.e. not at all for identical homographies.
"""
from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from .base import PlaneConfig, bbox_slices, label_shape

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HomographyModels:
    """Models fitted to pairs p -> q. ``H[k]`` maps p to q for plane label k + 1;
    ``assignment`` (N,) holds the label of each pair (0 = outlier)."""

    H: tuple[np.ndarray, ...]
    assignment: np.ndarray

    @property
    def n_models(self) -> int:
        return len(self.H)


def transfer_error(H: np.ndarray, p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """|H p - q| in pixels of q (inf where H sends p to infinity)."""
    x = p @ H[:, :2].T + H[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.linalg.norm(x[:, :2] / x[:, 2:3] - q, axis=1)
    return np.where(np.isfinite(e), e, np.inf)


def _fit_lsq(p: np.ndarray, q: np.ndarray) -> np.ndarray | None:
    if p.shape[0] < 4:
        return None
    H, _ = cv2.findHomography(p, q, 0)
    return None if H is None or not np.all(np.isfinite(H)) else H


def fit_homographies(p: np.ndarray, q: np.ndarray, threshold_px: float, config: PlaneConfig) -> HomographyModels:
    """Fit several homographies to pairs (p_i -> q_i), full-res undistorted pixels."""
    p = np.asarray(p, np.float64).reshape(-1, 2)
    q = np.asarray(q, np.float64).reshape(-1, 2)
    n = p.shape[0]
    models: list[np.ndarray] = []
    remaining = np.arange(n)
    while remaining.size >= config.min_model_inliers and len(models) < config.max_models:
        H, mask = cv2.findHomography(p[remaining], q[remaining], cv2.USAC_MAGSAC, threshold_px,
                                     maxIters=config.usac_max_iters, confidence=config.usac_confidence)
        if H is None or mask is None:
            break
        inl = remaining[mask.ravel() > 0]
        # Re-score with the plain threshold: MAGSAC's mask uses its own sigma marginalisation.
        inl = inl[transfer_error(H, p[inl], q[inl]) < threshold_px]
        if inl.size < config.min_model_inliers:
            break
        models.append(H)
        remaining = np.setdiff1d(remaining, inl, assume_unique=True)
    if config.spatial_weight > 0 and n >= config.min_model_inliers:
        models = models + _local_proposals(p, q, threshold_px, config)
    nbrs = _neighbours(p, config.spatial_neighbours)
    assignment = np.zeros(n, np.int64)
    for _ in range(config.refine_rounds):
        if not models:
            break
        assignment = _assign_smooth(models, p, q, threshold_px, nbrs, config)
        refit = []
        for k in range(len(models)):
            idx = np.flatnonzero(assignment == k + 1)
            H = _fit_lsq(p[idx], q[idx]) if idx.size >= config.min_model_inliers else None
            if H is not None:
                refit.append(H)
        models = _merge(refit, p, q, threshold_px, config)
    assignment = _assign_smooth(models, p, q, threshold_px, nbrs, config) if models else np.zeros(n, np.int64)
    # Order planes by support (label 1 = most inliers) and drop those left too small.
    counts = np.array([(assignment == k + 1).sum() for k in range(len(models))], np.int64)
    order = [k for k in np.argsort(-counts, kind="stable") if counts[k] >= config.min_model_inliers]
    models = [models[k] for k in order[: config.max_models]]
    assignment = _assign_smooth(models, p, q, threshold_px, nbrs, config) if models else np.zeros(n, np.int64)
    log.debug("multi-homography: %d pairs -> %d models, %d inliers", n, len(models), int((assignment > 0).sum()))
    return HomographyModels(tuple(models), assignment)


def _neighbours(p: np.ndarray, k: int) -> np.ndarray:
    """(N, k) indices of each pair's k nearest other pairs in the first image (-1 padding)."""
    n = p.shape[0]
    if n < 2 or k <= 0:
        return np.full((n, 0), -1, np.int64)
    kk = min(k + 1, n)
    _, idx = cKDTree(p).query(p, kk)
    return np.asarray(idx, np.int64).reshape(n, kk)[:, 1:]


def _local_proposals(p: np.ndarray, q: np.ndarray, threshold_px: float, config: PlaneConfig) -> list[np.ndarray]:
    """Homographies of small image neighbourhoods (PEARL-style proposals): a straddling global
    model cannot hide a plane whose local patches all propose it. Seeded: reproducible."""
    n = p.shape[0]
    k = min(config.proposal_patch, n)
    rng = np.random.default_rng(0)
    seeds = rng.choice(n, size=min(config.proposals, n), replace=False)
    _, patch = cKDTree(p).query(p[seeds], k)
    patches = np.asarray(patch).reshape(len(seeds), k)

    def fit(rows: np.ndarray) -> list:
        out = []
        for idx in rows:
            H = _fit_lsq(p[idx], q[idx])
            if H is None:
                continue
            inl = transfer_error(H, p, q) < threshold_px
            if inl.sum() >= config.min_model_inliers:
                out.append((int(inl.sum()), H, inl))
        return out

    # Half the patches on a second thread (findHomography releases the GIL); seed order kept.
    half = len(patches) // 2
    with ThreadPoolExecutor(2) as pool:
        first = pool.submit(fit, patches[:half])
        rest = fit(patches[half:])
        props = first.result() + rest
    kept: list[tuple[np.ndarray, np.ndarray]] = []
    for _, H, inl in sorted(props, key=lambda x: -x[0]):
        # Keep distinct hypotheses only (inlier sets overlapping < 50%).
        if all((inl & m).sum() < 0.5 * min(inl.sum(), m.sum()) for _, m in kept):
            kept.append((H, inl))
    return [H for H, _ in kept[: config.max_models * 3]]


def _assign_smooth(models: list[np.ndarray], p: np.ndarray, q: np.ndarray, threshold_px: float,
                   nbrs: np.ndarray, config: PlaneConfig) -> np.ndarray:
    """Labels minimising a truncated-quadratic data term plus a Potts term on the k-NN graph
    (ICM from the per-pair best): cost_k = min(e^2 / thr^2, 1) + w * (share of neighbours with
    another label); label 0 (outlier) costs 1 + its Potts term."""
    err = _errors(models, p, q)
    data = np.minimum((err / threshold_px) ** 2, 1.0)
    data = np.c_[np.ones(p.shape[0]), data]                 # column 0 = outlier
    data[:, 1:][err >= threshold_px] = np.inf               # never assign beyond the threshold
    lab = np.argmin(data, axis=1)
    w = config.spatial_weight
    if w <= 0 or nbrs.shape[1] == 0:
        return lab.astype(np.int64)
    kn = nbrs.shape[1]
    for _ in range(config.spatial_rounds):
        onehot = np.zeros((p.shape[0], len(models) + 1))
        np.add.at(onehot, (np.repeat(np.arange(p.shape[0]), kn), lab[nbrs].ravel()), 1.0)
        cost = data + w * (1.0 - onehot / kn)
        new = np.argmin(cost, axis=1)
        if np.array_equal(new, lab):
            break
        lab = new
    return lab.astype(np.int64)


def _errors(models: list[np.ndarray], p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N, M) transfer error of every pair under every model."""
    return np.stack([transfer_error(H, p, q) for H in models], axis=1)


def _assign(err: np.ndarray, threshold_px: float) -> np.ndarray:
    """Label (model index + 1, 0 = none within the threshold) of each row of ``err`` (N, M)."""
    best = np.argmin(err, axis=1)
    ok = err[np.arange(err.shape[0]), best] < threshold_px
    return np.where(ok, best + 1, 0).astype(np.int64)


def _merge(models: list[np.ndarray], p: np.ndarray, q: np.ndarray, threshold_px: float,
           config: PlaneConfig) -> list[np.ndarray]:
    """Merge models whose inliers the other model also explains (nearly equal homographies)."""
    merged = True
    while merged and len(models) > 1:
        merged = False
        # Every model's errors on every pair once per pass: the pair tests below read them
        # (1920 px pose: recomputing them per pair was 0.36 s of the segmentation's 0.93 s).
        err = _errors(models, p, q)
        assignment = _assign(err, threshold_px)
        m = len(models)
        counts = np.bincount(assignment, minlength=m + 1)[1:]
        # e[i, j]: median error of model i on model j's pairs, all i at once per j.
        e = np.full((m, m), np.inf)
        for j in np.flatnonzero(counts >= 4):
            e[:, j] = np.median(err[assignment == j + 1], axis=0)
        close = np.triu(np.maximum(e, e.T) < config.merge_factor * threshold_px, k=1)
        for i, j in np.argwhere(close):          # row-major: the first pair (i, j) merges
            union = (assignment == i + 1) | (assignment == j + 1)
            H = _fit_lsq(p[union], q[union])
            if H is not None:
                models = [mk for k, mk in enumerate(models) if k not in (i, j)] + [H]
                merged = True
                break
    return models


def seed_labels(keypoints_full: np.ndarray, assignment: np.ndarray, width: int, height: int,
                scale: float, config: PlaneConfig, hulls: list[np.ndarray] | None = None) -> np.ndarray:
    """Label image by nearest inlier keypoint, limited to each model's convex hull (dilated by
    the seed reach) and to ``seed_reach_frac`` of the diagonal from any inlier."""
    shape = label_shape(width, height, scale)
    labels = np.zeros(shape, np.int16)
    if not np.any(assignment > 0):
        return labels
    reach = config.seed_reach_frac * float(np.hypot(*shape))
    seeds = np.full(shape, 255, np.uint8)
    seed_label = np.zeros(shape, np.int16)
    pix = label_pixels(keypoints_full, scale, shape)
    inl = np.flatnonzero(assignment > 0)
    seeds[pix[inl, 1], pix[inl, 0]] = 0
    seed_label[pix[inl, 1], pix[inl, 0]] = assignment[inl]
    dist, nearest = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    # Map Voronoi cell ids back to the label of the seed pixel that owns the cell.
    ys, xs = np.nonzero(seeds == 0)
    cell_to_label = np.zeros(int(nearest.max()) + 1, np.int16)
    cell_to_label[nearest[ys, xs]] = seed_label[ys, xs]
    labels = cell_to_label[nearest]
    labels[dist > reach] = 0
    if hulls is None:
        hulls = model_hulls(pix, assignment, shape, reach)
    for k in range(1, int(assignment.max()) + 1):
        labels[(labels == k) & (hulls[k - 1] == 0)] = 0
    return labels


def label_pixels(keypoints_full: np.ndarray, scale: float, shape: tuple[int, int]) -> np.ndarray:
    """(N,2) full-res pixels -> integer label-image pixels (same convention as label_of)."""
    xy = (np.asarray(keypoints_full, np.float64) + 0.5) * scale - 0.5
    return np.clip(np.rint(xy).astype(np.int64), 0, [shape[1] - 1, shape[0] - 1])


def model_hulls_full(keypoints_full: np.ndarray, assignment: np.ndarray, shape: tuple[int, int],
                     scale: float, config: PlaneConfig) -> list[np.ndarray]:
    reach = config.seed_reach_frac * float(np.hypot(*shape))
    return model_hulls(label_pixels(keypoints_full, scale, shape), assignment, shape, reach)


# The dilated hull is the convex hull of the hull's vertices each grown into a HULL_DISC_VERTICES-gon
# (the Minkowski sum of two convex sets), filled with HULL_FILL_SHIFT fractional bits. Its radius:
# equal area with the disc, minus HULL_RADIUS_TRIM_PX because fillConvexPoly keeps every pixel the
# edge touches; then 0.1 % of the pixels of a distance-transform dilation differ (a one-pixel band
# at the border, measured on random hulls at 960 x 640), at a tenth of the cost.
HULL_DISC_VERTICES = 64
HULL_FILL_SHIFT = 4
HULL_RADIUS_TRIM_PX = 0.25


def model_hulls(pix: np.ndarray, assignment: np.ndarray, shape: tuple[int, int], dilate_px: float) -> list[np.ndarray]:
    """Per model, the convex hull of its inlier pixels dilated by ``dilate_px`` (uint8 masks)."""
    n = HULL_DISC_VERTICES
    ang = np.arange(n) * 2.0 * np.pi / n
    radius = max(0.0, dilate_px - HULL_RADIUS_TRIM_PX) * np.sqrt(2.0 * np.pi / (n * np.sin(2.0 * np.pi / n)))
    disc = np.c_[np.cos(ang), np.sin(ang)] * radius if dilate_px > 0 else np.zeros((1, 2))
    out = []
    for k in range(1, int(assignment.max()) + 1):
        m = np.zeros(shape, np.uint8)
        pts = pix[assignment == k].astype(np.int32)
        if pts.shape[0] >= 3:
            corners = cv2.convexHull(pts).reshape(-1, 2).astype(np.float64)
            grown = (corners[:, None, :] + disc[None]).reshape(-1, 2)
            hull = cv2.convexHull(np.rint(grown * (1 << HULL_FILL_SHIFT)).astype(np.int32))
            cv2.fillConvexPoly(m, hull, 1, cv2.LINE_8, HULL_FILL_SHIFT)
        out.append(m)
    return out


def clean_labels(labels: np.ndarray, config: PlaneConfig) -> np.ndarray:
    """Median-smooth and drop connected pieces below ``min_region_frac`` of the image.

    Labels keep their numbers (model k+1 stays label k+1, so a view and its partner segmented
    from the same clusters agree); a model whose region vanished leaves a gap in the ids.
    """
    lab = labels.astype(np.int16)
    if lab.max() <= 0:
        return lab
    # medianBlur on 8-bit supports any odd ksize; labels fit in uint8 (<= max_models).
    lab = cv2.medianBlur(np.clip(lab, 0, 255).astype(np.uint8), 5).astype(np.int16)
    min_area = config.min_region_frac * lab.size
    out = np.zeros_like(lab)
    for k in range(1, int(lab.max()) + 1):
        m = (lab == k).astype(np.uint8)
        sl = bbox_slices(m, 0)      # the components lie inside the region's box
        if sl is None:
            continue
        n, comp, stats, _ = cv2.connectedComponentsWithStats(m[sl], connectivity=4)
        keep = np.zeros(n, bool)
        keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
        out[sl][keep[comp]] = k
    return out
