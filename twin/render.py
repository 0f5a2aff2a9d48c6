"""Vectorised numpy ray caster for twin scenes: photo-like images with exact ground truth.

``Renderer(scene).render(T_world_cam, epoch, seed)`` casts one ray per pixel centre (OpenCV
convention: pixel (u, v) has its centre at integer u, v; lens distortion applied through the
undistorted ray of each pixel), intersects the scene's primitives, shades with bilinear texture
lookup (mip level per primitive), relief (height-map normals), Lambertian + Blinn-Phong specular
from one point light with inverse-square falloff and cast shadows, plus ambient light, then
supersamples the pixels on label edges, adds sensor noise and gamma-encodes.

Ground truth is exact at pixel centres: ``depth`` is the camera-frame Z (m; inf on background),
``labels`` 1..n for planes (scene order), n+1.. for objects, 0 for background, and
``T_world_cam`` the camera pose (X_world = R X_cam + t).
"""
from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from acr.estimation.camera_model import Intrinsics
from acr.estimation.geometry import Pose
from .primitives import INF, PlaneGeom, Primitive, build_primitives
from .scene import Lighting, Scene
from .textures import ALBEDO_SCALE, GRAD_SCALE, MipTexture, build_texture

# Rays start this far (m) in front of the camera centre: nothing is closer than a lens.
NEAR_M = 1e-3
# Shadow rays ignore hits this close to either end (fraction of the segment): avoids the
# receiving surface and a light sitting on a surface shadowing themselves through round-off.
SHADOW_EPS = 1e-4
# Two threads: the machine has 2 cores; numpy and OpenCV release the GIL on large arrays.
RENDER_THREADS = 2
_GAMMA_LUT_BITS = 16
_LOOKUP_COLS = 2048
_SHADOW_TILE_PX = 32
# Exposure at which ``gain`` is specified: the sensor signal scales with exposure_s / this.
REFERENCE_EXPOSURE_S = 0.02


@dataclass(frozen=True)
class Rendering:
    """One rendered frame with its exact ground truth (see the module docstring)."""

    image: np.ndarray          # HxWx3 BGR uint8, or HxW grey when the scene camera is mono
    depth: np.ndarray          # HxW float32 camera-frame Z (m), inf on background
    labels: np.ndarray         # HxW int16
    T_world_cam: Pose
    lighting: Lighting
    changed: bool              # whether the scene's surface changes were applied


def plane_params_cam(scene: Scene, T_world_cam: Pose) -> dict[int, tuple[np.ndarray, float]]:
    """Ground-truth plane of every plane label in the camera frame: label -> (n_cam, d) with
    n_cam . X_cam = d for points X_cam on the plane, n_cam the unit front normal (v x u), d in m."""
    T_cam_world = T_world_cam.inverse()
    out = {}
    for i, p in enumerate(scene.planes):
        n_cam = T_cam_world.R @ p.normal
        out[i + 1] = (n_cam, float(n_cam @ T_cam_world.apply(p.center[None])[0]))
    return out


def _ray_grid(intr: Intrinsics) -> np.ndarray:
    """HxWx3 float32 camera-frame rays (x, y, 1) through every pixel centre, undistorted."""
    w, h = intr.width, intr.height
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xy = _normalized(intr, np.stack([u.ravel(), v.ravel()], axis=1)).reshape(h, w, 2)
    return np.concatenate([xy, np.ones((h, w, 1))], axis=2).astype(np.float32)


