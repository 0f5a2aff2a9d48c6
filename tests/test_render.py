"""Renderer: ground truth agrees with projected geometry; light changes shading only; seeds."""
from __future__ import annotations

import copy
import tomllib

import cv2
import numpy as np
import pytest

from acr.twin.render import Renderer
from acr.twin.scene import parse_scene, shipped_scene
from acr.estimation.geometry import Pose, rotvec_to_R


@pytest.fixture(scope="module")
def ci_doc() -> dict:
    return tomllib.loads(shipped_scene("ci_small").read_text())


@pytest.fixture(scope="module")
def ci(ci_doc):
    sc = parse_scene(ci_doc, source="ci_small.toml", base_dir=shipped_scene("ci_small").parent)
    return sc, Renderer(sc)


def _pose(sc):
    # A generic camera pose near the reference (not axis-aligned) so edges cross pixels obliquely.
    T = sc.T_world_cam_at(sc.poses.reference)
    return T @ Pose(rotvec_to_R([0.01, -0.02, 0.015]), [0.02, -0.01, 0.03])


def _inside_quad(uv: np.ndarray, quad: np.ndarray) -> np.ndarray:
    """Signed distance (px) of points to a convex quadrilateral's boundary (>0 inside)."""
    d = np.full(uv.shape[0], np.inf)
    area = 0.0
    for k in range(4):
        a, b = quad[k], quad[(k + 1) % 4]
        area += a[0] * b[1] - a[1] * b[0]
    s = 1.0 if area > 0 else -1.0
    for k in range(4):
        a, b = quad[k], quad[(k + 1) % 4]
        e = b - a
        n = np.array([-e[1], e[0]]) * s / np.linalg.norm(e)
        d = np.minimum(d, (uv - a) @ n)
    return d


def test_labels_match_projected_plane_to_a_fraction_of_a_pixel(ci):
    sc, r = ci
    T = _pose(sc)
    out = r.render(T, "reference", seed=0)
    K = sc.camera.intrinsics.K
    lab = sc.label_of("panel")
    Xc = T.inverse().apply(sc.planes[3].corners())
    quad = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
    x0, y0 = np.floor(quad.min(axis=0)).astype(int) - 3
    x1, y1 = np.ceil(quad.max(axis=0)).astype(int) + 3
    u, v = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
    d = _inside_quad(np.stack([u.ravel(), v.ravel()], 1).astype(float), quad)
    got = out.labels[y0:y1, x0:x1].ravel() == lab
    # Pixel centres more than 0.02 px from the projected edge are classified exactly.
    clear = np.abs(d) > 0.02
    assert clear.sum() > 5000
    assert np.array_equal(got[clear], d[clear] > 0)


def test_depth_is_the_camera_z_of_the_plane(ci):
    from acr.twin.render import plane_params_cam
    sc, r = ci
    T = _pose(sc)
    out = r.render(T, "reference", seed=0)
    K = sc.camera.intrinsics.K
    n_c, d_c = plane_params_cam(sc, T)[1]
    assert len(plane_params_cam(sc, T)) == len(sc.planes)
    vs, us = np.nonzero(out.labels == 1)
    rays = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us, float)], 1)
    z = d_c / (rays @ n_c)
    rel = np.abs(out.depth[vs, us] - z) / z
    assert us.size > 50000 and rel.max() < 2e-6
    assert np.all(np.isinf(out.depth[out.labels == 0]))


def test_light_changes_shading_but_not_ground_truth(ci):
    sc, r = ci
    T = _pose(sc)
    a = r.render(T, "reference", seed=1)
    b = r.render(T, "inspection", seed=1, changed=False)
    assert np.array_equal(a.labels, b.labels)
    assert np.array_equal(a.depth, b.depth)
    diff = np.abs(a.image.astype(np.int16) - b.image.astype(np.int16))
    assert diff.mean() > 10.0
    # Relief: under side light a flat-looking plaster panel shows texture contrast.
    pan = b.labels == sc.label_of("panel")
    grey = cv2.cvtColor(b.image, cv2.COLOR_BGR2GRAY).astype(float)
    assert grey[pan].std() > 3.0


