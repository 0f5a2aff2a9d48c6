"""Recordings a rig can keep for a year (issue 19): every image encoded (JPEG/PNG through
rr.EncodedImage) and still decodable, the reference image once per recording, axis positions in
the operator's units, and a size per inspection bounded at the shipped image size."""
from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from acr.daemon.recorder import AXES_ENTITY, RerunRecorder
from acr.drivers.rig import Frame
from test_recorder import NOW, column, images, run_inspection, verify
from test_store import make_reference

# issue 19's target per inspection at the shipped image_max_side (config/sim.toml: 640)
MAX_INSPECTION_BYTES = 1_500_000


def _entities(path) -> dict[str, set[str]]:
    from rerun.chunk import RrdReader

    out: dict[str, set[str]] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        out.setdefault(chunk.entity_path, set()).update(chunk.to_record_batch().schema.names)
    return out


def _photo(h: int, w: int, seed: int) -> np.ndarray:
    """A textured 8-bit BGR picture (smooth shading + fine grain), like a rendered facade."""
    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.integers(0, 256, (h // 16, w // 16, 3), dtype=np.uint8), (w, h),
                      interpolation=cv2.INTER_CUBIC)
    return np.clip(base.astype(np.int16) + rng.integers(-12, 13, (h, w, 3)), 0, 255).astype(np.uint8)


def test_no_raw_image_in_an_inspection_recording_and_each_decodes(tmp_path):
    rec = RerunRecorder(tmp_path, "north-wall", image_max_side=64, now=NOW)
    run_inspection(rec)
    verify(rec.path)
    ents = _entities(rec.path)
    raw = sorted(e for e, cols in ents.items() if "Image:buffer" in cols)
    assert raw == []                                    # old code: every image raw (Image:buffer)
    shown = images(rec.path, "/world/cur_cam/image")
    assert len(shown) == 4 and all(s.shape == (48, 64, 3) for s in shown)
    # a JPEG of the shown image: close to it, not a different picture
    ref = make_reference(with_depth=True)
    small = cv2.resize(ref.image, (64, 48), interpolation=cv2.INTER_AREA)
    assert np.abs(shown[0].astype(int) - small).mean() < 25


def test_reference_recording_holds_each_reference_image_once(tmp_path):
    rec = RerunRecorder(tmp_path, "apse", kind="reference", image_max_side=64, now=NOW)
    ref = make_reference(site="apse", with_depth=True)
    rec.on_phase("reference", "capturing")
    rec.on_frame("reference", Frame(ref.image, 0.0, 1))
    rec.on_frame("reference-aux", Frame(ref.aux_image, 0.1, 2))
    rec.on_reference(ref)
    verify(rec.path)
    assert len(images(rec.path, "/world/ref_cam/image")) == 1
    assert len(images(rec.path, "/world/aux_cam/image")) == 1
    ents = _entities(rec.path)
    assert "/frames/reference" not in ents and "/frames/reference-aux" not in ents   # old: a second copy each


def test_axis_positions_are_recorded_in_mm_and_deg(tmp_path):
    rec = RerunRecorder(tmp_path, "north-wall", image_max_side=64, now=NOW, axis_linear={"x": True})
    rec.set_axis_kinds({"yaw": False})
    result, _ = run_inspection(rec)
    x_mm = np.concatenate(column(rec.path, f"/{AXES_ENTITY}/x_mm", "Scalars:scalars"))
    np.testing.assert_allclose(x_mm, [r.axis_positions["x"] * 1e3 for r in result.per_iteration])
    assert not column(rec.path, f"/{AXES_ENTITY}/x", "Scalars:scalars")        # no SI curve beside it
    texts = [t for b in column(rec.path, "/log", "TextLog:text") for t in b]
    assert any("axes x_mm 100" in t for t in texts), texts


def test_an_inspection_at_640_px_stays_under_the_size_target(tmp_path):
    """Four iterations, the reference, its aux image, the final frame: what the demo records."""
    h, w = 427, 640
    ref = make_reference(with_depth=True)
    K = ref.intrinsics.K.copy()
    K[:2] *= w / ref.intrinsics.width
    ref = replace(ref, image=_photo(h, w, 1), aux_image=_photo(h, w, 2),
                  intrinsics=replace(ref.intrinsics, K=K, width=w, height=h))
    rec = RerunRecorder(tmp_path, "north-wall", image_max_side=640, now=NOW)
    from acr.daemon.observer import IterationContext
    from acr.daemon.records import InspectionResult, IterationRecord, Outcome
    from acr.estimation.geometry import Pose
    from acr.estimation.types import View

    records = []
    for i in range(4):
        r = IterationRecord(i, np.eye(3), np.array([1.0, 0, 0]), 0.01, 40, 2, Pose(np.eye(3), np.zeros(3)),
                            {"x": 0.001 * i}, 1.0, 0.3, 1.0)
        records.append(r)
        rec.on_iteration(IterationContext(r, ref, View(_photo(h, w, 10 + i), ref.features, planes=ref.planes),
                                          None, ref.depth))
    rec.on_result(InspectionResult("north-wall", "i2acr", Outcome.CONVERGED, "test", 4, 0.3, tuple(records),
                                   {}, _photo(h, w, 20), 1.0, 1.0, 1.0, 0.0, 0.1, 0.0))
    verify(rec.path)
    size = rec.path.stat().st_size
    raw = (4 + 3) * h * w * 3                           # the same images raw: 5.7 MB
    assert size <= MAX_INSPECTION_BYTES, size
    assert size < raw / 4, (size, raw)