def _normalized(intr: Intrinsics, uv: np.ndarray) -> np.ndarray:
    """Nx2 distorted pixels -> Nx2 normalised undistorted coordinates."""
    if not intr.has_distortion:
        K = intr.K
        x = (uv[:, 0] - K[0, 2] - K[0, 1] * (uv[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
        return np.stack([x, (uv[:, 1] - K[1, 2]) / K[1, 1]], axis=1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
    out = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), intr.K, intr.dist, criteria=crit)
    return out.reshape(-1, 2)


def _soa(x: np.ndarray) -> np.ndarray:
    """(N,3) -> (3,N) contiguous; a broadcast constant (a plane's normal) stays (3,1)."""
    if x.ndim == 2 and x.shape[0] > 0 and x.strides[0] == 0:
        return np.ascontiguousarray(x[0][:, None])
    return np.ascontiguousarray(x.T)


def _lookup(src: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear, wrapping lookup of src (HxWxC) at N texel coordinates -> (N, C)."""
    n = mx.size
    # cv2.remap wants maps below SHRT_MAX rows: lay the N lookups out as rows of _LOOKUP_COLS.
    rows = -(-n // _LOOKUP_COLS)
    pad = rows * _LOOKUP_COLS - n
    mxp = np.concatenate([mx, np.zeros(pad, np.float32)]).reshape(rows, _LOOKUP_COLS)
    myp = np.concatenate([my, np.zeros(pad, np.float32)]).reshape(rows, _LOOKUP_COLS)
    out = cv2.remap(src, mxp, myp, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(rows * _LOOKUP_COLS, -1)[:n]


class TextureCache:
    """Built textures keyed by (texture spec, surface size, changes): share one between the
    Renderers of runs over the same scene to build each texture once. Thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._maps: dict[tuple, MipTexture] = {}

    def get(self, spec, surface_m: tuple[float, float], changes: tuple) -> MipTexture:
        key = (spec, tuple(surface_m), changes)
        with self._lock:
            if key not in self._maps:
                self._maps[key] = MipTexture(build_texture(spec, surface_m, list(changes) or None))
            return self._maps[key]


class Renderer:
    """Renders one scene; caches its rays and textures (thread-safe, reusable for many frames).
    ``textures``: a TextureCache shared with other renderers (default: a private one)."""

    def __init__(self, scene: Scene, *, threads: int = RENDER_THREADS, textures: TextureCache | None = None) -> None:
        self.scene = scene
        self.prims: list[Primitive] = build_primitives(scene)
        self.intr = scene.camera.intrinsics
        self.threads = max(1, int(threads))
        self._rays = _ray_grid(self.intr)
        self._textures = textures if textures is not None else TextureCache()
        self._changes = {i: [c for c in scene.changes if c.target == p.name] for i, p in enumerate(self.prims)}
        self._vignette = None
        if scene.camera.vignetting > 0:
            # Smooth radial fall-off (cos^4-like), 1 at the centre, 1 - vignetting at the corners.
            h, w = self.intr.height, self.intr.width
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            r2 = ((xx - self.intr.K[0, 2]) ** 2 + (yy - self.intr.K[1, 2]) ** 2) / np.float32((w / 2) ** 2 + (h / 2) ** 2)
            self._vignette = (1.0 - np.float32(scene.camera.vignetting) * r2)[..., None].astype(np.float32)
        lut_x = np.linspace(0.0, 1.0, 2 ** _GAMMA_LUT_BITS)
        self._gamma_lut = np.round(255.0 * lut_x ** (1.0 / scene.camera.gamma)).astype(np.uint8)

    # -- textures -------------------------------------------------------------------------
    def texture(self, i: int, changed: bool) -> MipTexture:
        p = self.prims[i]
        chg = tuple(self._changes[i]) if changed else ()
        return self._textures.get(p.surface_spec.texture, p.surface_m, chg)

    def build_textures(self) -> None:
        """Build every texture now, plain and with the scene's changes: a device that must answer
        a trigger within a deadline (the emulated rig) must not pay for it at its first frame
        (ci_small: ~6 CPU s; 19 s measured at the first frame on a loaded 2-core machine)."""
        for i in range(len(self.prims)):
            self.texture(i, False)
            if self._changes[i]:
                self.texture(i, True)

    # -- public ---------------------------------------------------------------------------
    def render(self, T_world_cam: Pose, epoch: str | Lighting = "reference", seed: int | None = None,
               *, changed: bool | None = None, exposure_scale: float = 1.0) -> Rendering:
        """Render the camera at T_world_cam (X_world = R X_cam + t) under the epoch's light (or
        a given Lighting). ``changed``: apply the scene's surface changes (default: only in the
        'inspection' epoch). ``seed`` makes the sensor noise reproducible (None: fresh noise).
        ``exposure_scale``: the exposure, as a multiple of the camera's (a bracketed capture)."""
        if isinstance(epoch, Lighting):
            lighting = epoch
            chg = bool(changed)
        else:
            lighting = self.scene.lighting(epoch)
            chg = (epoch == "inspection") if changed is None else bool(changed)
        cam = self.scene.camera
        h, w = self.intr.height, self.intr.width
        for i in range(len(self.prims)):        # build outside the worker threads
            self.texture(i, chg)
        R = T_world_cam.R.astype(np.float32)
        O = T_world_cam.t.astype(np.float64)
        L = lighting.position()
        boxes = [self._screen_box(p, T_world_cam) for p in self.prims]
        bands = np.linspace(0, h, self.threads + 1).astype(int)

        radiance = np.empty((h, w, 3), np.float32)
        depth = np.empty((h, w), np.float32)
        shadow = np.zeros((h, w), bool)          # cast-shadow mask: its edges are supersampled too
        labels = np.empty((h, w), np.int16)

        def band(k: int) -> None:
            r0, r1 = bands[k], bands[k + 1]
            Dw = self._rays[r0:r1] @ R.T
            t, lab = self._trace_rect(O, Dw, r0, boxes)
            radiance[r0:r1] = self._shade(O, Dw.reshape(-1, 3), t.ravel(), lab.ravel(), L, lighting, chg,
                                          1.0 / self.intr.K[0, 0], image_width=w,
                                          shadow_out=shadow[r0:r1].reshape(-1)).reshape(r1 - r0, w, 3)
            depth[r0:r1] = t
            labels[r0:r1] = lab

        self._run(band, self.threads)
        if cam.supersample > 1:
            self._supersample_edges(radiance, labels, shadow, R, O, L, lighting, chg, cam.supersample, boxes)
        image = self._sensor(radiance, seed, exposure_scale)
        return Rendering(image, depth, labels, T_world_cam, lighting, chg)

    # -- internals ------------------------------------------------------------------------
    def _run(self, fn, n: int) -> None:
        if n == 1:
            fn(0)
            return
        with ThreadPoolExecutor(max_workers=n) as ex:
            for f in [ex.submit(fn, k) for k in range(n)]:
                f.result()

    def _screen_box(self, p: Primitive, T_world_cam: Pose) -> tuple[int, int, int, int]:
        """Conservative pixel rectangle (x0, x1, y0, y1) where the primitive can appear."""
        h, w = self.intr.height, self.intr.width
        X = T_world_cam.inverse().apply(p.bound_points())
        if np.any(X[:, 2] < NEAR_M):
            return 0, w, 0, h
        xy = X[:, :2] / X[:, 2:3]
        if self.intr.has_distortion:
            uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.intr.K, self.intr.dist)
            uv = uv.reshape(-1, 2)
            margin = 0.03 * max(w, h)        # distortion bends straight edges outside the corners' hull
        else:
            uv = xy @ self.intr.K[:2, :2].T + self.intr.K[:2, 2]
            margin = 2.0
        x0 = int(max(0, math.floor(uv[:, 0].min() - margin)))
        x1 = int(min(w, math.ceil(uv[:, 0].max() + margin) + 1))
        y0 = int(max(0, math.floor(uv[:, 1].min() - margin)))
        y1 = int(min(h, math.ceil(uv[:, 1].max() + margin) + 1))
        return x0, max(x0, x1), y0, max(y0, y1)

    def _trace_rect(self, O: np.ndarray, Dw: np.ndarray, r0: int, boxes) -> tuple[np.ndarray, np.ndarray]:
        hb, w = Dw.shape[:2]
        tbest = np.full((hb, w), INF, np.float32)
        lab = np.zeros((hb, w), np.int16)
        for i, p in enumerate(self.prims):
            x0, x1, y0, y1 = boxes[i]
            y0, y1 = max(y0 - r0, 0), min(y1 - r0, hb)
            if x1 <= x0 or y1 <= y0:
                continue
            D = Dw[y0:y1, x0:x1].reshape(-1, 3)
            t = p.intersect(O, D, NEAR_M).reshape(y1 - y0, x1 - x0)
            sub_t, sub_l = tbest[y0:y1, x0:x1], lab[y0:y1, x0:x1]
            better = t < sub_t
            sub_t[better] = t[better]
            sub_l[better] = i + 1
        return tbest, lab

    def _trace_flat(self, O: np.ndarray, D: np.ndarray, uv: np.ndarray | None = None,
                    boxes=None) -> tuple[np.ndarray, np.ndarray]:
        """Nearest hit of each ray; with pixel positions ``uv`` only rays inside each
        primitive's screen box are tested."""
        tbest = np.full(D.shape[0], INF, np.float32)
        lab = np.zeros(D.shape[0], np.int16)
        for i, p in enumerate(self.prims):
            if uv is None:
                sel = slice(None)
            else:
                x0, x1, y0, y1 = boxes[i]
                sel = np.nonzero((uv[:, 0] >= x0 - 1) & (uv[:, 0] <= x1) & (uv[:, 1] >= y0 - 1) & (uv[:, 1] <= y1))[0]
                if sel.size == 0:
                    continue
            t = p.intersect(O, D[sel], NEAR_M)
            cur = tbest[sel]
            better = t < cur
            cur[better] = t[better]
            tbest[sel] = cur
            lb = lab[sel]
            lb[better] = i + 1
            lab[sel] = lb
        return tbest, lab

    def _shade(self, O, D, t, lab, L, lighting: Lighting, changed: bool, px_m_per_m: float,
               image_width: int | None = None, shadow_out: np.ndarray | None = None) -> np.ndarray:
        """Linear radiance (N,3) of rays D (N,3) from O hitting primitive lab-1 at depth t.
        ``image_width``: the rays are a raster image of that width (enables tiled shadow culling)."""
        out = np.empty((D.shape[0], 3), np.float32)
        out[:] = np.asarray(self.scene.background, np.float32)
        Lf = L.astype(np.float32)
        Of = O.astype(np.float32)
        color = np.asarray(lighting.color, np.float32)
        for i, p in enumerate(self.prims):
            idx = np.nonzero(lab == i + 1)[0]
            if idx.size == 0:
                continue
            Di = D[idx]
            P = Of + t[idx, None] * Di
            n, es, et, s, tt = p.surface(P)
            sf = p.surface_spec
            # Structure of arrays from here: (3, n) rows are contiguous.
            PT, nT, DT = np.ascontiguousarray(P.T), _soa(n), np.ascontiguousarray(Di.T)
            dlen = np.sqrt(DT[0] * DT[0] + DT[1] * DT[1] + DT[2] * DT[2])
            ndot = nT[0] * DT[0] + nT[1] * DT[1] + nT[2] * DT[2]
            # Mip level per pixel from its footprint on the surface (m): depth / fx, stretched by
            # obliquity; one lookup per level present (usually one or two per primitive).
            mip = self.texture(i, changed)
            cos_v = np.maximum(np.abs(ndot) / dlen, np.float32(0.2))
            fp = t[idx] * np.float32(px_m_per_m / mip.texel_m) / np.sqrt(cos_v)
            lvl = np.clip(np.floor(np.log2(np.maximum(fp, np.float32(1e-6)))), 0, 15).astype(np.int8)
            col = np.empty((idx.size, 3), np.float32)
            g = np.empty((idx.size, 2), np.float32) if sf.relief > 0 else None
            levels = np.flatnonzero(np.bincount(lvl))
            for lv in levels:
                sel = slice(None) if levels.size == 1 else np.flatnonzero(lvl == lv)
                A, G, texel = mip.level(int(lv))
                mx = np.mod(s[sel] / texel - 0.5, A.shape[1]).astype(np.float32)
                my = np.mod(tt[sel] / texel - 0.5, A.shape[0]).astype(np.float32)
                col[sel] = _lookup(A, mx, my)
                if g is not None:
                    g[sel] = _lookup(G, mx, my)
            col *= np.float32(1.0 / ALBEDO_SCALE)
            # Two-sided planes: shade the side the camera sees.
            flip = np.where(ndot > 0, np.float32(-1.0), np.float32(1.0))
            if sf.relief > 0:
                g *= np.float32(sf.relief / GRAD_SCALE)
                esT, etT = _soa(es), _soa(et)
                g0, g1 = np.ascontiguousarray(g[:, 0]), np.ascontiguousarray(g[:, 1])
                npT = nT - g0 * esT - g1 * etT
                npT *= flip / np.sqrt(npT[0] * npT[0] + npT[1] * npT[1] + npT[2] * npT[2])
            else:
                npT = nT * flip
            LT = Lf[:, None] - PT
            dist2 = LT[0] * LT[0] + LT[1] * LT[1] + LT[2] * LT[2]
            LT /= np.sqrt(dist2)
            cos_l = npT[0] * LT[0] + npT[1] * LT[1] + npT[2] * LT[2]
            front = (nT[0] * LT[0] + nT[1] * LT[1] + nT[2] * LT[2]) * flip > 0
            lit = front & (cos_l > 0)
            E = np.float32(lighting.power) / dist2
            E *= lit
            cand = np.nonzero(lit)[0]
            if cand.size:
                pix = None if image_width is None else idx[cand]
                vis = self._visibility(P[cand], i, L, pix, image_width)
                E[cand] *= vis
                if shadow_out is not None:
                    shadow_out[idx[cand[vis == 0]]] = True
            diff = np.maximum(cos_l, 0.0) * E + np.float32(lighting.ambient)
            rad = col * (diff * np.float32(sf.albedo))[:, None]
            if sf.specular > 0:
                HT = LT - DT / dlen
                hn = np.sqrt(HT[0] * HT[0] + HT[1] * HT[1] + HT[2] * HT[2])
                ch = np.maximum((npT[0] * HT[0] + npT[1] * HT[1] + npT[2] * HT[2]) / np.maximum(hn, 1e-12), 0.0)
                rad += (np.float32(sf.specular) * ch ** np.float32(sf.shininess) * E)[:, None]
            out[idx] = rad * color
        return out

    def _visibility(self, P: np.ndarray, recv: int, L: np.ndarray, pix: np.ndarray | None = None,
                    width: int | None = None) -> np.ndarray:
        """1 where the segment P -> L (world, (N,3)) is free, 0 where another primitive blocks it.
        The receiving primitive ``recv`` is skipped: convex primitives cannot shadow themselves
        where the light faces the surface (the cosine already handles the rest)."""
        vis = np.ones(P.shape[0], np.float32)
        Lf = L.astype(np.float32)
        # One light-centred frame for all occluders: each receiver's direction from the light as
        # (a, b) = (x/z, y/z); an occluder can block it only inside its projected bounding box.
        zax = np.mean([p.bound_points().mean(axis=0) for p in self.prims], axis=0) - L
        zax /= np.linalg.norm(zax)
        xax = np.cross(zax, [0.0, 1.0, 0.0] if abs(zax[1]) < 0.9 else [1.0, 0.0, 0.0])
        xax /= np.linalg.norm(xax)
        F = np.stack([xax, np.cross(zax, xax), zax]).astype(np.float32)
        Ef = F @ (P - Lf).T
        ez = Ef[2]
        front = ez > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            ea, eb = Ef[0] / ez, Ef[1] / ez
        tiles = self._tile_boxes(pix, width, ea, eb, front) if pix is not None else None
        for j, p in enumerate(self.prims):
            if j == recv:
                continue
            B = (p.bound_points() - L) @ F.T.astype(np.float64)
            boxed = bool(np.all(B[:, 2] > 1e-6))
            if boxed:
                ba, bb = B[:, 0] / B[:, 2], B[:, 1] / B[:, 2]
                a0, a1, b0, b1 = ba.min(), ba.max(), bb.min(), bb.max()
            if boxed and tiles is not None:
                # Coarse: only receivers in image tiles whose light-space box meets the occluder's.
                order, counts, tmin_a, tmax_a, tmin_b, tmax_b = tiles
                hit_t = (tmax_a >= a0) & (tmin_a <= a1) & (tmax_b >= b0) & (tmin_b <= b1)
                if not hit_t.any():
                    continue
                sub = order[np.repeat(hit_t, counts)]
            else:
                sub = np.arange(P.shape[0])
            keep = vis[sub] > 0
            if boxed:
                keep &= front[sub] & (ea[sub] >= a0) & (ea[sub] <= a1) & (eb[sub] >= b0) & (eb[sub] <= b1)
            sub = sub[keep]
            if isinstance(p, PlaneGeom) and sub.size:
                # The segment crosses the plane only if P and L lie on opposite sides of it.
                sl = float(p.n @ (L - p.c))
                sub = sub[(P[sub] @ p.n.astype(np.float32) - np.float32(p.n @ p.c)) * np.float32(sl) < 0]
            if sub.size == 0:
                continue
            Ps = P[sub]
            tau = p.intersect(Ps, Lf - Ps, SHADOW_EPS)
            vis[sub[tau < 1.0 - SHADOW_EPS]] = 0.0
        return vis

    @staticmethod
    def _tile_boxes(pix: np.ndarray, width: int, ea: np.ndarray, eb: np.ndarray, front: np.ndarray):
        """Group receivers by TILE_PX image tiles: (order, counts, min/max of ea and eb per tile)."""
        ntx = -(-width // _SHADOW_TILE_PX)
        tid = ((pix // width) // _SHADOW_TILE_PX) * ntx + (pix % width) // _SHADOW_TILE_PX
        order = np.argsort(tid, kind="stable")
        ts = tid[order]
        starts = np.flatnonzero(np.concatenate([[True], ts[1:] != ts[:-1]]))
        counts = np.diff(np.concatenate([starts, [ts.size]]))
        fa = front[order]
        a, b = ea[order], eb[order]
        big = np.float32(np.inf)
        tmin_a = np.minimum.reduceat(np.where(fa, a, big), starts)
        tmax_a = np.maximum.reduceat(np.where(fa, a, -big), starts)
        tmin_b = np.minimum.reduceat(np.where(fa, b, big), starts)
        tmax_b = np.maximum.reduceat(np.where(fa, b, -big), starts)
        return order, counts, tmin_a, tmax_a, tmin_b, tmax_b

    def _supersample_edges(self, radiance, labels, shadow, R, O, L, lighting, chg, k: int, boxes) -> None:
        """Replace the radiance of pixels on label or cast-shadow edges by the mean of k x k
        sub-pixel rays."""
        edge = np.zeros(labels.shape, bool)
        for m in (labels, shadow):
            dx = m[:, 1:] != m[:, :-1]
            dy = m[1:, :] != m[:-1, :]
            edge[:, 1:] |= dx
            edge[:, :-1] |= dx
            edge[1:, :] |= dy
            edge[:-1, :] |= dy
        ys, xs = np.nonzero(edge)
        if ys.size == 0:
            return
        off = (np.arange(k) + 0.5) / k - 0.5
        ox, oy = np.meshgrid(off, off)
        parts = np.array_split(np.arange(ys.size), self.threads)
        results: list[np.ndarray | None] = [None] * len(parts)

        def job(q: int) -> None:
            sel = parts[q]
            uv = np.stack([(xs[sel][:, None] + ox.ravel()[None, :]).ravel(),
                           (ys[sel][:, None] + oy.ravel()[None, :]).ravel()], axis=1)
            xy = _normalized(self.intr, uv)
            Dc = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1).astype(np.float32)
            Dw = Dc @ R.T
            t, lb = self._trace_flat(O, Dw, uv, boxes)
            rad = self._shade(O, Dw, t, lb, L, lighting, chg, 1.0 / (self.intr.K[0, 0] * k))
            results[q] = rad.reshape(sel.size, k * k, 3).mean(axis=1)

        self._run(job, len(parts))
        radiance[ys, xs] = np.concatenate([r for r in results if r is not None], axis=0)

    def _sensor(self, radiance: np.ndarray, seed: int | None, exposure_scale: float = 1.0) -> np.ndarray:
        cam = self.scene.camera
        if cam.blur_px > 0:
            radiance = cv2.GaussianBlur(radiance, (0, 0), cam.blur_px)
        v = radiance * np.float32(cam.gain * cam.exposure_s * exposure_scale / REFERENCE_EXPOSURE_S)
        if self._vignette is not None:
            v *= self._vignette
        if cam.read_noise > 0 or cam.shot_noise > 0:
            rng = np.random.default_rng(seed)
            std = np.sqrt(np.float32(cam.read_noise ** 2) + np.float32(cam.shot_noise ** 2) * np.maximum(v, 0))
            v = v + std * rng.standard_normal(v.shape, dtype=np.float32)
        q = (np.clip(v, 0.0, 1.0) * np.float32(2 ** _GAMMA_LUT_BITS - 1) + 0.5).astype(np.uint16)
        rgb = self._gamma_lut[q]
        bgr = np.ascontiguousarray(rgb[..., ::-1])
        if not cam.color:
            return cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        return bgr
