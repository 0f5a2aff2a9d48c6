"""Surface textures for the twin: procedural (deterministic from a seed) or images, plus changes.

A texture is a reflectance map (HxWx3 float32, linear RGB in [0, 1]) and a height map (HxW
float32, metres; positive towards the viewer) that the renderer turns into a normal perturbation
(relief: shading changes with the light while the geometry stays planar). Texture coordinates:
column = distance along the surface's first axis, row = along its second, ``texel_m`` per texel.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from acr.estimation.errors import InputError
from acr.fileio.limits import read_image

from .scene import MAX_TEXTURE_PX, ChangeSpec, TextureSpec

# Palette of mural pigments (linear RGB): lime plaster, red ochre, yellow ochre, malachite,
# azurite, carbon black, cinnabar, earth brown.
_MURAL_PALETTE = np.array([
    [0.78, 0.72, 0.60], [0.55, 0.16, 0.08], [0.70, 0.50, 0.16], [0.16, 0.40, 0.26],
    [0.12, 0.22, 0.50], [0.05, 0.05, 0.05], [0.70, 0.10, 0.07], [0.35, 0.22, 0.12]], dtype=np.float32)
_PLASTER = np.array([0.74, 0.69, 0.60], dtype=np.float32)


@dataclass(frozen=True)
class TextureMaps:
    """Reflectance (HxWx3 linear RGB) and gradient of the height map (HxWx2: dh/dcol, dh/drow in
    metres per metre of surface) at ``texel_m`` per texel, tiled every ``tile_m`` metres."""

    albedo: np.ndarray
    grad: np.ndarray
    texel_m: float
    tile_m: tuple[float, float]


def fbm(shape: tuple[int, int], rng: np.random.Generator, cells: float, octaves: int = 5,
        persistence: float = 0.55) -> np.ndarray:
    """Multi-octave value noise in about [-1, 1]: random grids upsampled bicubically."""
    h, w = shape
    out = np.zeros(shape, np.float32)
    amp, total = 1.0, 0.0
    c = cells
    for _ in range(octaves):
        gh, gw = max(2, int(math.ceil(h / max(h, w) * c)) + 1), max(2, int(math.ceil(w / max(h, w) * c)) + 1)
        g = rng.standard_normal((gh, gw)).astype(np.float32)
        out += amp * cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= persistence
        c *= 2.0
    return out / (total * 1.0)


def _cracks(shape: tuple[int, int], rng: np.random.Generator, n: int, texel_m: float) -> np.ndarray:
    """Mask (0..1) of thin branching cracks: random walks with slowly turning direction."""
    h, w = shape
    m = np.zeros(shape, np.uint8)
    step = max(2, int(0.01 / texel_m))
    for _ in range(n):
        x, y = rng.uniform(0, w), rng.uniform(0, h)
        ang = rng.uniform(0, 2 * math.pi)
        for _ in range(int(rng.integers(20, 80))):
            ang += rng.normal(0, 0.35)
            nx, ny = x + step * math.cos(ang), y + step * math.sin(ang)
            cv2.line(m, (int(x), int(y)), (int(nx), int(ny)), 255, 1, cv2.LINE_AA)
            if rng.random() < 0.05:      # a branch
                ang += rng.choice([-1.0, 1.0]) * 0.8
            x, y = nx, ny
    return m.astype(np.float32) / 255.0


def _blocks(shape: tuple[int, int], texel_m: float, block_m: tuple[float, float], joint_m: float,
            rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Running-bond block pattern: (joint mask 0..1, per-block random value in [0, 1])."""
    h, w = shape
    bw, bh = block_m[0] / texel_m, block_m[1] / texel_m
    rows = np.arange(h, dtype=np.float32)[:, None]
    cols = np.arange(w, dtype=np.float32)[None, :]
    r_idx = np.floor(rows / bh)
    shifted = cols + (r_idx % 2) * bw * 0.5
    c_idx = np.floor(shifted / bw)
    fy = rows - r_idx * bh
    fx = shifted - c_idx * bw
    j = joint_m / texel_m
    d = np.minimum(np.minimum(fx, bw - fx), np.minimum(fy, bh - fy))
    joint = np.clip(1.0 - (d - 0.5 * j) / 1.5, 0.0, 1.0)
    key = (r_idx.astype(np.int64) * 7919 + c_idx.astype(np.int64) * 104729) % 1000003
    lut = rng.random(1000003).astype(np.float32)
    return joint.astype(np.float32), lut[key]


