"""What an operator judges an inspection by, in the recording: the pose the rig moved by, the
commanded motion and axis positions, state lanes, searchable properties, the reference's id,
the layout (no empty tab, the iteration timeline), and the entry an interrupted job gets."""
from __future__ import annotations

import dataclasses

import numpy as np
from rerun.chunk import RrdReader

from acr.daemon.observer import ObserverGroup
from acr.daemon.recorder import (AXES_ENTITY, MOTION_ENTITY, PROPERTIES_NAME, RerunRecorder, append_entry,
                             blueprint)
from acr.estimation.geometry import Pose
from test_recorder import NOW, column, run_inspection, verify

MOVE_SCALE_M = 0.07          # the "refined" length, different from every S_i the records carry


class WithMovePose(ObserverGroup):
    """Hands the recorder a move pose, as daemon/inspection.py does from the policy's decision:
    the estimate's rotation with a refined length MOVE_SCALE_M (not S_i)."""

    def on_iteration(self, ctx):
        if ctx.record.commanded is not None:
            ctx = dataclasses.replace(ctx, move_pose=Pose(ctx.record.R_cur_ref, ctx.record.t_cur_ref * MOVE_SCALE_M))
        super().on_iteration(ctx)


def _props(path) -> dict:
    out: dict = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path == f"/__properties/{PROPERTIES_NAME}":
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if not name.startswith("rerun."):
                    out[name] = batch.column(name).to_pylist()[-1][0]      # the last value wins
    return out


def test_pose_used_motion_axes_states_and_properties(tmp_path):
    rec = RerunRecorder(tmp_path / "logs", "north-wall", image_max_side=64, now=NOW, close_on_result=False)
    result, _ = run_inspection(WithMovePose(rec))
    rec.log_state("daemon", "idle")
    rec.set_properties(result_id="000007-20261214T043005Z", reference_id="000002-20261201T100000Z")
    rec.close()
    assert "verified" in verify(rec.path)
    records = result.per_iteration
    # world/cur_cam: T_ref_cur = inverse of the pose used for the move (length 0.07 m, not S_i),
    # and on the last iteration (no move) the estimate scaled by its S_i
    tr = [np.asarray(t).reshape(3) for t in column(rec.path, "/world/cur_cam", "Transform3D:translation")]
    for r, t in zip(records, tr):
        length = MOVE_SCALE_M if r.commanded is not None else r.scale_m
        expect = Pose(r.R_cur_ref, r.t_cur_ref * length).inverse().t
        assert np.allclose(t, expect, atol=1e-9), (r.index, t, expect)
    # commanded motion per iteration with a move: |t| in mm and the angle in degrees, from T_ee_new
    moved = [r for r in records if r.commanded is not None]
    got_mm = np.concatenate(column(rec.path, f"/{MOTION_ENTITY}/translation_mm", "Scalars:scalars"))
    assert np.allclose(got_mm, [np.linalg.norm(r.commanded.t) * 1e3 for r in moved])
    got_deg = np.concatenate(column(rec.path, f"/{MOTION_ENTITY}/rotation_deg", "Scalars:scalars"))
    assert np.allclose(got_deg, [np.degrees(r.commanded.rotation_angle()) for r in moved])
    assert column(rec.path, f"/{MOTION_ENTITY}/translation_mm", "iteration") == [r.index for r in moved]
    # axis positions where each image was taken, every iteration
    assert np.allclose(np.concatenate(column(rec.path, f"/{AXES_ENTITY}/x", "Scalars:scalars")),
                       [r.axis_positions["x"] for r in records])
    # state lanes
    phases = [s[0] for s in column(rec.path, "/states/phase", "StateChange:state")]
    assert phases == ["approach"]
    assert [s[0] for s in column(rec.path, "/states/daemon", "StateChange:state")] == ["idle"]
    # properties for search
    props = _props(rec.path)
    assert props == {"site": "north-wall", "kind": "inspection", "outcome": "converged",
                     "iterations": result.iterations, "afd_px": result.afd_px,
                     "result_id": "000007-20261214T043005Z", "reference_id": "000002-20261201T100000Z"}


def test_reference_recording_is_labelled_with_its_id(tmp_path):
    rec = RerunRecorder(tmp_path / "logs", "north-wall", kind="reference", image_max_side=64, now=NOW,
                        close_on_result=False)
    rec.label_reference("000003-20261214T043010Z")
    rec.close()
    assert "verified" in verify(rec.path)
    assert _props(rec.path)["reference_id"] == "000003-20261214T043010Z"
    names = [n[0] for n in column(rec.path, "/__properties", "RecordingInfo:name") if n]
    assert names[-1] == f"{rec.path.stem} (reference 000003-20261214T043010Z)"
    texts = [t for b in column(rec.path, "/log", "TextLog:text") for t in b]
    assert "stored as reference 000003-20261214T043010Z of site north-wall" in texts


def test_layout_has_no_empty_tab_and_pins_the_iteration_timeline():
    bp = blueprint("inspection")
    assert bp.time_panel is not None and bp.time_panel.timeline == "iteration"

    def origins(item) -> list[str]:
        if hasattr(item, "contents") and isinstance(item.contents, (list, tuple)):
            return [o for c in item.contents for o in origins(c)]
        return [str(getattr(item, "origin", ""))]

    shown = origins(bp.root_container)
    assert "frames/initial" not in shown                     # the procedure never logs it
    assert {"states", "motion/commanded", "axes", "log"} <= set(shown)


def test_interrupted_recording_gets_an_aborted_at_restart_entry(tmp_path):
    rec = RerunRecorder(tmp_path / "logs", "north-wall", image_max_side=64, now=NOW)
    run_inspection(rec, n_iter=2)
    text = "aborted at restart: the inspecting of job 4 was interrupted after iteration 1"
    assert append_entry(rec.path, text, iteration=2, state="aborted at restart")
    assert "verified" in verify(rec.path)
    assert [r.recording_id for r in RrdReader(str(rec.path)).recordings()] == [rec.path.stem]
    texts = [t for b in column(rec.path, "/log", "TextLog:text") for t in b]
    assert texts[-1] == text
    assert [s[0] for s in column(rec.path, "/states/daemon", "StateChange:state")] == ["aborted at restart"]
    assert len(RrdReader(str(rec.path)).blueprints()) == 1    # the layout survives the merge
    assert not append_entry(tmp_path / "logs" / "missing.rrd", text, iteration=0)
