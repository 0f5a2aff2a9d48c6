"""One-to-one matching of the planes of the reference and the current image (paper Eqs. 18-20).

Graph matching: nodes are planes; the node affinity of (ref plane a, cur plane i) is the number
of SIFT matches between the two regions; the edge affinity of the assignments (a->i, b->j) is
the similarity of the minimum Euclidean distance between planes a and b in the reference and
between i and j in the current image: exp(-(d_ab - d_ij)^2 / sigma^2), distances normalised by
the label image's diagonal (cv2.distanceTransform on the label images). The affinity matrix W
(HM x HM) is maximised over one-to-one assignments exactly by enumeration while that is cheap
(up to 8 planes per image), else by IPFP (Leordeanu et al., NIPS 2009) from spectral and
node-only starts plus a 2-opt polish; pairs with too few matches are dropped and the reason returned. The paper uses
FGM (MATLAB/C++ only); with < ~20 planes per image any of these solvers is exact in practice
(docs/METHOD.md); the tests compare IPFP against enumeration.
"""
from __future__ import annotations

import itertools
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from .errors import InputError
from .planes.base import bbox_slices
from .types import Features, Matches, PlaneSegmentation

# Enumerate every one-to-one assignment up to this many (8 planes in each image: 40320, ~50 ms).
EXHAUSTIVE_MAX = 50000


@dataclass(frozen=True)
class PlaneMatchConfig:
    """``min_pair_matches``: a plane pair needs this many SIFT matches (our choice: fewer cannot
    support a homography worth fusing; 4 is the algebraic minimum). ``sigma``: edge affinity
    width in units of the image diagonal (0.05: a 5% change of the gap between two planes halves
    the similarity to ~e^-1). ``edge_weight``: weight of the edge term relative to node affinities
    normalised to [0, 1] (each plane's edges are averaged, so the edge term can decide between
    near-equal node affinities but not override a clear count). ``max_iters``: IPFP iterations."""

    min_pair_matches: int = 10
    sigma: float = 0.05
    edge_weight: float = 0.5
    max_iters: int = 50

    def __post_init__(self) -> None:
        if self.min_pair_matches < 1:
            raise InputError(f"plane matching: min_pair_matches must be >= 1, got {self.min_pair_matches}")
        if not self.sigma > 0:
            raise InputError(f"plane matching: sigma must be > 0, got {self.sigma}")
        if self.edge_weight < 0:
            raise InputError(f"plane matching: edge_weight must be >= 0, got {self.edge_weight}")


@dataclass(frozen=True)
class PlanePair:
    ref_plane: int
    cur_plane: int
    n_matches: int


@dataclass(frozen=True)
class PlaneMatching:
    """Matched plane pairs, the assignment's score x^T W x, the (H, M) match counts between
    ref planes (rows, ascending ids) and cur planes (columns), and why planes were left out.
    ``swapped``: the solver ran with the roles exchanged because H > M."""

    pairs: tuple[PlanePair, ...]
    score: float
    node_affinity: np.ndarray
    refused: tuple[str, ...] = ()
    ref_ids: tuple[int, ...] = ()
    cur_ids: tuple[int, ...] = ()
    swapped: bool = False


# Every this-many border pixel gives plane_distances' first upper bound.
BORDER_BOUND_STRIDE = 16


def plane_distances(seg: PlaneSegmentation, ids: list[int]) -> np.ndarray:
    """(n, n) minimum Euclidean distance between plane regions / label-image diagonal."""
    lab = seg.labels
    n = len(ids)
    D = np.zeros((n, n))
    diag = float(np.hypot(*lab.shape))
    # The closest pixels of two disjoint regions are border pixels of both (an interior pixel has
    # a neighbour of its own region one step closer), so a KD-tree over the 4-connected borders
    # gives the exact minimum (as a full-image distance transform per plane did, 0.11 s at 1920 px).
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    trees = []
    for pa in ids:
        m = (lab == pa).astype(np.uint8)
        sl = bbox_slices(m, 1)
        if sl is None:
            trees.append(None)
            continue
        c = m[sl]
        ys, xs = np.nonzero(c & (1 - cv2.erode(c, cross)))
        trees.append(cKDTree(np.c_[xs + sl[1].start, ys + sl[0].start]))
    for a in range(n):
        for b in range(a + 1, n):
            if trees[a] is None or trees[b] is None:
                D[a, b] = D[b, a] = np.inf
                continue
            D[a, b] = D[b, a] = _min_distance(trees[a], trees[b]) / diag
    return D