def test_surface_changes_only_in_their_patch(ci):
    sc, r = ci
    T = sc.T_world_cam_at(sc.poses.reference)
    a = r.render(T, "reference", seed=2)
    b = r.render(T, "reference", seed=2, changed=True)
    diff = np.abs(a.image.astype(np.int16) - b.image.astype(np.int16)).max(axis=2)
    ys, xs = np.nonzero(diff > 25)
    assert ys.size > 20
    # The changed pixels sit where the changes' centres project (back wall, texture coordinates
    # from its top-left corner).
    wall = sc.planes[0]
    K = sc.camera.intrinsics.K
    corner = wall.corners()[0]
    for ch in sc.changes:
        P = corner + wall.u / np.linalg.norm(wall.u) * ch.center_m[0] + wall.v / np.linalg.norm(wall.v) * ch.center_m[1]
        Xc = T.inverse().apply(P[None])[0]
        uv = (K @ Xc)[:2] / Xc[2]
        near = np.hypot(xs - uv[0], ys - uv[1]) < 30
        assert near.sum() > 5
    assert np.all(np.isin(b.labels[ys, xs], [1]))


def test_noise_is_deterministic_with_a_seed(ci):
    sc, r = ci
    T = sc.T_world_cam_at(sc.poses.reference)
    a = r.render(T, "reference", seed=7)
    b = r.render(T, "reference", seed=7)
    c = r.render(T, "reference", seed=8)
    assert np.array_equal(a.image, b.image)
    d = np.abs(a.image.astype(np.int16) - c.image.astype(np.int16))
    assert 0.3 < d.mean() < 4.0


def _tiny_doc(ci_doc, **camera):
    doc = copy.deepcopy(ci_doc)
    doc["camera"].update({"width": 200, "height": 150, "read_noise": 0.0, "shot_noise": 0.0, **camera})
    return doc


def test_cast_shadow_matches_analytic_occlusion(ci_doc):
    doc = _tiny_doc(ci_doc, supersample=1)
    doc["planes"] = [
        {"name": "wall", "center_m": [0, 0, 3.0], "u_m": [4, 0, 0], "v_m": [0, 3, 0],
         "texture": {"procedural": "plaster", "seed": 1}, "albedo": 0.8},
        {"name": "card", "center_m": [0.2, -0.1, 2.4], "u_m": [0.5, 0, 0], "v_m": [0, 0.4, 0],
         "texture": {"procedural": "plaster", "seed": 2}, "albedo": 0.8}]
    doc["objects"] = []
    doc["changes"] = []
    doc["lights"]["inspection"] = {"direction": 2, "distance_m": 5.0, "ambient": 0.05}
    sc = parse_scene(doc, source="tiny")
    T = sc.T_world_cam_at(sc.poses.reference)
    out = Renderer(sc).render(T, "inspection", seed=0)
    K, card = sc.camera.intrinsics.K, sc.planes[1]
    L = sc.lighting("inspection").position()
    vs, us = np.nonzero(out.labels == 1)
    rays = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us, float)], 1)
    P = T.apply(rays * out.depth[vs, us][:, None].astype(float))
    # Segment P -> L against the card's rectangle.
    s = (card.center[2] - P[:, 2]) / (L[2] - P[:, 2])
    X = P + s[:, None] * (L - P)
    rel = X - card.center
    shadow = (s > 0) & (s < 1) & (np.abs(rel[:, 0]) < 0.25) & (np.abs(rel[:, 1]) < 0.2)
    grey = cv2.cvtColor(out.image, cv2.COLOR_BGR2GRAY)[vs, us].astype(float)
    assert shadow.sum() > 300 and (~shadow).sum() > 3000
    dark = grey < 0.5 * np.median(grey[~shadow])
    assert np.mean(dark == shadow) > 0.99


def test_sphere_depth_and_distortion_ground_truth(ci_doc):
    dist = [-0.12, 0.05, 0.001, -0.0005, 0.0]
    doc = _tiny_doc(ci_doc, dist=dist)
    doc["objects"] = [{"type": "sphere", "name": "ball", "center_m": [0.1, 0.05, 2.0], "radius_m": 0.3,
                       "texture": {"procedural": "stone", "seed": 4}, "specular": 0.3}]
    sc = parse_scene(doc, source="tiny")
    T = sc.T_world_cam_at(sc.poses.reference)
    out = Renderer(sc).render(T, "reference", seed=0)
    intr = sc.camera.intrinsics
    lab = sc.label_of("ball")
    # Points on the sphere's visible cap, projected WITH distortion, land on its label, and the
    # depth there is their camera Z (to the depth slope over half a pixel).
    rng = np.random.default_rng(0)
    c = T.inverse().apply(sc.objects[0].center[None])[0]
    dirs = rng.normal(size=(1000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs = dirs[dirs @ (-c / np.linalg.norm(c)) > 0.5]          # facing the camera, off the rim
    X = c + 0.3 * dirs
    uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), intr.K, intr.dist)
    uv = uv.reshape(-1, 2)
    ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    ok = (ui >= 0) & (ui < intr.width) & (vi >= 0) & (vi < intr.height)
    assert ok.sum() > 100
    assert np.all(out.labels[vi[ok], ui[ok]] == lab)
    dz = np.abs(out.depth[vi[ok], ui[ok]] - X[ok, 2])
    assert np.median(dz) < 2e-3 and dz.max() < 1e-2


