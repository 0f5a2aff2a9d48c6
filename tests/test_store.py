"""Reference store: round trips, refusal of corrupt bundles, crash safety, history order."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from acr.daemon.errors import CorruptBundleError, StoreError
from acr.daemon.records import InspectionResult, IterationRecord, Outcome, ReferenceData
from acr.estimation.depth import ReferenceDepth
from acr.daemon.store import SCHEMA_VERSION, ReferenceStore
from acr.estimation.camera_model import Intrinsics
from acr.estimation.types import Features, PlaneSegmentation

REPO = Path(__file__).resolve().parent.parent


def make_features(rng: np.random.Generator, n: int, w: int, h: int) -> Features:
    kp = rng.uniform(0, [w, h], size=(n, 2))
    return Features(kp, kp + rng.normal(0, 0.1, (n, 2)), rng.random((n, 128), dtype=np.float32),
                    rng.random(n, dtype=np.float32) * 5, rng.random(n, dtype=np.float32) * 360,
                    rng.random(n, dtype=np.float32), w, h, "rootsift")


def make_reference(site: str = "north-wall", seed: int = 0, with_depth: bool = False) -> ReferenceData:
    rng = np.random.default_rng(seed)
    h, w = 96, 128
    feats = make_features(rng, 50, w, h)
    labels = np.zeros((24, 32), np.int16)
    labels[:, :16] = 1
    labels[:, 16:] = 2
    depth = (ReferenceDepth.at_keypoints(feats, np.array([0, 3, 7]), np.array([4.5, 5.25, 6.0]), "ref-aux")
             if with_depth else None)
    return ReferenceData(
        site=site,
        image=rng.integers(0, 256, (h, w, 3), dtype=np.uint8),
        aux_image=rng.integers(0, 256, (h, w), dtype=np.uint8),
        aux_translation_ee=np.array([0.05, 0.0, -0.001]),
        intrinsics=Intrinsics(np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]]), w, h,
                              np.array([0.01, -0.002, 0, 0, 0])),
        axis_positions={"x": 0.125, "yaw": -0.01},
        features=feats,
        aux_features=make_features(rng, 40, w, h),
        planes=PlaneSegmentation(labels, 0.25, "two-view"),
        depth=depth,
        meta={"light": "overcast"},
    )


def assert_features_equal(a: Features, b: Features) -> None:
    for name in ("keypoints", "points", "descriptors", "sizes", "angles", "responses"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert (a.image_width, a.image_height, a.descriptor) == (b.image_width, b.image_height, b.descriptor)


def test_round_trip_is_exact(tmp_path):
    store = ReferenceStore(tmp_path)
    ref = make_reference(with_depth=True)
    rid = store.save_reference(ref, note="first capture")
    got = store.load_reference("north-wall")
    np.testing.assert_array_equal(got.image, ref.image)
    np.testing.assert_array_equal(got.aux_image, ref.aux_image)
    assert got.image.dtype == np.uint8 and got.aux_image.shape == (96, 128)
    np.testing.assert_array_equal(got.aux_translation_ee, ref.aux_translation_ee)
    np.testing.assert_array_equal(got.intrinsics.K, ref.intrinsics.K)
    np.testing.assert_array_equal(got.intrinsics.dist, ref.intrinsics.dist)
    assert got.axis_positions == ref.axis_positions
    assert_features_equal(got.features, ref.features)
    assert_features_equal(got.aux_features, ref.aux_features)
    np.testing.assert_array_equal(got.planes.labels, ref.planes.labels)
    assert got.planes.labels.dtype == np.int16
    assert (got.planes.scale, got.planes.source) == (0.25, "two-view")
    np.testing.assert_array_equal(got.depth.idx, ref.depth.idx)
    np.testing.assert_array_equal(got.depth.depth, ref.depth.depth)
    np.testing.assert_array_equal(got.depth.pts, ref.depth.pts)     # the keypoints' own pixels
    assert got.depth.source == "ref-aux"
    assert got.meta["light"] == "overcast" and got.meta["note"] == "first capture"
    assert got.meta["reference_id"] == rid and got.meta["software_version"]
    # every member is listed with its checksum, and the manifest carries the schema version
    manifest = json.loads((tmp_path / "north-wall" / "references" / rid / "manifest.json").read_text())
    assert manifest["schema_version"] == SCHEMA_VERSION
    assert set(manifest["members"]) == {"bundle.json", "image.png", "aux_image.png", "features.npz",
                                        "aux_features.npz", "planes.png", "depth.npz"}


def test_reference_without_planes_or_depth(tmp_path):
    store = ReferenceStore(tmp_path)
    store.save_reference(replace(make_reference(), planes=None))
    got = store.load_reference("north-wall")
    assert got.planes is None and got.depth is None


@pytest.mark.parametrize("member", ["image.png", "features.npz", "bundle.json"])
def test_corrupt_byte_is_refused_naming_the_member(tmp_path, member):
    store = ReferenceStore(tmp_path)
    rid = store.save_reference(make_reference())
    path = tmp_path / "north-wall" / "references" / rid / member
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptBundleError) as err:
        store.load_reference("north-wall")
    assert err.value.check == "checksum" and err.value.path == str(path)
    assert member in str(err.value)
    # one line for the CLI, ending with the hint of what to do
    assert "\n" not in str(err.value) and str(err.value).endswith(f"(hint: {err.value.hint})")
    assert "acr history SITE" in err.value.hint
    # never repaired: the bad byte is still there and loading still refuses
    assert path.read_bytes() == bytes(data)
    with pytest.raises(CorruptBundleError):
        store.load_reference("north-wall", rid)


def test_truncated_manifest_is_refused(tmp_path):
    store = ReferenceStore(tmp_path)
    rid = store.save_reference(make_reference())
    mpath = tmp_path / "north-wall" / "references" / rid / "manifest.json"
    mpath.write_bytes(mpath.read_bytes()[:57])
    with pytest.raises(CorruptBundleError, match="manifest.json: manifest failed: not valid JSON") as err:
        store.load_reference("north-wall")
    assert err.value.check == "manifest"
    assert store.history("north-wall")[0].problem     # listing reports it, does not crash


def test_missing_member_is_refused(tmp_path):
    store = ReferenceStore(tmp_path)
    rid = store.save_reference(make_reference())
    (tmp_path / "north-wall" / "references" / rid / "aux_features.npz").unlink()
    with pytest.raises(CorruptBundleError, match="aux_features.npz: missing member failed") as err:
        store.load_reference("north-wall")
    assert err.value.check == "missing member"


def test_schema_version_mismatch_is_refused(tmp_path):
    store = ReferenceStore(tmp_path)
    rid = store.save_reference(make_reference())
    mpath = tmp_path / "north-wall" / "references" / rid / "manifest.json"
    manifest = json.loads(mpath.read_text())
    manifest["schema_version"] = SCHEMA_VERSION + 1
    mpath.write_text(json.dumps(manifest))
    with pytest.raises(CorruptBundleError, match=f"bundle has schema {SCHEMA_VERSION + 1}, this acr reads {SCHEMA_VERSION}") as err:
        store.load_reference("north-wall")
    assert err.value.check == "schema version"


@pytest.mark.parametrize("site", ["../etc", "a/b", "", "x" * 65, "name with space", ".hidden", "north\n"])
def test_bad_site_names_refused(tmp_path, site):
    store = ReferenceStore(tmp_path)
    with pytest.raises(StoreError, match="invalid site name"):
        store.save_reference(make_reference(site=site))
    with pytest.raises(StoreError, match="invalid site name"):
        store.load_reference(site)
    assert list(tmp_path.iterdir()) == []


def test_bad_input_refused_with_one_line(tmp_path):
    store = ReferenceStore(tmp_path)
    with pytest.raises(StoreError, match="reference image: expected an HxW or HxWx3 uint8 image"):
        store.save_reference(replace(make_reference(), image=np.zeros((4, 4), np.float32)))
    with pytest.raises(StoreError, match="depth: idx outside the 50 reference features"):
        store.save_reference(replace(make_reference(), depth=ReferenceDepth(np.zeros((1, 2)), [1.0], source="x", idx=[50])))
    with pytest.raises(StoreError, match="has no reference"):
        store.load_reference("nowhere")
    with pytest.raises(StoreError, match="invalid bundle id"):
        store.load_reference("north-wall", "../../x")


def test_history_order_and_current_pointer(tmp_path):
    store = ReferenceStore(tmp_path)
    ids = [store.save_reference(make_reference(seed=s), note=f"take {s}") for s in range(3)]
    assert [int(i[:6]) for i in ids] == [1, 2, 3]
    hist = store.history("north-wall")
    assert [h.id for h in hist] == ids
    assert [h.note for h in hist] == ["take 0", "take 1", "take 2"]
    assert [h.current for h in hist] == [False, False, True]
    # older references stay loadable by id
    old = store.load_reference("north-wall", ids[0])
    np.testing.assert_array_equal(old.image, make_reference(seed=0).image)
    assert store.list_sites() == ["north-wall"]
    store.save_reference(make_reference(site="apse"))
    assert store.list_sites() == ["apse", "north-wall"]
    info = store.site_info("north-wall")
    assert (info.current, info.references, info.results) == (ids[2], 3, 0)


def make_result(site: str = "north-wall") -> InspectionResult:
    rec = IterationRecord(0, np.eye(3), np.array([1.0, 0, 0]), 0.02, 120, 2, None, {"x": 0.1}, 1.25, 0.5, 2.0)
    return InspectionResult(site, "i2acr", Outcome.CONVERGED, "AFD below threshold", 1, 0.75, (rec,),
                            {"x": 0.1}, np.full((8, 10, 3), 7, np.uint8), 3.0, 0.5, 4.0, 1.7e9)


def test_results_beside_reference(tmp_path):
    store = ReferenceStore(tmp_path)
    rid = store.save_reference(make_reference())
    r1 = store.save_result("north-wall", make_result())
    r2 = store.save_result("north-wall", replace(make_result(), outcome=Outcome.DIVERGED, final_image=None))
    res = store.results("north-wall")
    assert [r.id for r in res] == [r1, r2]
    assert [r.outcome for r in res] == ["converged", "diverged"]
    assert res[0].reference_id == rid and res[0].afd_px == 0.75
    doc, img = store.load_result("north-wall", r1)
    assert doc["per_iteration"][0]["S_m"] == 0.02
    np.testing.assert_array_equal(img, np.full((8, 10, 3), 7, np.uint8))
    assert store.load_result("north-wall", r2)[1] is None
    assert store.site_info("north-wall").last_result.id == r2
    with pytest.raises(StoreError, match="not 'north-wall'"):
        store.save_result("north-wall", make_result(site="apse"))


def test_leftover_temp_dir_is_removed_and_old_bundle_loads(tmp_path):
    store = ReferenceStore(tmp_path)
    rid = store.save_reference(make_reference())
    refs = tmp_path / "north-wall" / "references"
    half = refs / ".tmp-000002-20260101T000000Z-123-abcd"
    half.mkdir()
    (half / "image.png").write_bytes(b"\x89PNG half")
    (tmp_path / "north-wall" / ".tmp-current-1-ff").write_text("0000")
    assert [h.id for h in store.history("north-wall")] == [rid]   # a temp dir is never listed
    removed = store.recover()
    assert sorted(p.name for p in removed) == [".tmp-000002-20260101T000000Z-123-abcd", ".tmp-current-1-ff"]
    assert not half.exists()
    assert store.load_reference("north-wall").meta["reference_id"] == rid


CRASHER = textwrap.dedent("""
    import os, sys, time
    sys.path.insert(0, {tests!r})
    import acr.daemon.store as store_mod
    from test_store import make_reference
    calls = [0]
    real = store_mod._write_file
    def slow_write(path, data):
        real(path, data)
        calls[0] += 1
        if calls[0] == 3:           # mid-bundle: some members on disk, no manifest yet
            open({marker!r}, "w").close()
            time.sleep(60)
    store_mod._write_file = slow_write
    store_mod.ReferenceStore({root!r}).save_reference(make_reference(seed=9), note="doomed")