def _min_distance(ta: cKDTree, tb: cKDTree) -> float:
    """Exact minimum distance between two point sets: a strided subsample's minimum bounds the
    search, so the full query prunes almost every branch (half the time of a plain query)."""
    if ta.n > tb.n:
        ta, tb = tb, ta
    bound = float(tb.query(ta.data[::BORDER_BOUND_STRIDE], k=1)[0].min())
    d = tb.query(ta.data, k=1, distance_upper_bound=bound + 1e-6)[0]
    return float(min(bound, d.min()))


def affinity_matrix(C: np.ndarray, D_ref: np.ndarray, D_cur: np.ndarray, config: PlaneMatchConfig) -> np.ndarray:
    """W (HM x HM), index a * M + i for the assignment ref a -> cur i."""
    H, M = C.shape
    top = float(C.max()) if C.size and C.max() > 0 else 1.0
    E = np.exp(-((D_ref[:, None, :, None] - D_cur[None, :, None, :]) ** 2) / config.sigma ** 2)  # [a,i,b,j]
    # One-to-one: no edge between assignments sharing a ref or a cur plane.
    same_a = np.eye(H, dtype=bool)[:, None, :, None]
    same_i = np.eye(M, dtype=bool)[None, :, None, :]
    E = np.where(same_a | same_i, 0.0, E) * (config.edge_weight / max(H - 1, 1))
    W = E.reshape(H * M, H * M)
    W[np.diag_indices_from(W)] = (C / top).ravel()
    return W


def solve_assignment(W: np.ndarray, H: int, M: int, max_iters: int = 50) -> np.ndarray:
    """Maximise x^T W x over one-to-one assignments (H <= M) by IPFP, started from the spectral
    solution and from the node-affinity-only assignment; the best discrete iterate wins.
    Returns (H,) column index per row."""
    if H == 0 or M == 0:
        return np.zeros(0, np.int64)

    def discretise(v: np.ndarray) -> np.ndarray:
        rows, cols = linear_sum_assignment(-v.reshape(H, M))
        b = np.zeros(H * M)
        b[rows * M + cols] = 1.0
        return b

    _, V = np.linalg.eigh((W + W.T) / 2.0)
    starts = [np.abs(V[:, -1]) / (np.abs(V[:, -1]).sum() or 1.0), discretise(np.diag(W).copy())]
    best, best_score = starts[1], starts[1] @ W @ starts[1]
    for x in starts:
        for _ in range(max_iters):
            b = discretise(W @ x)
            s = b @ W @ b
            if s > best_score + 1e-12:
                best, best_score = b, s
            d = b - x
            c_lin = x @ W @ d
            c_quad = d @ W @ d
            t = 1.0 if c_quad >= 0 else min(-c_lin / c_quad, 1.0)
            if np.linalg.norm(t * d) < 1e-9:
                break
            x = x + t * d
    return _local_search(W, np.argmax(best.reshape(H, M), axis=1), M)


def _score(W: np.ndarray, col: np.ndarray, M: int) -> float:
    idx = np.arange(col.size) * M + col
    return float(W[np.ix_(idx, idx)].sum())


def _local_search(W: np.ndarray, col: np.ndarray, M: int) -> np.ndarray:
    """2-opt polish of a discrete assignment: swap two rows' columns or move a row to a free
    column while the score rises (IPFP alone stops in local optima on ~1/3 of random graphs)."""
    col = col.copy()
    score = _score(W, col, M)
    improved = True
    while improved:
        improved = False
        for r in range(col.size):
            for c in range(M):
                if c == col[r]:
                    continue
                trial = col.copy()
                other = np.flatnonzero(trial == c)
                trial[other] = col[r]
                trial[r] = c
                s = _score(W, trial, M)
                if s > score + 1e-12:
                    col, score, improved = trial, s, True
    return col


def best_assignment(W: np.ndarray, H: int, M: int, max_iters: int = 50) -> np.ndarray:
    """Exact enumeration while M!/(M-H)! <= EXHAUSTIVE_MAX (all realistic facades), else IPFP."""
    if H and M and math.perm(M, H) <= EXHAUSTIVE_MAX:
        return exhaustive_assignment(W, H, M)[0]
    return solve_assignment(W, H, M, max_iters)


