"""Plane graph matching (paper Eqs. 18-20) on label images with exact ground truth."""
from __future__ import annotations

import numpy as np
import pytest

from acr.estimation.errors import InputError
from acr.estimation.plane_matching import (PlaneMatchConfig, affinity_matrix, best_assignment, exhaustive_assignment, match_planes,
                                       plane_distances, solve_assignment)
from acr.estimation.types import Features, Matches, PlaneSegmentation

W_IMG, H_IMG = 400, 300


def seg_from_rects(rects: dict[int, tuple[int, int, int, int]]) -> PlaneSegmentation:
    lab = np.zeros((H_IMG, W_IMG), np.int16)
    for pid, (x0, y0, x1, y1) in rects.items():
        lab[y0:y1, x0:x1] = pid
    return PlaneSegmentation(lab, 1.0, "ground-truth")


def features(points: np.ndarray) -> Features:
    n = len(points)
    p = np.asarray(points, np.float64)
    z = np.zeros(n, np.float32)
    return Features(p, p.copy(), np.zeros((n, 128), np.float32), z, z, z, W_IMG, H_IMG)


def points_in(rng, rect, n):
    x0, y0, x1, y1 = rect
    return np.c_[rng.uniform(x0 + 1, x1 - 2, n), rng.uniform(y0 + 1, y1 - 2, n)]


def build(rng, ref_rects, cur_rects, counts: dict[tuple[int, int], int]):
    """Matches: counts[(ref_plane, cur_plane)] pairs of keypoints inside those planes."""
    pr, pc = [], []
    for (a, i), n in counts.items():
        pr.append(points_in(rng, ref_rects[a], n))
        pc.append(points_in(rng, cur_rects[i], n))
    pr, pc = np.vstack(pr), np.vstack(pc)
    idx = np.arange(len(pr), dtype=np.int64)
    m = Matches(idx, idx.copy(), np.zeros(len(pr), np.float32))
    return seg_from_rects(ref_rects), seg_from_rects(cur_rects), features(pr), features(pc), m


RECTS = {1: (10, 10, 120, 140), 2: (130, 10, 390, 140), 3: (10, 160, 200, 290), 4: (260, 200, 390, 290)}


def test_permuted_plane_graph_recovered_exactly():
    rng = np.random.default_rng(0)
    perm = {1: 3, 2: 1, 3: 4, 4: 2}
    cur_rects = {perm[k]: r for k, r in RECTS.items()}        # same layout, ids permuted
    counts = {(a, perm[a]): 40 + 10 * a for a in RECTS}
    counts.update({(1, perm[2]): 6, (3, perm[4]): 5, (4, perm[1]): 7})   # wrong-plane outliers
    sr, sc, fr, fc, m = build(rng, RECTS, cur_rects, counts)
    res = match_planes(sr, sc, fr, fc, m)
    assert {(p.ref_plane, p.cur_plane) for p in res.pairs} == set(perm.items())
    assert [p.n_matches for p in sorted(res.pairs, key=lambda p: p.ref_plane)] == [50, 60, 70, 80]
    assert res.node_affinity.shape == (4, 4) and res.node_affinity.sum() == 260 + 18
    assert not res.swapped and res.refused == ()


def test_edge_term_decides_when_node_affinity_ties():
    # Ref: plane 1 touches plane 3, plane 2 is far from it. Cur: plane 2 touches plane 3.
    ref = {1: (10, 10, 100, 100), 2: (300, 10, 390, 100), 3: (100, 10, 200, 100)}
    cur = {1: (300, 200, 390, 290), 2: (10, 10, 100, 100), 3: (100, 10, 200, 100)}
    counts = {(1, 1): 20, (1, 2): 20, (2, 1): 20, (2, 2): 20, (3, 3): 60}
    rng = np.random.default_rng(1)
    sr, sc, fr, fc, m = build(rng, ref, cur, counts)
    node_only = match_planes(sr, sc, fr, fc, m, PlaneMatchConfig(edge_weight=0.0))
    res = match_planes(sr, sc, fr, fc, m)
    # Node affinity alone cannot tell: both assignments score the same.
    C = node_only.node_affinity
    assert C[0, 0] + C[1, 1] == C[0, 1] + C[1, 0]
    assert {(p.ref_plane, p.cur_plane) for p in res.pairs} == {(1, 2), (2, 1), (3, 3)}
    D_ref, D_cur = plane_distances(sr, [1, 2, 3]), plane_distances(sc, [1, 2, 3])
    assert D_ref[0, 2] == pytest.approx(0.0, abs=0.01) and D_cur[1, 2] == pytest.approx(0.0, abs=0.01)
    assert D_ref[1, 2] == pytest.approx(100 / np.hypot(W_IMG, H_IMG), abs=0.01)
    assert res.score > node_only.score   # the edge term adds to the chosen assignment


