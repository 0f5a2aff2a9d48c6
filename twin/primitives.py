"""Ray intersection and surface parametrisation of the twin's primitives, vectorised over rays.

All in the world frame (metres). Rays are X = O + tau * D with O (3,) or (N,3) and D (N,3), not
necessarily unit length; ``intersect`` returns the smallest tau > ``tau_min`` (inf on a miss).
``surface`` returns, at hit points P, the geometric front normal, two unit tangents along the
texture's column and row directions, and the texture coordinates in metres of surface.
"""
from __future__ import annotations

import math

import numpy as np

from .scene import BoxSpec, CylinderSpec, PlaneSpec, SphereSpec, Surface

INF = np.float32(np.inf)


def _rowdot(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", A, B)


def _perp_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    h = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(a, h)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


class Primitive:
    """Base of the intersectable shapes (all convex, except planes, which are two-sided)."""

    surface_spec: Surface
    name: str
    surface_m: tuple[float, float]   # extent of the texture domain (columns x rows), metres

    def bound_points(self) -> np.ndarray:
        raise NotImplementedError

    def intersect(self, O: np.ndarray, D: np.ndarray, tau_min: float) -> np.ndarray:
        raise NotImplementedError

    def surface(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        raise NotImplementedError


class PlaneGeom(Primitive):
    def __init__(self, p: PlaneSpec) -> None:
        self.name, self.surface_spec = p.name, p.surface
        self.c = p.center
        self.lu, self.lv = float(np.linalg.norm(p.u)), float(np.linalg.norm(p.v))
        self.eu, self.ev = p.u / self.lu, p.v / self.lv
        self.n = p.normal
        self._corners = p.corners()
        # Oblique (parallelogram) planes: coordinates along u and v via the dual basis.
        G = np.array([[self.eu @ self.eu, self.eu @ self.ev], [self.ev @ self.eu, self.ev @ self.ev]])
        self._Ginv = np.linalg.inv(G)
        self._oblique = abs(float(self.eu @ self.ev)) > 1e-9
        self._M = np.stack([self.n, self.eu, self.ev])          # rows
        self._M32 = self._M.astype(np.float32)
        self.surface_m = (self.lu, self.lv)

    def bound_points(self) -> np.ndarray:
        return self._corners

    def _coords(self, P_minus_c_u: np.ndarray, P_minus_c_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        g = self._Ginv.astype(np.float32)
        return g[0, 0] * P_minus_c_u + g[0, 1] * P_minus_c_v, g[1, 0] * P_minus_c_u + g[1, 1] * P_minus_c_v

    def intersect(self, O: np.ndarray, D: np.ndarray, tau_min: float) -> np.ndarray:
        # Structure of arrays: (3, N) products are contiguous rows (much faster than columns).
        Dm = self._M32 @ D.T
        if O.ndim == 1:
            on, ou, ov = (self._M @ (O - self.c)).astype(np.float32)
        else:
            Om = self._M32 @ (O - self.c.astype(np.float32)).T
            on, ou, ov = Om[0], Om[1], Om[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            tau = -on / Dm[0]
        pu = Dm[1]
        pu *= tau
        pu += ou
        pv = Dm[2]
        pv *= tau
        pv += ov
        if self._oblique:
            pu, pv = self._coords(pu, pv)
        ok = tau > tau_min
        ok &= np.abs(pu) <= np.float32(self.lu / 2)
        ok &= np.abs(pv) <= np.float32(self.lv / 2)
        tau[~ok] = INF
        return tau

    def surface(self, P):
        d = P - self.c.astype(np.float32)
        a, b = self._coords(d @ self.eu.astype(np.float32), d @ self.ev.astype(np.float32))
        N = P.shape[0]
        n = np.broadcast_to(self.n.astype(np.float32), (N, 3))
        return n, np.broadcast_to(self.eu.astype(np.float32), (N, 3)), \
            np.broadcast_to(self.ev.astype(np.float32), (N, 3)), a + self.lu / 2, b + self.lv / 2


class SphereGeom(Primitive):
    def __init__(self, s: SphereSpec, up: np.ndarray) -> None:
        self.name, self.surface_spec = s.name, s.surface
        self.c, self.r = s.center, s.radius
        self.pole = up / np.linalg.norm(up)             # the 'up' direction of the globe
        self.e1, self.e2 = _perp_basis(self.pole)
        self.surface_m = (2 * math.pi * self.r, math.pi * self.r)

    def bound_points(self) -> np.ndarray:
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        return self.c + self.r * s

    def intersect(self, O, D, tau_min):
        oc = (O - self.c).astype(np.float32)
        a = _rowdot(D, D)
        b = _rowdot(D, oc) if oc.ndim == 2 else D @ oc
        cc = (_rowdot(oc, oc) if oc.ndim == 2 else np.float32(oc @ oc)) - np.float32(self.r ** 2)
        disc = b * b - a * cc
        sq = np.sqrt(np.maximum(disc, 0))
        t0 = (-b - sq) / a
        t1 = (-b + sq) / a
        tau = np.where(t0 > tau_min, t0, t1)
        return np.where((disc >= 0) & (tau > tau_min), tau, INF).astype(np.float32)

    def surface(self, P):
        q = (P - self.c.astype(np.float32)) / np.float32(self.r)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        up = q @ self.pole.astype(np.float32)
        lon = np.arctan2(q @ self.e2.astype(np.float32), q @ self.e1.astype(np.float32))
        lat = np.arcsin(np.clip(up, -1, 1))
        es = np.cross(self.pole.astype(np.float32)[None, :], q)
        nes = np.linalg.norm(es, axis=1, keepdims=True)
        es = np.where(nes > 1e-6, es / np.maximum(nes, 1e-12), self.e2.astype(np.float32))
        et = np.cross(es, q)                       # towards the 'down' pole: rows increase
        return q, es, et, (lon + math.pi) * self.r, (math.pi / 2 - lat) * self.r


class CylinderGeom(Primitive):
    def __init__(self, c: CylinderSpec) -> None:
        self.name, self.surface_spec = c.name, c.surface
        self.b, self.a, self.h, self.r = c.base, c.axis, c.height, c.radius
        self.e1, self.e2 = _perp_basis(self.a)
        self.surface_m = (2 * math.pi * self.r, self.h + 4 * self.r)

    def bound_points(self) -> np.ndarray:
        pts = []
        for z in (0.0, self.h):
            for s1 in (-1, 1):
                for s2 in (-1, 1):
                    pts.append(self.b + z * self.a + self.r * (s1 * self.e1 + s2 * self.e2))
        return np.array(pts)

    def intersect(self, O, D, tau_min):
        a = self.a.astype(np.float32)
        oc = (O - self.b).astype(np.float32)
        da = D @ a
        oa = oc @ a
        oc_p = oc - (oa[:, None] * a if oc.ndim == 2 else oa * a)
        A = _rowdot(D, D) - da * da
        B = _rowdot(D, oc_p) if oc.ndim == 2 else D @ oc_p
        C = (_rowdot(oc_p, oc_p) if oc.ndim == 2 else np.float32(oc_p @ oc_p)) - np.float32(self.r ** 2)
        disc = B * B - A * C
        sq = np.sqrt(np.maximum(disc, 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            best = np.full(D.shape[0], INF, np.float32)
            for t in ((-B - sq) / A, (-B + sq) / A):
                z = oa + t * da
                ok = (disc >= 0) & (t > tau_min) & (z >= 0) & (z <= self.h) & (t < best)
                best = np.where(ok, t, best)
            for zc in (0.0, self.h):
                t = (np.float32(zc) - oa) / da
                # Radial distance^2 at the cap plane is A t^2 + 2 B t + C + r^2 (the side quadratic).
                ok = (t > tau_min) & ((A * t + 2 * B) * t + C <= 0) & (t < best)
                best = np.where(ok, t, best)
        return best.astype(np.float32)

    def surface(self, P):
        a = self.a.astype(np.float32)
        q = P - self.b.astype(np.float32)
        z = q @ a
        rad = q - z[:, None] * a
        rn = np.linalg.norm(rad, axis=1)
        cap_tol = 1e-4 * max(self.h, self.r)
        on_bottom = (z < cap_tol) & (rn < self.r * (1 - 1e-4))
        on_top = (z > self.h - cap_tol) & (rn < self.r * (1 - 1e-4))
        side_n = rad / np.maximum(rn, 1e-12)[:, None]
        ang = np.arctan2(rad @ self.e2.astype(np.float32), rad @ self.e1.astype(np.float32))
        es = np.cross(a[None, :], side_n)
        et = np.broadcast_to(-a, es.shape).copy()
        s = (ang + math.pi) * self.r
        t = self.h - z + 2 * self.r
        cap = on_bottom | on_top
        n = side_n.copy()
        n[on_bottom] = -a
        n[on_top] = a
        es[cap] = self.e1.astype(np.float32)
        et[cap] = self.e2.astype(np.float32)
        s[cap] = (rad[cap] @ self.e1.astype(np.float32)) + self.r
        t[cap] = (rad[cap] @ self.e2.astype(np.float32)) + self.r
        return n, es, et, s, t


class BoxGeom(Primitive):
    def __init__(self, b: BoxSpec) -> None:
        self.name, self.surface_spec = b.name, b.surface
        self.T = b.T_world_box
        self.half = b.size / 2.0
        sx, sy, sz = b.size
        self.surface_m = (2 * (sx + sy + sz), float(max(sx, sy, sz)))
        # Column offset of each face in the texture domain so the faces do not repeat.
        self._face_off = np.array([0.0, sx, sx + sy, 2 * sx + sy, sx + 2 * sy + sz, 2 * sx + 2 * sy + sz])

    def bound_points(self) -> np.ndarray:
        s = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        return self.T.apply(s * self.half)

    def intersect(self, O, D, tau_min):
        R = self.T.R.astype(np.float32)
        Db = D @ R                              # rows: R^T d
        Ob = ((O - self.T.t) @ self.T.R).astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / Db
            h = self.half.astype(np.float32)
            t1 = (-h - Ob) * inv
            t2 = (h - Ob) * inv
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        tau = np.where(tmin > tau_min, tmin, tmax)
        ok = (tmax >= tmin) & (tau > tau_min)
        return np.where(ok, tau, INF).astype(np.float32)

    def surface(self, P):
        pb = ((P - self.T.t.astype(np.float32)) @ self.T.R.astype(np.float32))
        rel = np.abs(pb) / self.half.astype(np.float32)
        ax = np.argmax(rel, axis=1)
        sign = np.sign(pb[np.arange(len(ax)), ax])
        face = ax * 2 + (sign > 0)
        R = self.T.R.astype(np.float32)
        n = R.T[ax] * sign[:, None]
        j = (ax + 1) % 3
        k = (ax + 2) % 3
        es = R.T[j]
        et = R.T[k]
        idx = np.arange(len(ax))
        s = pb[idx, j] + self.half[j].astype(np.float32) + self._face_off[face].astype(np.float32)
        t = pb[idx, k] + self.half[k].astype(np.float32)
        return n, es, et, s, t


def build_primitives(scene) -> list[Primitive]:
    up = scene.lights["reference"].up
    prims: list[Primitive] = [PlaneGeom(p) for p in scene.planes]
    for o in scene.objects:
        if isinstance(o, SphereSpec):
            prims.append(SphereGeom(o, up))
        elif isinstance(o, CylinderSpec):
            prims.append(CylinderGeom(o))
        else:
            prims.append(BoxGeom(o))
    return prims
