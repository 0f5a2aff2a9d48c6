"""Scene files: the shipped scenes load; every error names the file and the key path."""
from __future__ import annotations

import copy
import math
import tomllib

import numpy as np
import pytest

from acr.drivers.errors import DriverConfigError
from acr.twin.scene import SCENES_DIR, SPLITS, SceneError, load_scene, parse_scene, shipped_scene, shipped_scene_names


@pytest.fixture(scope="module")
def ci_doc() -> dict:
    return tomllib.loads(shipped_scene("ci_small").read_text())


def test_all_shipped_scenes_load_and_are_consistent():
    names = shipped_scene_names()
    assert "ci_small" in names and "validation/chapel_niche" in names
    for n in names:
        sc = load_scene(shipped_scene(n))
        assert sc.name == n.split("/")[-1]
        assert len(sc.primitive_names) == len(set(sc.primitive_names))
        sc.rig.chain.check_limits(sc.poses.reference)
        T = sc.T_world_cam_at(sc.poses.reference)
        # Every plane centre lies in front of the reference camera.
        for p in sc.planes:
            assert T.inverse().apply(p.center)[2] > 0.5


def test_ci_scene_values(ci_doc):
    sc = parse_scene(ci_doc, source="ci.toml")
    K = sc.camera.intrinsics.K
    assert sc.camera.intrinsics.width == 640 and sc.camera.intrinsics.height == 427
    assert K[0, 0] == pytest.approx(320 / math.tan(math.radians(25)))
    assert K[0, 2] == pytest.approx(319.5)
    assert sc.label_of("back_wall") == 1 and sc.label_of("column") == len(sc.planes) + 1
    side = sc.planes[1]                                     # given by its corners
    np.testing.assert_allclose(side.corners()[0], [-1.2, -1.2, 3.0], atol=1e-12)
    floor = sc.planes[2]                                    # given by size + normal
    np.testing.assert_allclose(floor.normal, [0, -1, 0], atol=1e-12)
    assert np.linalg.norm(floor.u) == pytest.approx(3.4)
    assert sc.rig.motion["x"].speed == pytest.approx(0.025)
    assert sc.rig.motion["yaw"].speed == pytest.approx(math.radians(6))
    assert math.degrees(sc.T_ee_cam.rotation_angle()) == pytest.approx(np.linalg.norm([1.5, -2.0, 0.8]))


def test_light_placement_follows_the_clock_protocol(ci_doc):
    sc = parse_scene(ci_doc, source="ci.toml")
    base = sc.lighting("reference")
    tgt = base.target
    front = base.with_(direction=0, distance_m=7.0).position() - tgt
    np.testing.assert_allclose(front, [0, 0, -7.0], atol=1e-12)             # towards the viewer
    noon = base.with_(direction=12, distance_m=5.0).position() - tgt
    three = base.with_(direction=3, distance_m=5.0).position() - tgt
    assert np.linalg.norm(noon) == pytest.approx(5.0)
    assert noon[1] == pytest.approx(-5.0 * math.sin(math.radians(60)))      # above (y is down)
    assert three[0] == pytest.approx(5.0 * math.sin(math.radians(60)))      # viewer's right
    assert three[1] == pytest.approx(0.0, abs=1e-12)
    six = base.with_(direction=6, distance_m=5.0).position() - tgt
    assert six[1] > 4.0


def _set(path):
    """Setter for a nested key path like ('planes', 2, 'size_m')."""
    def apply(doc, value):
        d = doc
        for k in path[:-1]:
            d = d[k]
        if value is KeyError:
            del d[path[-1]]
        else:
            d[path[-1]] = value
    return apply


@pytest.mark.parametrize("path,value,message", [
    (("planes", 2, "size_m"), [1.0], "scene.toml: [planes[2]] option 'size_m' = [1]: expected 2 numbers"),
    (("camera", "focal"), 3, "scene.toml: [camera] option 'focal' = 3: unknown key"),
    (("camera", "width"), "640", "scene.toml: [camera] option 'width' = '640': expected an integer"),
    (("camera", "hfov_deg"), 200.0, "scene.toml: [camera] option 'hfov_deg' = 200: must be <= 170"),
    (("lights", "reference", "distance_m"), KeyError, "scene.toml: [lights.reference] option 'distance_m': missing"),
    (("lights", "inspection", "direction"), 13, "scene.toml: [lights.inspection] option 'direction' = 13: expected 1..12"),
    (("planes", 0, "texture"), {"procedural": "marble"}, "scene.toml: [planes[0].texture] option 'procedural' = 'marble': not one of"),
    (("planes", 0, "texture"), {"image": "nope.png"}, "scene.toml: [planes[0].texture] option 'image': file not found"),
    (("planes", 0, "albedo"), 1.5, "scene.toml: [planes[0]] option 'albedo' = 1.5: must be <= 1"),
    (("planes", 1, "corners_m"), [[0, 0, 3], [1, 0, 3], [1, 1, 3], [0, 1.2, 3]],
     "scene.toml: [planes[1]] option 'corners_m': corners are not a parallelogram"),
    (("planes", 3, "name"), "back_wall", "scene.toml: [planes[3]] option 'name' = 'back_wall': duplicate name"),
    (("objects", 0, "type"), "cone", "scene.toml: [objects[0]] option 'type' = 'cone': not one of sphere, cylinder, box"),
    (("objects", 0, "radius_m"), -0.1, "scene.toml: [objects[0]] option 'radius_m' = -0.1: must be > 0"),
    (("rig", "axes", 0, "speed_deg_s"), 3, "scene.toml: [rig.axes[0]] option 'speed_deg_s' = 3: not valid for a linear axis"),
    (("rig", "axes", 1, "gear"), 3, "scene.toml: [rig.axes[1]] option 'gear' = 3: unknown key"),
    (("rig", "axes", 2, "limits_mm"), [5, -5], "scene.toml: [rig.axes[2]] option 'limits_mm' = [5, -5]: low must be below high"),
    (("poses", "reference_mm_deg", "w"), 0.0, "scene.toml: [poses.reference_mm_deg] option 'w': unknown axis"),
    (("poses", "reference_mm_deg", "x"), 900.0, "scene.toml: [poses] option 'reference_mm_deg': axis x: target 900 mm outside"),
    (("hand_eye", "t_mm"), [1, 2], "scene.toml: [hand_eye] option 't_mm' = [1, 2]: expected 3 numbers"),
    (("changes", 0, "target"), "roof", "scene.toml: [changes[0]] option 'target': no plane or object named 'roof'"),
    (("changes", 1, "kind"), "paint", "scene.toml: [changes[1]] option 'kind' = 'paint': not one of remove, alter"),
    (("scene", "colour"), 1, "scene.toml: [scene] option 'colour' = 1: unknown key"),
])
def test_errors_name_the_key_path(ci_doc, path, value, message):
    doc = copy.deepcopy(ci_doc)
    _set(path)(doc, value)
    with pytest.raises(SceneError) as ei:
        parse_scene(doc, source="scene.toml", base_dir=SCENES_DIR)
    msg = str(ei.value)
    assert msg.startswith(message), msg
    assert "\n" not in msg
    assert isinstance(ei.value, DriverConfigError)


