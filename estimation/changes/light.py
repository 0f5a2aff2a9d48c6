"""The light's piecewise part: materials, so that the local colour balance (cues.py) follows
the light within one material and not across a material's edge.

A highlight's share of a pixel's brightness depends on the surface's gloss (the twin's wood
windows under a front light: grey-pink in the reference, brown under the side light; the brick
and plaster around them: no gloss), so the correction it needs is smooth within one material and
steps at its edge. A running median over a square that straddles the edge follows the majority:
at a window's corner (a quarter of the square is window) the wall's correction is applied to the
window and its corners read as changes (twin palace_wings: 1 300 of its 1 640 false-alarm px).

Materials are clusters of chromaticity (k-means), in each image on its own. A median within a
material, over a square ``material_window`` times as wide, is used where both images' restricted
medians agree against the plain one (the middle of the three): a change made since the reference
is a material of the current image only, so the reference's restricted median and the plain one
agree and it is not followed (and the reverse for what was removed); the wider square keeps a
change that takes the corner of a material (FGCD: paint lost at a patch's corner) from being the
material's majority there. The corrections are then resized to full resolution within the
reference's materials, so that the step stays a step.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# k-means on at most this many pixels, this many iterations (the clusters only need to separate
# materials whose chromaticities differ, not to be optimal).
KMEANS_SAMPLES = 20_000
KMEANS_ITERATIONS = 10
# A material has a median of its own where it covers at least this share of the window (fewer
# pixels: the plain median).
MIN_SHARE = 0.1


@dataclass(frozen=True)
class Pieces:
    """Materials on one grid: ``labels`` (int32, 0..len(centres)-1) and, per material, where it takes a
    median of its own (``enough``, bool; material_pieces)."""

    labels: np.ndarray
    centres: np.ndarray                          # n x len(chroma): each material's chromaticity
    enough: list[np.ndarray]
    boxes: list[tuple[int, int, int, int]]      # (y0, y1, x0, x1) of each material's ``enough``


def _kmeans(x: np.ndarray, n: int) -> np.ndarray:
    """Cluster centres (n x d) of the rows of ``x`` (k-means++ start, fixed seed: the same image
    gives the same materials)."""
    rng = np.random.default_rng(0)
    if x.shape[0] > KMEANS_SAMPLES:
        x = x[rng.choice(x.shape[0], KMEANS_SAMPLES, replace=False)]
    centres = [x[rng.integers(x.shape[0])]]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, n):
        if not d2.sum() > 0:
            break
        centres.append(x[rng.choice(x.shape[0], p=d2 / d2.sum())])
        d2 = np.minimum(d2, ((x - centres[-1]) ** 2).sum(1))
    c = np.array(centres)
    for _ in range(KMEANS_ITERATIONS):
        lab = _nearest(x, c)
        for j in range(c.shape[0]):
            if (lab == j).any():
                c[j] = x[lab == j].mean(0)
    return c


def _nearest(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Index of the nearest centre (rows of ``c``) of each row of ``x``. A loop over the centres:
    a matrix product would go through BLAS, whose threads cost more than the arithmetic here."""
    cols = [np.ascontiguousarray(x[:, i], np.float32) for i in range(x.shape[1])]
    best = np.full(x.shape[0], np.inf, np.float32)
    lab = np.zeros(x.shape[0], np.int32)
    for j, cj in enumerate(c.astype(np.float32)):
        d = (cols[0] - cj[0]) ** 2
        for i in range(1, len(cols)):
            d += (cols[i] - cj[i]) ** 2
        closer = d < best
        best[closer] = d[closer]
        lab[closer] = j
    return lab


def material_pieces(chroma: list[np.ndarray], n: int, window: int, min_share: float = MIN_SHARE) -> Pieces:
    """``n`` materials from the chromaticity planes ``chroma`` (one grid), each with where it
    covers at least ``min_share`` of the ``window`` x ``window`` square its median is taken over
    (``enough``: elsewhere too few of its pixels are near for a median of their own)."""
    h, w = chroma[0].shape
    x = np.stack([c.ravel() for c in chroma], axis=1).astype(np.float32)
    centres = _kmeans(x, n)
    labels = _nearest(x, centres).reshape(h, w)
    enough, boxes = [], []
    for j in range(centres.shape[0]):
        mine = (labels == j).astype(np.float32)
        share = cv2.boxFilter(mine, -1, (window, window), borderType=cv2.BORDER_REFLECT)
        e = (mine > 0) & (share >= min_share)
        ys, xs = np.nonzero(e.any(1))[0], np.nonzero(e.any(0))[0]
        enough.append(e)
        boxes.append((int(ys[0]), int(ys[-1]) + 1, int(xs[0]), int(xs[-1]) + 1) if ys.size else (0, 0, 0, 0))
    return Pieces(labels, centres, enough, boxes)


