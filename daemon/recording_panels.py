"""The panels of a recording (parts of ``RerunRecorder``, daemon/recorder.py, which holds the
streams, the lock and the state they use): ``CameraPanels`` the cameras, images, planes,
matches, depth and per-iteration metrics and motion; ``ResultPanels`` the change map and the
result. Each hook runs its ``_name`` under ``RerunRecorder._guard`` (never raises)."""
from __future__ import annotations

import math
from collections.abc import Mapping

import cv2
import numpy as np
import rerun as rr

from acr.estimation.camera_model import Intrinsics
from acr.estimation.depth import ReferenceDepth
from acr.estimation.geometry import Pose
from acr.estimation.types import Features, PlaneSegmentation

from .observer import IterationContext
from .records import InspectionResult, Outcome, ReferenceData
from .recording_layout import (
    AXES_ENTITY, CHANGED_BGRA, CHANGES_ENTITY, FRUSTUM_DEPTH_M, MATCH_RADIUS_PX, MOTION_ENTITY,
    NOMINAL_TRANSLATION_M, REFERENCE_ROLES, REGION_COLOURS, class_ids, encoded_image,
)


class CameraPanels:
    """A part of ``RerunRecorder``: the cameras, images and per-iteration panels."""

    def _display_size(self, h: int, w: int) -> tuple[int, int]:
        f = min(1.0, self.image_max_side / max(h, w))
        return max(1, round(h * f)), max(1, round(w * f))

    def _scaled(self, image: np.ndarray) -> tuple[np.ndarray, float]:
        """The image as shown and its scale: shown width / full width (what Intrinsics.scaled uses)."""
        h, w = image.shape[:2]
        hs, ws = self._display_size(h, w)
        if (hs, ws) != (h, w):
            image = cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA)
        return image, ws / w

    def _log_camera(self, entity: str, image: np.ndarray, intr: Intrinsics | None,
                    planes: PlaneSegmentation | None, static: bool = False, with_image: bool = True) -> float:
        """Image (+ Pinhole, + plane labels resampled to the displayed image). Returns the scale."""
        small, f = self._scaled(image)
        h, w = small.shape[:2]
        if intr is not None:
            K = intr.scaled(w / intr.width).K if intr.width != w else intr.K   # = f when image is full-res
            self._log(entity, rr.Pinhole(image_from_camera=K, resolution=[w, h], camera_xyz=rr.ViewCoordinates.RDF,
                                            image_plane_distance=FRUSTUM_DEPTH_M), static=static)
        if with_image and not (static and self._static_images.get(f"{entity}/image") is image):
            self._log(f"{entity}/image", encoded_image(small), static=static)
        if planes is not None and planes.labels.size:
            labels = cv2.resize(class_ids(planes.labels), (w, h), interpolation=cv2.INTER_NEAREST)
            self._log(f"{entity}/planes", rr.SegmentationImage(labels, opacity=0.35, draw_order=1.0), static=static)
        return f

    def _log_points(self, entity: str, features: Features, idx: np.ndarray, f: float,
                    class_ids: np.ndarray, static: bool = False) -> None:
        xy = (features.keypoints[idx] + 0.5) * f - 0.5
        self._log(entity, rr.Points2D(xy, class_ids=class_ids, radii=MATCH_RADIUS_PX, draw_order=2.0), static=static)

    # ---------------------------------------------------------------- observer hooks

    def on_phase(self, phase: str, detail: str = "") -> None:
        self._guard("on_phase", self._event, f"phase: {phase}" + (f" ({detail})" if detail else ""), "INFO")
        self._guard("on_phase", self._state, "phase", phase)

    def on_frame(self, role: str, frame) -> None:
        # Iteration frames arrive again in on_iteration with their features; log them once there.
        if role == "iteration":
            return
        self._guard("on_frame", self._frame, role, frame)

    def _frame(self, role: str, frame) -> None:
        self._final_logged = self._final_logged or role == "final"
        self._at(self._last_iteration)
        image = np.asarray(frame.image)
        small, _ = self._scaled(image)
        camera = REFERENCE_ROLES.get(role)
        if camera is not None:
            # where on_reference shows it (under its camera): the same array is logged once
            entity = f"{camera}/image"
            self._log(entity, encoded_image(small), static=True)
            self._static_images[entity] = frame.image
        else:
            self._log(f"frames/{role}", encoded_image(small))
        self._log("log", rr.TextLog(f"frame {role}: seq {frame.sequence}, exposure {frame.exposure_s * 1e3:.2f} ms",
                                        level="DEBUG"))

    def on_reference(self, reference: ReferenceData) -> None:
        self._guard("on_reference", self._reference, reference)
        if self.kind == "reference" and self._close_on_result:
            self.close()

    def _reference(self, ref: ReferenceData) -> None:
        self._ref_logged = True
        self._at(0)
        f = self._log_camera("world/ref_cam", ref.image, ref.intrinsics, ref.planes, static=True)
        n = len(ref.features)
        labels = ref.planes.label_of(ref.features.keypoints) if ref.planes is not None else np.zeros(n, np.int64)
        self._log_points("world/ref_cam/features", ref.features, np.arange(n), f, class_ids(labels), static=True)
        t = np.asarray(ref.aux_translation_ee, dtype=np.float64).reshape(3)
        self._log("world/aux_cam", rr.Transform3D(translation=t, mat3x3=np.eye(3)), static=True)
        # the aux image itself only in the reference's own recording: an inspection shows its frustum
        self._log_camera("world/aux_cam", ref.aux_image, ref.intrinsics, None, static=True,
                         with_image=self.kind == "reference")
        if ref.depth is not None:
            self._depth(ref, ref.depth, static=True)
        self._log("log", rr.TextLog(
            f"reference {ref.meta.get('reference_id', '(new)')}: {n} features, "
            f"{ref.planes.n_planes if ref.planes is not None else 0} planes, "
            f"aux stage translation {np.linalg.norm(t) * 1e3:.1f} mm", level="INFO"))
        self._flush()

    def _depth(self, ref: ReferenceData, depth: ReferenceDepth, static: bool = False) -> None:
        """Back-project the keypoint depth (metres along z) through the full-res K: reference frame."""
        idx = np.asarray(depth.idx, dtype=np.int64)
        uv1 = np.column_stack([depth.pts, np.ones(len(depth))])
        X_ref = (uv1 @ ref.intrinsics.K_inv.T) * depth.depth[:, None]
        labels = ref.planes.label_of(ref.features.keypoints[idx]) if ref.planes is not None else np.zeros(idx.size)
        self._log("world/depth", rr.Points3D(X_ref, class_ids=class_ids(labels), radii=0.01), static=static)

    def on_iteration(self, ctx: IterationContext) -> None:
        self._guard("on_iteration", self._iteration, ctx)

    def _iteration(self, ctx: IterationContext) -> None:
        rec, ref, view, est = ctx.record, ctx.reference, ctx.cur_view, ctx.estimate
        if not self._ref_logged:      # the procedure may not call on_reference: log it once here
            self._reference(ref)
        self._last_iteration = rec.index
        self._at(rec.index)
        T_cur_ref, pose_text = self._pose_shown(ctx)
        T_ref_cur = T_cur_ref.inverse()
        self._log("world/cur_cam", rr.Transform3D(translation=T_ref_cur.t, mat3x3=T_ref_cur.R))
        f_cur = self._log_camera("world/cur_cam", view.image, ref.intrinsics, view.planes)
        f_ref = self._display_size(*ref.image.shape[:2])[1] / ref.image.shape[1]
        if est is not None and len(est.inlier_ref_idx):
            ri = np.asarray(est.inlier_ref_idx, dtype=np.int64)
            ci = np.asarray(est.inlier_cur_idx, dtype=np.int64)
            if ref.planes is not None:
                labels = ref.planes.label_of(ref.features.keypoints[ri])
            elif view.planes is not None:
                labels = view.planes.label_of(view.features.keypoints[ci])
            else:
                labels = np.zeros(ri.size, np.int64)
            cls = class_ids(labels)
            self._log_points("world/ref_cam/matches", ref.features, ri, f_ref, cls)
            self._log_points("world/cur_cam/matches", view.features, ci, f_cur, cls)
        else:
            self._log("world/ref_cam/matches", rr.Clear(recursive=False))
            self._log("world/cur_cam/matches", rr.Clear(recursive=False))
        if ctx.depth is not None:
            self._depth(ref, ctx.depth)
        if np.isfinite(rec.scale_m):
            self._log("metrics/scale_m", rr.Scalars(float(rec.scale_m)))
        # One AFD entry per iteration, NaN (a gap in the plot) where the procedure skipped it
        # (afd_every_iteration off): readers count iterations on this entity.
        self._log("metrics/afd_px", rr.Scalars(float(rec.afd_px)))
        self._log("metrics/n_matches", rr.Scalars(float(rec.n_matches)))
        if rec.true_error_mm is not None:
            self._log("metrics/error/position_mm", rr.Scalars(float(rec.true_error_mm)))
            self._log("metrics/error/rotation_deg", rr.Scalars(float(rec.true_error_deg)))
        he_text = self._hand_eye(rec.hand_eye)
        motion_text = self._motion(rec)
        if ref.meta.get("reference_id") and "reference_id" not in self._properties:
            self._set_properties(reference_id=str(ref.meta["reference_id"]))
        s_text = f"S={rec.scale_m * 1e3:.1f} mm" if np.isfinite(rec.scale_m) else \
            f"S unknown (drawn {NOMINAL_TRANSLATION_M * 1e3:.0f} mm)"
        rot_deg = np.degrees(T_cur_ref.rotation_angle())
        afd_text = f"AFD {rec.afd_px:.2f} px" if np.isfinite(rec.afd_px) else "AFD not computed"
        self._log("log", rr.TextLog(
            f"iteration {rec.index}: {rec.n_matches} matches on {rec.planes} planes, {afd_text}, "
            f"{s_text}, rotation {rot_deg:.3f} deg, compute {rec.compute_seconds:.2f} s, motion {rec.motion_seconds:.2f} s"
            + f"; {pose_text}; {motion_text}" + he_text + (f" - {rec.note}" if rec.note else ""), level="INFO"))
        self._flush()

    def _pose_shown(self, ctx: IterationContext) -> tuple[Pose, str]:
        """world/cur_cam's T_cur_ref (X_cur = R X_ref + t, metres): the metric pose the policy moved
        by (after its scale refinement / PnP cross-check) when there was a move; else the raw
        estimate with its direction scaled by S_i (or NOMINAL_TRANSLATION_M when S is unknown)."""
        if ctx.move_pose is not None:
            return ctx.move_pose, "camera: the pose used for the move"
        rec = ctx.record
        scale = rec.scale_m if np.isfinite(rec.scale_m) else NOMINAL_TRANSLATION_M
        return (Pose(rec.R_cur_ref, np.asarray(rec.t_cur_ref, dtype=np.float64) * scale),
                "camera: the estimate scaled by S (no move)")

    def _motion(self, rec) -> str:
        """The commanded T_ee_new (new ee pose in the current ee frame) and the axis positions
        where this iteration's image was taken (mm / deg; SI for an axis of unknown kind), as
        curves and a text fragment."""
        shown = self._edge_positions(rec.axis_positions)
        for key, value in shown.items():
            self._log(f"{AXES_ENTITY}/{key}", rr.Scalars(value))
        if rec.commanded is None:
            return "no motion commanded"
        t_mm = np.asarray(rec.commanded.t, dtype=np.float64) * 1e3
        rot_deg = float(np.degrees(rec.commanded.rotation_angle()))
        self._log(f"{MOTION_ENTITY}/translation_mm", rr.Scalars(float(np.linalg.norm(t_mm))))
        self._log(f"{MOTION_ENTITY}/rotation_deg", rr.Scalars(rot_deg))
        return (f"commanded T_ee_new t [{', '.join(f'{v:.2f}' for v in t_mm)}] mm, rotation {rot_deg:.3f} deg"
                + "; axes " + ", ".join(f"{n} {v:.6g}" for n, v in shown.items()))

    def _edge_positions(self, q: Mapping[str, float]) -> dict[str, float]:
        """SI axis positions keyed ``<axis>_mm`` / ``<axis>_deg`` (daemon/rig_control.py's keys)."""
        out: dict[str, float] = {}
        for name, value in q.items():
            linear = self._axis_linear.get(name)
            if linear is None:
                out[name] = float(value)
            else:
                out[f"{name}_mm" if linear else f"{name}_deg"] = float(value) * 1e3 if linear else math.degrees(value)
        return out

    def _hand_eye(self, he: dict | None) -> str:
        """i2acr-he: the X this iteration's motion used and the estimate's 1-sigma, as scalars
        (metrics/hand_eye/*) and a text fragment; nothing for policies with X = I."""
        if not he:
            return ""
        est = he.get("estimate") or {}
        rv = est.get("rotvec_deg", he["rotvec_deg"])
        t_mm = est.get("t_mm", he["t_mm"])
        self._log("metrics/hand_eye/rotation_deg", rr.Scalars(float(np.linalg.norm(rv))))
        self._log("metrics/hand_eye/translation_mm", rr.Scalars(float(np.linalg.norm(t_mm))))
        if "sigma_rot_deg" in est:
            self._log("metrics/hand_eye/sigma_rotation_deg", rr.Scalars(float(est["sigma_rot_deg"])))
            self._log("metrics/hand_eye/sigma_translation_mm", rr.Scalars(float(est["sigma_t_mm"])))
        return (f", hand-eye {he['source']} (estimate rotvec [{', '.join(f'{v:.2f}' for v in rv)}] deg, "
                f"t [{', '.join(f'{v:.0f}' for v in t_mm)}] mm"
                + (f", 1 sigma {est['sigma_rot_deg']:.2f} deg / {est['sigma_t_mm']:.0f} mm)" if "sigma_rot_deg" in est
                   else ")"))