def test_file_level_errors(tmp_path):
    bad = tmp_path / "broken.toml"
    bad.write_text("[camera\nwidth = 3\n")
    with pytest.raises(SceneError, match=r"^broken.toml: not valid TOML"):
        load_scene(bad)
    with pytest.raises(SceneError, match=r"missing.toml: cannot read scene file"):
        load_scene(tmp_path / "missing.toml")
    with pytest.raises(SceneError, match=r"no shipped scene 'nope' \(have: .*ci_small"):
        shipped_scene("nope")


def test_split_halves_are_disjoint_and_each_scene_has_small_changes():
    halves = {h: shipped_scene_names(h) for h in SPLITS}
    stems = {h: {n.split("/")[1] for n in ns} for h, ns in halves.items()}
    assert len(halves["tune"]) >= 6 and len(halves["validation"]) >= 6
    assert len(halves["test"]) >= 6
    assert not stems["tune"] & stems["validation"]
    assert not stems["test"] & (stems["tune"] | stems["validation"])
    top = {n for n in shipped_scene_names() if "/" not in n}
    assert not top & (stems["tune"] | stems["validation"] | stems["test"])
    for n in halves["tune"] + halves["validation"] + halves["test"]:
        sc = load_scene(shipped_scene(n))
        intr = sc.camera.intrinsics
        assert (intr.width, intr.height) == (1920, 1280), n
        assert len(sc.changes) >= 2, n
        T_cam_world = sc.T_world_cam_at(sc.poses.reference).inverse()
        planes = {p.name: p for p in sc.planes}
        for c in sc.changes:
            if c.target not in planes:
                continue
            p = planes[c.target]
            # inside the plane's texture domain, 3-20 px at the reference pose (hand-computed
            # scale fx / z at the change's own point)
            col, row = c.center_m
            assert 0 < col < np.linalg.norm(p.u) and 0 < row < np.linalg.norm(p.v), (n, c.target)
            X = p.center - p.u / 2 - p.v / 2 + p.u / np.linalg.norm(p.u) * col + p.v / np.linalg.norm(p.v) * row
            z = T_cam_world.apply(X)[2]
            px = np.asarray(c.size_m) * intr.K[0, 0] / z
            assert 2.5 <= px.min() and px.max() <= 21.0, (n, c.target, px)


def test_sub_folder_names_resolve_and_unsafe_names_refuse():
    from acr.daemon.composition import resolve_scene

    p = shipped_scene("validation/chapel_niche")
    assert p == SCENES_DIR / "validation" / "chapel_niche.toml"
    assert resolve_scene("validation/chapel_niche", SCENES_DIR) == p
    for bad in ("../scenes/ci_small", "validation/../ci_small", "/ci_small", "validation/", "tune/nope"):
        with pytest.raises(SceneError, match=r"^no shipped scene"):
            shipped_scene(bad)
    with pytest.raises(SceneError, match=r"^no shipped scene folder 'nope' \(have: test, tune, validation\)"):
        shipped_scene_names("nope")


def test_image_texture_relative_to_scene_file(tmp_path, ci_doc):
    import cv2
    img = (np.random.default_rng(0).random((32, 48, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "tex.png"), img)
    doc = copy.deepcopy(ci_doc)
    doc["planes"][0]["texture"] = {"image": "tex.png", "tile_m": [0.48, 0.32]}
    sc = parse_scene(doc, source="s.toml", base_dir=tmp_path)
    assert sc.planes[0].surface.texture.path == tmp_path / "tex.png"


def test_paper_light_sweep_is_the_13_by_13_grid(ci_doc):
    from acr.twin.scene import paper_light_sweep
    sc = parse_scene(ci_doc, source="ci.toml")
    grid = paper_light_sweep(sc.lighting("reference"))
    assert len(grid) == 169
    assert {d for d, _, _ in grid} == set(range(13)) and {r for _, r, _ in grid} == set(float(k) for k in range(1, 14))
    for d, r, lt in grid:
        assert np.linalg.norm(lt.position() - lt.target) == pytest.approx(r)
        assert lt.ambient == sc.lighting("reference").ambient