def test_more_ref_planes_than_cur_swaps_roles_and_refuses_the_extra():
    rng = np.random.default_rng(2)
    cur_rects = {1: RECTS[2], 2: RECTS[3], 3: RECTS[4]}
    counts = {(2, 1): 30, (3, 2): 30, (4, 3): 30, (1, 1): 3}
    sr, sc, fr, fc, m = build(rng, RECTS, cur_rects, counts)
    res = match_planes(sr, sc, fr, fc, m)
    assert res.swapped
    assert {(p.ref_plane, p.cur_plane) for p in res.pairs} == {(2, 1), (3, 2), (4, 3)}
    assert any("more planes" in r for r in res.refused)
    assert any(r.startswith("ref plane 1:") for r in res.refused)


def test_pairs_below_min_matches_dropped_with_reason():
    rng = np.random.default_rng(3)
    counts = {(1, 1): 40, (2, 2): 5, (3, 3): 40, (4, 4): 9}
    sr, sc, fr, fc, m = build(rng, RECTS, RECTS, counts)
    res = match_planes(sr, sc, fr, fc, m, PlaneMatchConfig(min_pair_matches=10))
    assert {(p.ref_plane, p.cur_plane) for p in res.pairs} == {(1, 1), (3, 3)}
    assert sorted(r.split(":")[0] for r in res.refused) == ["ref plane 2 -> cur plane 2", "ref plane 4 -> cur plane 4"]


def test_empty_inputs():
    empty = PlaneSegmentation(np.zeros((H_IMG, W_IMG), np.int16), 1.0, "two-view")
    full = seg_from_rects(RECTS)
    f = features(np.array([[20.0, 20.0]]))
    res = match_planes(empty, full, f, f, Matches.empty())
    assert res.pairs == () and res.score == 0.0 and res.node_affinity.shape == (0, 4)
    assert "no planes" in res.refused[0]
    res = match_planes(full, full, f, f, Matches.empty())
    assert res.pairs == () and res.node_affinity.sum() == 0 and len(res.refused) == 4
    with pytest.raises(InputError, match="outside"):
        match_planes(full, full, f, f, Matches(np.array([3]), np.array([0]), np.zeros(1, np.float32)))


def test_ipfp_path_close_to_the_exhaustive_optimum_on_random_graphs():
    """match_planes enumerates up to 8 planes; beyond that IPFP + 2-opt must stay close."""
    rng = np.random.default_rng(4)
    cfg = PlaneMatchConfig()
    hits, worst = 0, 1.0
    for _ in range(60):
        H, M = int(rng.integers(2, 6)), int(rng.integers(5, 7))
        C = rng.integers(0, 40, (H, M))
        P_ref, P_cur = rng.random((H, 2)), rng.random((M, 2))
        D_ref = np.linalg.norm(P_ref[:, None] - P_ref[None], axis=2)
        D_cur = np.linalg.norm(P_cur[:, None] - P_cur[None], axis=2)
        W = affinity_matrix(C, D_ref, D_cur, cfg)
        col = solve_assignment(W, H, M)
        assert len(set(col.tolist())) == H            # one-to-one
        x = np.zeros(H * M)
        x[np.arange(H) * M + col] = 1
        _, best = exhaustive_assignment(W, H, M)
        hits += bool(x @ W @ x >= best - 1e-9)
        worst = min(worst, float(x @ W @ x / best))
        assert np.array_equal(best_assignment(W, H, M), exhaustive_assignment(W, H, M)[0])
    assert hits >= 48 and worst >= 0.85   # measured: 51/60 optimal, worst 0.899 of the optimum