def _own_median(q: np.ndarray, plain: np.ndarray, k: int, pieces: Pieces) -> np.ndarray:
    """``plain`` (the k x k median of ``q``) with each material's pixels that have ``enough`` of
    it replaced by the median over that material's pixels only. The other materials' pixels are
    replaced by a checkerboard of 0 and 255: as many below as above every value, they leave the
    median's rank among the material's own pixels where it was (to within the checkerboard's
    imbalance in a window, at most one row). Each material's median is formed only over the
    bounding box of its pixels plus the window: most materials are local."""
    out = plain.copy()
    checker = (np.indices(q.shape).sum(0) % 2 * 255).astype(np.uint8)
    r = k // 2
    h, w = q.shape
    for j, (y0, y1, x0, x1) in enumerate(pieces.boxes):
        if y1 <= y0:
            continue
        a0, a1, b0, b1 = max(0, y0 - r), min(h, y1 + r), max(0, x0 - r), min(w, x1 + r)
        sub = np.where(pieces.labels[a0:a1, b0:b1] == j, q[a0:a1, b0:b1], checker[a0:a1, b0:b1])
        own = cv2.medianBlur(np.ascontiguousarray(sub), k)
        sel = pieces.enough[j][a0:a1, b0:b1]
        out[a0:a1, b0:b1][sel] = own[sel]
    return out


def piecewise_median(q: np.ndarray, k: int, pieces: tuple[Pieces, Pieces], k_own: int) -> np.ndarray:
    """Running k x k median of the 8-bit map ``q`` that follows a material's edge only where both
    images show it: the middle of the plain median and the medians within the reference's and
    within the current image's materials (``pieces``). At a material both images show (a
    window's corner) the two restricted medians agree and win; a change made since the
    reference is a material of the current image only, so the reference's restricted median and
    the plain one agree and the change is not followed (and the reverse for what was removed)."""
    plain = cv2.medianBlur(q, k)
    a, b = (_own_median(q, plain, k_own, p) for p in pieces)
    return np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), plain))


def upsample_within(maps: list[np.ndarray], pieces: Pieces, chroma_full: list[np.ndarray],
                    tolerance: list[float]) -> list[np.ndarray]:
    """The maps of ``pieces``' grid resized (bilinear) to the grid of ``chroma_full`` (the same
    chromaticity the materials came from, at full size), each pixel interpolating only from the
    cells of its own material where its four cells hold more than one: a correction that steps at
    a material's edge keeps its step (bilinear alone blends the two sides over a cell)."""
    h, w = chroma_full[0].shape
    hs, ws = pieces.labels.shape
    out = [cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) for m in maps]
    def quad(x):       # each cell with its right, lower and lower-right neighbours
        p = np.pad(x, ((0, 1), (0, 1)), mode="edge")
        return p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]

    a, b, c, d = quad(pieces.labels)
    mixed = (a != b) | (a != c) | (a != d)
    # Only where the maps step between the four cells (by more than ``tolerance``): a material the
    # clusters cut in two has about one correction on both sides.
    step = np.zeros_like(mixed)
    for m, tol in zip(maps, tolerance):
        q = quad(m)
        step |= (np.maximum(np.maximum(q[0], q[1]), np.maximum(q[2], q[3])) -
                 np.minimum(np.minimum(q[0], q[1]), np.minimum(q[2], q[3]))) > tol
    mixed &= step
    # cv2.resize's bilinear grid: full-res pixel x sits at (x + 0.5) ws / w - 0.5 on the small one.
    fy = (np.arange(h) + 0.5) * (hs / h) - 0.5
    fx = (np.arange(w) + 0.5) * (ws / w) - 0.5
    y0 = np.clip(np.floor(fy), 0, hs - 1).astype(np.intp)
    x0 = np.clip(np.floor(fx), 0, ws - 1).astype(np.intp)
    ys, xs = np.nonzero(mixed[np.ix_(y0, x0)])
    if ys.size == 0:
        return out
    own = _nearest(np.stack([c[ys, xs] for c in chroma_full], axis=1), pieces.centres)
    wy, wx = np.clip(fy[ys] - y0[ys], 0, 1), np.clip(fx[xs] - x0[xs], 0, 1)
    ya, xa = y0[ys], x0[xs]
    yb, xb = np.minimum(ya + 1, hs - 1), np.minimum(xa + 1, ws - 1)
    wsum = np.zeros(ys.size, np.float32)
    acc = [np.zeros(ys.size, np.float32) for _ in maps]
    for yy, xx, wt in ((ya, xa, (1 - wy) * (1 - wx)), (ya, xb, (1 - wy) * wx), (yb, xa, wy * (1 - wx)), (yb, xb, wy * wx)):
        wt = (wt * (pieces.labels[yy, xx] == own)).astype(np.float32)
        wsum += wt
        for i, m in enumerate(maps):
            acc[i] += wt * m[yy, xx]
    ok = wsum > 1e-6
    for i in range(len(maps)):
        out[i][ys[ok], xs[ok]] = acc[i][ok] / wsum[ok]
    return out