def _mural(shape: tuple[int, int], texel_m: float, rng: np.random.Generator, cells: float,
           grain: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A painted wall: warm plaster with stains, painted figures (isolated blobs of flat pigment
    with dark outlines and brush details), ornamental borders, flaking and cracks."""
    h, w = shape
    n = fbm(shape, rng, cells)
    stain = fbm(shape, rng, cells * 0.5, octaves=3)
    col = _PLASTER[None, None, :] * (1.0 + 0.10 * n[..., None] + 0.06 * grain[..., None])
    col = col * (1.0 - 0.12 * np.clip(stain, 0, None)[..., None] * np.array([0.6, 0.9, 1.3], np.float32))
    outline = np.zeros(shape, np.float32)
    pigments = _MURAL_PALETTE[[1, 2, 3, 4, 6, 7]]
    pmod = (1.0 + 0.12 * fbm(shape, rng, cells * 6, 2)).ravel()
    colf, outf = col.reshape(-1, 3), outline.ravel()
    # Figures: thresholded smooth noise gives isolated shapes; each layer one pigment. Only the
    # ~10% of texels near or above the threshold are touched (speed).
    for k in range(5):
        f = fbm(shape, rng, cells * rng.uniform(1.0, 2.0), octaves=4).ravel()
        thr = rng.uniform(0.50, 0.65)          # ~10% cover per layer (fbm std ~0.5)
        fi = np.flatnonzero(f > thr - 0.012)
        fv = f[fi]
        cover = np.clip((fv - thr) / 0.01, 0.0, 1.0)[:, None]
        band = np.clip(1.0 - np.abs(fv - thr) / 0.012, 0.0, 1.0)
        pig = pigments[rng.integers(len(pigments))][None, :] * pmod[fi][:, None]
        colf[fi] = colf[fi] * (1 - cover) + pig * cover
        outf[fi] = np.maximum(outf[fi], band)
    # Brush details inside the figures: short dark strokes and dots.
    detail = np.zeros(shape, np.uint8)
    for _ in range(int(h * w * texel_m * texel_m * 250)):
        cx, cy = int(rng.uniform(0, w)), int(rng.uniform(0, h))
        ax = int(rng.uniform(0.004, 0.02) / texel_m) + 1
        cv2.ellipse(detail, (cx, cy), (ax, max(1, ax // 3)), float(rng.uniform(0, 180)), 0.0,
                    float(rng.uniform(90, 360)), 255, max(1, int(0.002 / texel_m)), cv2.LINE_AA)
    np.maximum(outline, detail.astype(np.float32) / 255.0, out=outline)
    oi = np.flatnonzero(outf > 0)
    ov = outf[oi][:, None]
    colf[oi] = colf[oi] * (1 - 0.8 * ov) + _MURAL_PALETTE[5][None, :] * 0.8 * ov
    # Ornamental borders along the top and bottom: a red band with a repeated rosette motif.
    bh = max(4, int(0.09 / texel_m))
    orn = np.zeros(shape, np.uint8)
    band_mask = np.zeros(shape, np.float32)
    step = max(6, int(0.12 / texel_m))
    for y0 in (int(0.03 / texel_m), h - int(0.03 / texel_m) - bh):
        if y0 < 0 or y0 + bh > h:
            continue
        band_mask[y0:y0 + bh] = 1.0
        yc = y0 + bh // 2
        for x in range(step // 2, w, step):
            r = bh // 3
            cv2.circle(orn, (x, yc), r, 255, max(1, r // 5), cv2.LINE_AA)
            pts = np.array([[x - step // 2, yc], [x, yc - r], [x + step // 2, yc], [x, yc + r]], np.int32)
            cv2.polylines(orn, [pts], True, 160, max(1, r // 6), cv2.LINE_AA)
            cv2.circle(orn, (x, yc), max(1, r // 3), 220, -1, cv2.LINE_AA)
    o = orn.astype(np.float32)[..., None] / 255.0
    red = _MURAL_PALETTE[1][None, None, :] * (1.0 + 0.1 * grain[..., None])
    ochre = _MURAL_PALETTE[2][None, None, :]
    rows = np.flatnonzero(band_mask[:, 0] > 0)
    col[rows] = red[rows] * (1 - o[rows]) + ochre * o[rows]
    crack = _cracks(shape, rng, max(3, int(max(h, w) * texel_m * 6)), texel_m)
    # Flaked paint: plaster shows through where a noise field is high.
    flake = np.clip((fbm(shape, rng, cells * 3) - 0.45) / 0.05, 0.0, 1.0)
    fi = np.flatnonzero(flake > 0)
    fl = flake.ravel()[fi][:, None]
    colf = col.reshape(-1, 3)
    colf[fi] = colf[fi] * (1 - fl) + _PLASTER[None, :] * (0.9 + 0.1 * grain.ravel()[fi][:, None]) * fl
    alb = col * (1 - 0.7 * crack[..., None])
    height = (0.0008 * n + 0.0003 * grain - 0.0012 * crack - 0.0004 * flake + 0.0002 * outline
              + 0.0003 * o[..., 0])
    return alb, height


def _procedural(name: str, shape: tuple[int, int], texel_m: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(albedo HxWx3, height HxW metres) of a named procedural texture."""
    rng = np.random.default_rng(seed)
    h, w = shape
    size_m = max(h, w) * texel_m
    cells = max(4.0, size_m / 0.25)            # coarsest noise features ~25 cm
    grain = fbm(shape, rng, cells * 8, octaves=3)
    if name == "plaster":
        n = fbm(shape, rng, cells)
        alb = _PLASTER[None, None, :] * (1.0 + 0.12 * n[..., None] + 0.05 * grain[..., None])
        height = 0.0006 * n + 0.0002 * grain
    elif name in ("stone", "brick"):
        block = (0.40, 0.25) if name == "stone" else (0.22, 0.07)
        joint, val = _blocks(shape, texel_m, block, 0.012 if name == "stone" else 0.010, rng)
        n = fbm(shape, rng, cells * 2)
        base = np.array([0.52, 0.47, 0.40] if name == "stone" else [0.50, 0.22, 0.13], np.float32)
        mortar = np.array([0.62, 0.60, 0.55], np.float32)
        col = base[None, None, :] * (0.75 + 0.5 * val[..., None]) * (1.0 + 0.18 * n[..., None] + 0.12 * grain[..., None])
        alb = col * (1 - joint[..., None]) + mortar[None, None, :] * joint[..., None] * (1 + 0.1 * grain[..., None])
        height = -0.006 * joint + 0.0015 * n + 0.0004 * grain
    elif name == "wood":
        n = fbm(shape, rng, cells)
        rows = np.arange(h, dtype=np.float32)[:, None] * texel_m
        rings = np.sin(2 * math.pi * (rows / 0.012 + 3.0 * n)) * 0.5 + 0.5
        base = np.array([0.42, 0.26, 0.13], np.float32)
        alb = base[None, None, :] * (0.7 + 0.45 * rings[..., None] + 0.08 * grain[..., None])
        height = 0.0003 * rings + 0.0002 * grain
    elif name == "checker":
        sq = max(1, int(round(0.05 / texel_m)))
        ii = (np.arange(h)[:, None] // sq + np.arange(w)[None, :] // sq) % 2
        alb = np.where(ii[..., None] == 1, np.float32(0.8), np.float32(0.2)) * np.ones(3, np.float32)
        height = np.zeros(shape, np.float32)
    elif name == "mural":
        alb, height = _mural(shape, texel_m, rng, cells, grain)
    else:
        raise ValueError(f"unknown procedural texture {name!r}")
    return np.clip(alb, 0.0, 1.0).astype(np.float32), height.astype(np.float32)


def _image(spec: TextureSpec, surface_m: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, float]:
    """(albedo, height, texel_m) from an image file; height follows local luminance (darker = deeper)."""
    try:
        img = read_image(spec.path, cv2.IMREAD_COLOR)
    except InputError as exc:
        from .scene import SceneError
        raise SceneError(f"texture image {exc}") from None
    tile = spec.tile_m or surface_m
    texel = tile[0] / img.shape[1]
    alb = (img[..., ::-1].astype(np.float32) / 255.0) ** 2.2           # sRGB-ish -> linear
    lum = cv2.GaussianBlur(alb.mean(axis=2), (0, 0), 1.5)
    height = (lum - cv2.GaussianBlur(lum, (0, 0), 25.0)) * 0.004
    # The image's aspect wins: rows span tile[0] * h / w (the tile height is implied).
    return alb, height.astype(np.float32), texel


def apply_changes(alb: np.ndarray, height: np.ndarray, texel_m: float, changes: list[ChangeSpec]) -> None:
    """Paint fine-grained changes into the maps in place (inspection epoch)."""
    for ch in changes:
        rng = np.random.default_rng(ch.seed)
        cx, cy = ch.center_m[0] / texel_m, ch.center_m[1] / texel_m
        rx, ry = ch.size_m[0] / texel_m / 2, ch.size_m[1] / texel_m / 2
        x0, x1 = int(max(0, cx - rx - 2)), int(min(alb.shape[1], cx + rx + 3))
        y0, y1 = int(max(0, cy - ry - 2)), int(min(alb.shape[0], cy + ry + 3))
        if x1 <= x0 or y1 <= y0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        r = ((xx - cx) / max(rx, 1)) ** 2 + ((yy - cy) / max(ry, 1)) ** 2
        edge = fbm((y1 - y0, x1 - x0), rng, 6, octaves=3)
        mask = np.clip((1.0 + 0.25 * edge - r) / 0.05, 0.0, 1.0)[..., None]
        sub = alb[y0:y1, x0:x1]
        if ch.kind == "remove":
            bare = _PLASTER[None, None, :] * (0.95 + 0.1 * fbm(mask.shape[:2], rng, 20, 3)[..., None])
            alb[y0:y1, x0:x1] = sub * (1 - mask) + bare * mask
            height[y0:y1, x0:x1] -= 0.0008 * mask[..., 0]
        else:
            # A brown stain (water, soot): darker and browner, with a mottled inside.
            stain = np.array([0.24, 0.16, 0.10], np.float32) * (1 + 0.3 * fbm(mask.shape[:2], rng, 15, 3)[..., None])
            alb[y0:y1, x0:x1] = sub * (1 - mask) + (sub * 0.35 + stain * 0.65) * mask
            height[y0:y1, x0:x1] += 0.0003 * mask[..., 0]


def build_texture(spec: TextureSpec, surface_m: tuple[float, float],
                  changes: list[ChangeSpec] | None = None) -> TextureMaps:
    """Texture maps for a surface of ``surface_m`` metres (columns x rows)."""
    if spec.path is not None:
        alb, height, texel = _image(spec, surface_m)
        tile = (alb.shape[1] * texel, alb.shape[0] * texel)
    else:
        tile = spec.tile_m or surface_m
        texel = max(spec.texel_m, max(tile) / MAX_TEXTURE_PX)
        shape = (max(8, int(round(tile[1] / texel))), max(8, int(round(tile[0] / texel))))
        alb, height = _procedural(spec.name, shape, texel, spec.seed)
        tile = (shape[1] * texel, shape[0] * texel)
    alb = alb * np.asarray(spec.tint, np.float32)[None, None, :]
    if changes:
        alb = alb.copy()
        height = height.copy()
        apply_changes(alb, height, texel, changes)
    # Central differences with wrap-around (textures tile).
    gx = (np.roll(height, -1, axis=1) - np.roll(height, 1, axis=1)) / (2 * texel)
    gy = (np.roll(height, -1, axis=0) - np.roll(height, 1, axis=0)) / (2 * texel)
    grad = np.ascontiguousarray(np.stack([gx, gy], axis=-1).astype(np.float32))
    return TextureMaps(np.ascontiguousarray(np.clip(alb, 0, 1).astype(np.float32)), grad, texel, tile)


# Textures are kept quantised (half the memory of float32; cv2.remap has no float16): reflectance
# as uint16 of [0, 1], height gradients as int16 in units of 1/GRAD_SCALE (|slope| <= 4).
ALBEDO_SCALE = 65535.0
GRAD_SCALE = 8192.0


class MipTexture:
    """A texture and its image pyramid (box-filtered by cv2.pyrDown) against minification
    aliasing, quantised (ALBEDO_SCALE, GRAD_SCALE). ``level(k)`` returns the raw levels."""

    def __init__(self, maps: TextureMaps) -> None:
        self.texel_m = maps.texel_m
        self.tile_m = maps.tile_m
        a = np.clip(maps.albedo * ALBEDO_SCALE + 0.5, 0, ALBEDO_SCALE).astype(np.uint16)
        g = np.clip(np.round(maps.grad * GRAD_SCALE), -32767, 32767).astype(np.int16)
        # Built eagerly: render threads read the levels concurrently.
        levels = [(a, g)]
        while min(levels[-1][0].shape[:2]) >= 16:
            a, g = levels[-1]
            levels.append((cv2.pyrDown(a), cv2.pyrDown(g)))
        self._levels = tuple(levels)

    def level(self, k: int) -> tuple[np.ndarray, np.ndarray, float]:
        """(albedo uint16, grad int16, texel_m) at pyramid level k (clamped to what exists)."""
        k = max(0, min(k, len(self._levels) - 1))
        a, g = self._levels[k]
        return a, g, self.tile_m[0] / a.shape[1]
