"""Changed regions: polygons from the binary map, areas, and known/new across inspections.

Coordinates: full-resolution pixels; ``polygon_cur_px`` in the current image, ``polygon_ref_px``
the same outline mapped into the reference by H_cur_ref^-1 (inspections of one site share the
reference frame, so regions of different inspections are compared there).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

# A region is "known" when it overlaps a previous one by this fraction of the smaller area, after
# both were grown by KNOWN_TOLERANCE_PX (the relocalization residual and the outline's jitter).
KNOWN_OVERLAP = 0.2
KNOWN_TOLERANCE_PX = 3
# Polygon simplification (working px): outlines within a pixel of the map's edge.
POLY_EPS_PX = 0.7


@dataclass(frozen=True)
class ChangeRegion:
    """One connected changed region. ``area_mm2`` only where depth was known; ``status`` is
    "new" or "known" once compared with the site's history, else ""; ``confidence`` in [0, 1]:
    the mean change probability times the registration's confidence (register.py), None when
    not known (regions stored before it was reported)."""

    id: int
    polygon_cur_px: np.ndarray          # (N,2) float64
    polygon_ref_px: np.ndarray          # (N,2) float64
    area_px: float
    area_mm2: float | None
    centroid_cur_px: tuple[float, float]
    mean_probability: float
    status: str = ""
    confidence: float | None = None

    def to_json(self) -> dict:
        return {"id": self.id, "status": self.status, "area_px": round(float(self.area_px), 1),
                "confidence": None if self.confidence is None else round(float(self.confidence), 4),
                "area_mm2": None if self.area_mm2 is None else round(float(self.area_mm2), 3),
                "centroid_cur_px": [round(float(c), 2) for c in self.centroid_cur_px],
                "mean_probability": round(float(self.mean_probability), 4),
                "polygon_cur_px": np.round(self.polygon_cur_px, 2).tolist(),
                "polygon_ref_px": np.round(self.polygon_ref_px, 2).tolist()}

    @staticmethod
    def from_json(d: dict) -> "ChangeRegion":
        return ChangeRegion(int(d["id"]), np.asarray(d["polygon_cur_px"], np.float64).reshape(-1, 2),
                            np.asarray(d["polygon_ref_px"], np.float64).reshape(-1, 2), float(d["area_px"]),
                            None if d.get("area_mm2") is None else float(d["area_mm2"]),
                            tuple(float(c) for c in d["centroid_cur_px"]), float(d["mean_probability"]),
                            str(d.get("status", "")),
                            None if d.get("confidence") is None else float(d["confidence"]))


def _to_full(xy_work: np.ndarray, scale: float) -> np.ndarray:
    return (np.asarray(xy_work, np.float64) + 0.5) / scale - 0.5


def _map_points(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    if len(xy) == 0:
        return xy
    return cv2.perspectiveTransform(xy.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)


def extract_regions(binary: np.ndarray, prob: np.ndarray, scale: float, H_cur_ref: np.ndarray,
                    mm2_per_px: np.ndarray | None, registration_confidence: float = 1.0) -> list[ChangeRegion]:
    """Regions of a working-resolution binary map (bool); ``mm2_per_px``: working-resolution map
    of the surface area (mm^2) one *full-resolution* pixel covers, or None."""
    n, lab, stats, cents = cv2.connectedComponentsWithStats(binary.astype(np.uint8), connectivity=8)
    H_ref_cur = np.linalg.inv(H_cur_ref)
    out = []
    for k in range(1, n):
        x, y, w, h, area = stats[k]
        sub = (lab[y:y + h, x:x + w] == k).astype(np.uint8)
        cs, _ = cv2.findContours(np.pad(sub, 1), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        c = max(cs, key=cv2.contourArea)
        c = cv2.approxPolyDP(c, POLY_EPS_PX, True).reshape(-1, 2).astype(np.float64) + (x - 1, y - 1)
        poly = _to_full(c, scale)
        sel = lab[y:y + h, x:x + w] == k
        a_mm2 = None
        if mm2_per_px is not None:
            v = mm2_per_px[y:y + h, x:x + w][sel]
            v = v[np.isfinite(v)]
            a_mm2 = float(np.median(v) * area / scale ** 2) if v.size else None
        p = float(prob[y:y + h, x:x + w][sel].mean())
        out.append(ChangeRegion(len(out) + 1, poly, _map_points(H_ref_cur, poly), float(area / scale ** 2), a_mm2,
                                tuple(_to_full(cents[k], scale)), p, confidence=p * registration_confidence))
    return out


# Grid step (full-res px) of the nearest-keypoint depth map: depth varies slowly across a facade.
DEPTH_GRID_PX = 16


def depth_from_sparse(points_px: np.ndarray, depth_m: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """HxW depth (m) from the nearest of N keypoints (full-res px) with depth, on a coarse grid."""
    from scipy.spatial import cKDTree

    h, w = shape
    gy, gx = np.mgrid[0:h:DEPTH_GRID_PX, 0:w:DEPTH_GRID_PX]
    _, i = cKDTree(np.asarray(points_px, np.float64)).query(np.column_stack([gx.ravel(), gy.ravel()]))
    coarse = np.asarray(depth_m, np.float32)[i].reshape(gx.shape)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_NEAREST)


def _raster(polys: list[np.ndarray], origin: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    if polys:
        cv2.fillPoly(m, [np.round(p - origin).astype(np.int32) for p in polys], 1)
    return m


def classify_regions(current: list[ChangeRegion], previous: list[ChangeRegion]) -> list[ChangeRegion]:
    """``current`` with status "known" where it overlaps a region of ``previous`` (earlier
    inspections of the same site, compared in the reference frame), else "new"."""
    if not previous:
        return [replace(r, status="new") for r in current]
    out = []
    t = KNOWN_TOLERANCE_PX
    kernel = np.ones((2 * t + 1, 2 * t + 1), np.uint8)
    for r in current:
        lo = r.polygon_ref_px.min(axis=0) - 2 * t - 1
        hi = r.polygon_ref_px.max(axis=0) + 2 * t + 1
        cand = [p.polygon_ref_px for p in previous
                if np.all(p.polygon_ref_px.max(axis=0) >= lo) and np.all(p.polygon_ref_px.min(axis=0) <= hi)]
        status = "new"
        for p in cand:
            lo2 = np.minimum(lo, p.min(axis=0) - t - 1)
            hi2 = np.maximum(hi, p.max(axis=0) + t + 1)
            shape = (int(hi2[1] - lo2[1]) + 2, int(hi2[0] - lo2[0]) + 2)
            a = cv2.dilate(_raster([r.polygon_ref_px], lo2, shape), kernel)
            b = cv2.dilate(_raster([p], lo2, shape), kernel)
            inter = int((a & b).sum())
            if inter >= KNOWN_OVERLAP * max(1, min(int(a.sum()), int(b.sum()))):
                status = "known"
                break
        out.append(replace(r, status=status))
    return out