def exhaustive_assignment(W: np.ndarray, H: int, M: int) -> tuple[np.ndarray, float]:
    """The best one-to-one assignment by enumeration, vectorised (first best in lexicographic
    order on ties, so the result is reproducible)."""
    if H == 0 or M == 0:
        return np.zeros(0, np.int64), 0.0
    perms = np.array(list(itertools.permutations(range(M), H)), np.int64)
    idx = perms + (np.arange(H) * M)[None, :]
    scores = W[idx[:, :, None], idx[:, None, :]].sum(axis=(1, 2))
    k = int(np.argmax(scores))
    return perms[k], float(scores[k])


def match_planes(seg_ref: PlaneSegmentation, seg_cur: PlaneSegmentation, feat_ref: Features,
                 feat_cur: Features, matches: Matches, config: PlaneMatchConfig = PlaneMatchConfig()) -> PlaneMatching:
    """Pair reference planes with current planes; ``matches.idx_a`` index ``feat_ref`` and
    ``matches.idx_b`` index ``feat_cur`` (keypoints looked up in each label image)."""
    if len(matches) and (matches.idx_a.max() >= len(feat_ref) or matches.idx_b.max() >= len(feat_cur)):
        raise InputError("plane matching: matches index outside feat_ref or feat_cur")
    ref_ids, cur_ids = seg_ref.plane_ids(), seg_cur.plane_ids()
    H, M = len(ref_ids), len(cur_ids)
    lr = seg_ref.label_of(feat_ref.keypoints[matches.idx_a])
    lc = seg_cur.label_of(feat_cur.keypoints[matches.idx_b])
    C = np.zeros((H, M), np.int64)
    if H and M:
        ri = {p: k for k, p in enumerate(ref_ids)}
        ci = {p: k for k, p in enumerate(cur_ids)}
        both = (lr > 0) & (lc > 0)
        for a, i in zip(lr[both].tolist(), lc[both].tolist()):
            if a in ri and i in ci:
                C[ri[a], ci[i]] += 1
    refused: list[str] = []
    if H == 0 or M == 0:
        refused.append(f"no planes to match (ref has {H}, cur has {M})")
        return PlaneMatching((), 0.0, C, tuple(refused), tuple(ref_ids), tuple(cur_ids))
    # The two views on the rig's two cores (the KD-tree queries and erosions release the GIL).
    with ThreadPoolExecutor(2) as pool:
        f_ref = pool.submit(plane_distances, seg_ref, ref_ids)
        D_cur = plane_distances(seg_cur, cur_ids)
        D_ref = f_ref.result()
    swapped = H > M
    if swapped:
        refused.append(f"ref has more planes than cur ({H} > {M}): matched with roles swapped")
        W = affinity_matrix(C.T, D_cur, D_ref, config)
        col = best_assignment(W, M, H, config.max_iters)
        assign = [(int(r), int(c)) for c, r in enumerate(col)]
    else:
        W = affinity_matrix(C, D_ref, D_cur, config)
        col = best_assignment(W, H, M, config.max_iters)
        assign = [(r, int(c)) for r, c in enumerate(col)]
    x = np.zeros(H * M)
    pairs: list[PlanePair] = []
    W_ref = affinity_matrix(C, D_ref, D_cur, config) if swapped else W
    for r, c in sorted(assign):
        n = int(C[r, c])
        if n < config.min_pair_matches:
            refused.append(f"ref plane {ref_ids[r]} -> cur plane {cur_ids[c]}: {n} matches < min_pair_matches {config.min_pair_matches}")
            continue
        x[r * M + c] = 1.0
        pairs.append(PlanePair(ref_ids[r], cur_ids[c], n))
    paired_r = {p.ref_plane for p in pairs}
    for r in ref_ids:
        if r not in paired_r and not any(s.startswith(f"ref plane {r} ->") for s in refused):
            refused.append(f"ref plane {r}: no cur plane left (one-to-one)")
    return PlaneMatching(tuple(pairs), float(x @ W_ref @ x), C, tuple(refused), tuple(ref_ids),
                         tuple(cur_ids), swapped)