def test_column_and_box_pixels_lie_on_their_surfaces(ci):
    sc, r = ci
    T = _pose(sc)
    out = r.render(T, "reference", seed=0)
    K = sc.camera.intrinsics.K
    col, blk = sc.objects[0], sc.objects[1]

    def points(label):
        vs, us = np.nonzero(out.labels == label)
        rays = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us, float)], 1)
        return T.apply(rays * out.depth[vs, us][:, None].astype(float))

    P = points(sc.label_of("column"))
    q = P - col.base
    z = q @ col.axis
    rad = np.linalg.norm(q - z[:, None] * col.axis, axis=1)
    assert P.shape[0] > 5000
    assert np.abs(rad - col.radius).max() < 2e-4 and z.min() > -1e-4 and z.max() < col.height + 1e-4
    B = blk.T_world_box.inverse().apply(points(sc.label_of("block")))
    m = np.max(np.abs(B) / (blk.size / 2), axis=1)
    assert np.abs(m - 1.0).max() < 1e-4
    # Visible points of the column's side project onto its label.
    ang = np.linspace(-1.0, 1.0, 40)
    cam_dir = T.t - col.base
    e1 = np.cross(col.axis, cam_dir)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(e1, col.axis)
    hs = np.linspace(0.2, 1.6, 30)
    X = np.array([col.base + h * col.axis + col.radius * (np.sin(a) * e1 + np.cos(a) * e2) for a in ang for h in hs])
    Xc = T.inverse().apply(X)
    uv = (Xc @ K.T)[:, :2] / Xc[:, 2:3]
    ui, vi = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
    inside = (ui >= 0) & (ui < 640) & (vi >= 0) & (vi < 427)
    assert inside.sum() > 500
    assert np.mean(out.labels[vi[inside], ui[inside]] == sc.label_of("column")) > 0.99


def test_shared_texture_cache_builds_each_texture_once(ci_doc):
    from acr.twin.render import TextureCache
    doc = _tiny_doc(ci_doc)
    sc = parse_scene(doc, source="tiny")
    cache = TextureCache()
    a, b = Renderer(sc, textures=cache), Renderer(sc, textures=cache)
    T = sc.T_world_cam_at(sc.poses.reference)
    ia = a.render(T, "inspection", seed=3).image
    assert all(a.texture(i, True) is b.texture(i, True) for i in range(len(a.prims)))
    assert a.texture(0, True) is not a.texture(0, False)          # the changed wall differs
    assert np.array_equal(ia, b.render(T, "inspection", seed=3).image)


def test_exposure_scales_the_signal(ci_doc):
    lo = parse_scene(_tiny_doc(ci_doc, exposure_s=0.01, supersample=1), source="tiny")
    hi = parse_scene(_tiny_doc(ci_doc, exposure_s=0.02, supersample=1), source="tiny")
    T = lo.T_world_cam_at(lo.poses.reference)
    a = Renderer(lo).render(T, "reference", seed=0).image.astype(float)
    b = Renderer(hi).render(T, "reference", seed=0).image.astype(float)
    ok = (b > 20) & (b < 250)
    # Half the exposure: half the linear signal, i.e. (1/2)^(1/gamma) of the encoded value.
    ratio = np.median(a[ok] / b[ok])
    assert ratio == pytest.approx(0.5 ** (1 / 2.2), abs=0.02)


def test_vignetting_darkens_corners_only(ci_doc):
    flat = parse_scene(_tiny_doc(ci_doc, supersample=1), source="tiny")
    vig = parse_scene(_tiny_doc(ci_doc, supersample=1, vignetting=0.3, blur_px=0.5), source="tiny")
    T = flat.T_world_cam_at(flat.poses.reference)
    a = Renderer(flat).render(T, "reference", seed=0).image.astype(float)
    b = Renderer(vig).render(T, "reference", seed=0).image.astype(float)
    centre = (slice(65, 85), slice(90, 110))
    corner = (slice(0, 12), slice(0, 12))
    assert abs(np.median(b[centre] / np.maximum(a[centre], 1))) == pytest.approx(1.0, abs=0.03)
    assert np.median(b[corner] / np.maximum(a[corner], 1)) < 0.92
