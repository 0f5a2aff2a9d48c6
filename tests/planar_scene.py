"""A small exact renderer of textured planes under a directional light (tests and benchmarks).

Frames: the world is the reference camera frame ("ref"); a camera at pose T_cam_ref
(X_cam = R X_ref + t) is rendered by casting each pixel's ray into the planes n^T X_ref = d and
sampling the plane's shaded texture. The texture carries a relief (height map) so that a change of
light direction changes the appearance non-uniformly, as side light does on a facade; a gain and
a gamma mimic exposure. Ground-truth plane labels come with every image.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from acr.estimation.camera_model import Intrinsics
from acr.estimation.types import PlaneSegmentation


@dataclass(frozen=True)
class TexturedPlane:
    normal: np.ndarray        # unit, ref frame, pointing away from the ref camera
    d: float                  # n^T X = d (metres)
    origin: np.ndarray        # a point of the plane: texture (0, 0)
    e1: np.ndarray            # in-plane unit axes of the texture
    e2: np.ndarray
    albedo: np.ndarray        # (T, T) float32 in [0, 1]
    height: np.ndarray        # (T, T) float32 relief, texels
    texel_m: float            # metres per texel


def _noise(rng: np.random.Generator, size: int, scales: tuple[float, ...]) -> np.ndarray:
    out = np.zeros((size, size), np.float32)
    for s in scales:
        n = rng.standard_normal((size, size)).astype(np.float32)
        n = cv2.GaussianBlur(n, (0, 0), s)
        out += n / (n.std() + 1e-9)
    return out


def make_plane(rng: np.random.Generator, normal, through, size_m: float = 6.0, texels: int = 768, relief: float = 0.5,
               centre=None) -> TexturedPlane:
    """Square plane through the point ``through`` (ref frame), texture centred at ``centre``."""
    n = np.asarray(normal, np.float64)
    n = n / np.linalg.norm(n)
    through = np.asarray(through, np.float64)
    d = float(n @ through)
    ref = np.array([0.0, 1.0, 0.0]) if abs(n[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    e1 = np.cross(ref, n)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    c = through if centre is None else np.asarray(centre, np.float64)
    origin = c - (e1 + e2) * size_m / 2
    a = _noise(rng, texels, (1.0, 2.5, 6.0))
    albedo = (0.5 + 0.15 * a).clip(0.05, 1.0).astype(np.float32)
    h = _noise(rng, texels, (1.5, 4.0)) * relief
    return TexturedPlane(n, float(d), origin, e1, e2, albedo, h.astype(np.float32), size_m / texels)


def building(seed: int = 0, distance: float = 3.0) -> list[TexturedPlane]:
    """A facade, a recessed bay, a side wall turned 40 deg and the ground: four normals."""
    rng = np.random.default_rng(seed)
    c, s = np.cos(np.radians(40)), np.sin(np.radians(40))
    D = distance
    return [
        # facade, left part of the view (texture square ends at x = 0.1 D)
        make_plane(rng, [0, 0, 1], [0, 0, D], size_m=2.0 * D, centre=[-0.9 * D, -0.2 * D, D]),
        # recessed bay behind it, slightly tilted
        make_plane(rng, [0.1, -0.08, 1], [0, 0, 1.2 * D], size_m=2.4 * D),
        # side wall turned 40 deg, in front on the right
        make_plane(rng, [s, 0, c], [0.55 * D, 0, 0.9 * D], size_m=0.8 * D,
                   centre=[0.55 * D, -0.05 * D, 0.9 * D]),
        # ground
        make_plane(rng, [0, 1, -0.05], [0, 0.15 * D, D], size_m=2.4 * D),
    ]


def _shaded(p: TexturedPlane, light_ref: np.ndarray, ambient: float) -> np.ndarray:
    gy, gx = np.gradient(p.height)
    # Relief normal in the plane frame (e1, e2, n): (-dh/dx, -dh/dy, 1) normalised. The texture
    # axes point along e1 (columns) and e2 (rows); the light is in the ref frame, and the surface
    # faces the camera, i.e. -n.
    l1, l2, ln = light_ref @ p.e1, light_ref @ p.e2, light_ref @ (-p.normal)
    nz = 1.0 / np.sqrt(1.0 + gx ** 2 + gy ** 2)
    shade = np.maximum(0.0, (-gx * l1 - gy * l2 + ln) * nz)
    return (p.albedo * (ambient + (1.0 - ambient) * shade)).astype(np.float32)


def render(planes: list[TexturedPlane], intr: Intrinsics, R_cam_ref: np.ndarray, t_cam_ref: np.ndarray,
           light_ref=(0.0, 0.0, -1.0), ambient: float = 0.35, gain: float = 1.0, gamma: float = 1.0,
           noise_sigma: float = 1.0, seed: int = 0) -> tuple[np.ndarray, PlaneSegmentation]:
    """uint8 grey image of the camera at T_cam_ref, and its ground-truth plane labels (1..K)."""
    light = np.asarray(light_ref, np.float64)
    light = light / np.linalg.norm(light)
    h, w = intr.height, intr.width
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(intr.K).T
    R = np.asarray(R_cam_ref, np.float64)
    C = -R.T @ np.asarray(t_cam_ref, np.float64)           # camera centre in ref frame
    dirs = rays_cam @ R                                     # R^T applied row-wise
    best = np.full((h, w), np.inf)
    label = np.zeros((h, w), np.int16)
    img = np.zeros((h, w), np.float32)
    for k, p in enumerate(planes, start=1):
        den = dirs @ p.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (p.d - p.normal @ C) / den
        X = C + lam[..., None] * dirs
        rel = X - p.origin
        tu = (rel @ p.e1) / p.texel_m
        tv = (rel @ p.e2) / p.texel_m
        T = p.albedo.shape[0]
        ok = (lam > 0) & (lam < best) & (tu >= 0) & (tu < T - 1) & (tv >= 0) & (tv < T - 1)
        if not np.any(ok):
            continue
        tex = _shaded(p, light, ambient)
        samp = cv2.remap(tex, tu.astype(np.float32), tv.astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT)
        img[ok] = samp[ok]
        best[ok] = lam[ok]
        label[ok] = k
    rng = np.random.default_rng(seed)
    out = 255.0 * np.power(np.clip(img * gain, 0, 1), gamma) + rng.normal(0, noise_sigma, img.shape)
    return np.clip(out, 0, 255).astype(np.uint8), PlaneSegmentation(label, 1.0, "ground-truth")


def light_from(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Direction TO the light in the ref frame: azimuth about the optical axis, elevation from the
    wall (90 = from the camera)."""
    a, e = np.radians(azimuth_deg), np.radians(elevation_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), -np.sin(e)])


def default_intrinsics(width: int = 640, height: int = 427, hfov_deg: float = 40.0) -> Intrinsics:
    f = width / (2 * np.tan(np.radians(hfov_deg) / 2))
    return Intrinsics(np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]]), width, height)