""")


def test_kill_9_mid_write_leaves_old_bundle(tmp_path):
    root = tmp_path / "store"
    store = ReferenceStore(root)
    rid = store.save_reference(make_reference(seed=1), note="good")
    marker = tmp_path / "marker"
    script = CRASHER.format(tests=str(REPO / "tests"), marker=str(marker), root=str(root))
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO)
    try:
        deadline = time.monotonic() + 30
        while not marker.exists():
            assert proc.poll() is None, "writer exited before reaching the crash point"
            assert time.monotonic() < deadline, "writer did not reach the crash point"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    leftovers = [p.name for p in (root / "north-wall" / "references").iterdir() if p.name.startswith(".tmp-")]
    assert len(leftovers) == 1
    fresh = ReferenceStore(root)
    assert len(fresh.recover()) == 1
    got = fresh.load_reference("north-wall")
    assert got.meta["reference_id"] == rid and got.meta["note"] == "good"
    np.testing.assert_array_equal(got.image, make_reference(seed=1).image)
    assert [h.id for h in fresh.history("north-wall")] == [rid]
    # the next save takes the next sequence number, unaffected by the dead attempt
    assert fresh.save_reference(make_reference(seed=2)).startswith("000002-")


def test_pointer_to_a_missing_bundle_is_corruption(tmp_path):
    store = ReferenceStore(tmp_path)
    store.save_reference(make_reference())
    (tmp_path / "north-wall" / "current").write_text("000009-20260101T000000Z\n")
    with pytest.raises(CorruptBundleError, match="current: content failed: names 000009-20260101T000000Z"):
        store.load_reference("north-wall")
    (tmp_path / "north-wall" / "current").write_text("../../etc/passwd\n")
    with pytest.raises(CorruptBundleError, match="not a bundle id"):
        store.load_reference("north-wall")


def test_site_with_only_results_is_listed(tmp_path):
    store = ReferenceStore(tmp_path)
    store.save_result("apse", replace(make_result(site="apse"), outcome=Outcome.FAILED, final_image=None))
    assert store.list_sites() == ["apse"]
    info = store.site_info("apse")
    assert (info.current, info.references, info.results, info.last_result.reference_id) == (None, 0, 1, "")
    with pytest.raises(StoreError, match="unknown site 'nave'"):
        store.site_info("nave")


def test_interrupted_first_save_gets_a_pointer_on_recover(tmp_path):
    store = ReferenceStore(tmp_path)
    rid = store.save_reference(make_reference())
    (tmp_path / "north-wall" / "current").unlink()       # crash between rename and pointer
    with pytest.raises(StoreError, match="has no reference"):
        store.load_reference("north-wall")
    store.recover()
    assert store.current_id("north-wall") == rid