class ResultPanels:
    """A part of ``RerunRecorder``: the change map and the result (uses ``CameraPanels._scaled``)."""

    def on_changes(self, reference: ReferenceData, final_image, changes) -> None:
        self._guard("on_changes", self._changes, reference, np.asarray(final_image), changes)

    def _changes(self, ref: ReferenceData, final: np.ndarray, changes) -> None:
        """In the reference image as shown (world/ref_cam, image_max_side): the final image and the
        maps are warped back by H_cur_ref^-1 at full resolution (the maps live in the final
        image's frame), then downscaled like every image here; a changed pixel stays visible in
        the shown map however small (any changed pixel in its footprint), the outlines are
        scaled as the matches are. The reference itself is world/ref_cam/image, logged once."""
        if not self._ref_logged:
            self._reference(ref)
        self._at(self._last_iteration + 1)
        h, w = ref.image.shape[:2]
        H_ref_cur = np.linalg.inv(np.asarray(changes.H_cur_ref, np.float64))

        def back(img: np.ndarray, interp: int) -> np.ndarray:
            return self._scaled(cv2.warpPerspective(img, H_ref_cur, (w, h), flags=interp))[0]

        c = CHANGES_ENTITY
        aligned = back(final, cv2.INTER_LINEAR)
        f = self._scaled(ref.image)[1]
        self._log(f"{c}/current_aligned", encoded_image(aligned))
        grey = (lambda x: x if x.ndim == 2 else cv2.cvtColor(x, cv2.COLOR_BGR2GRAY))
        self._log(f"{c}/difference", encoded_image(cv2.absdiff(grey(self._scaled(ref.image)[0]), grey(aligned))))
        prob = back(np.round(changes.probability * 255).astype(np.uint8), cv2.INTER_LINEAR)
        self._log(f"{c}/probability", encoded_image(prob, draw_order=0.5))
        changed = back(changes.changed.astype(np.uint8) * 255, cv2.INTER_NEAREST) > 0
        overlay = np.zeros(changed.shape + (4,), np.uint8)
        overlay[changed] = CHANGED_BGRA
        self._log(f"{c}/map", encoded_image(overlay, lossless=True, draw_order=1.0))
        regions = changes.regions
        if regions:
            strips = [(np.vstack([r.polygon_ref_px, r.polygon_ref_px[:1]]) + 0.5) * f - 0.5 for r in regions]
            self._log(f"{c}/regions", rr.LineStrips2D(
                strips, colors=[REGION_COLOURS.get(r.status, REGION_COLOURS[""]) for r in regions],
                labels=[f"{r.id}: {r.area_px:.0f} px" + (f", {r.area_mm2:.1f} mm^2" if r.area_mm2 is not None else "")
                        for r in regions], radii=1.0, draw_order=3.0))
        else:
            self._log(f"{c}/regions", rr.Clear(recursive=False))
        reg = changes.registration
        how = "" if reg is None else f", registered by {reg.method.value} (confidence {reg.confidence:.2f})" + \
            (f": {reg.warning}" if reg.warning else "")
        self._log("log", rr.TextLog(
            f"changes: {len(regions)} regions, {100 * changes.changed_fraction():.3f} % of the image changed, "
            f"{100 * float(changes.comparable.mean()):.1f} % comparable{how}, {changes.seconds:.2f} s",
            level="WARN" if reg is not None and reg.warning else "INFO"))
        self._flush()

    def on_result(self, result: InspectionResult) -> None:
        self._guard("on_result", self._result, result)
        if self._close_on_result:
            self.close()
        else:
            self._guard("on_result", self._flush)

    def _result(self, result: InspectionResult) -> None:
        # After the last iteration, so per-iteration entities keep one entry per iteration.
        self._last_iteration = max(self._last_iteration + 1, result.iterations)
        self._at(self._last_iteration)       # later events (the daemon's last transitions) land here too
        if result.final_image is not None and not self._final_logged:
            small, _ = self._scaled(np.asarray(result.final_image))
            self._log("frames/final", encoded_image(small))
        self._set_properties(outcome=result.outcome.value, iterations=int(result.iterations),
                             afd_px=float(result.afd_px) if np.isfinite(result.afd_px) else None)
        level = {Outcome.CONVERGED: "INFO", Outcome.NOT_CONVERGED: "WARN", Outcome.ABORTED: "WARN",
                 Outcome.DIVERGED: "ERROR", Outcome.FAILED: "ERROR"}[result.outcome]
        err = "" if result.final_error_mm is None else \
            f", remaining error {result.final_error_mm:.2f} mm / {result.final_error_deg:.3f} deg"
        self._log("log", rr.TextLog(
            f"result: {result.outcome.value} after {result.iterations} iterations ({result.reason}); "
            f"AFD {result.afd_px:.2f} px{err}; rig {result.sim_seconds:.1f} s, compute {result.compute_seconds:.1f} s",
            level=level))
