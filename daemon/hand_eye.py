"""The rig's hand-eye X = T_ee_cam in the daemon: calibration on purpose and the learned one kept.

Kept: an i2acr-he inspection starts from the newest stored estimate (``load_stored_hand_eye``)
and, when it ends with a usable one, stores it (``keep_learned_hand_eye``), with a remount the
policy detected reported; other policies leave the store alone.

Calibration (``acr rig calibrate-hand-eye``): planned stage motions in front of any textured,
static scene, under one light.

From the home pose h (where the rig stands): image I_h; one pure translation of the end effector
(``translation_m``, ee frame) gives a translation pair and the metric depth of I_h's keypoints
(as the reference's aux pair does); then one rotation of ``rotation_rad`` about each ee axis
(x, y, z), each from h and back: the camera motion A_k = T_cam_h_cam_k is RANSAC PnP of I_k
against I_h's metric keypoints, the hand motion B_k the commanded one. The pairs go to
estimation/hand_eye.py's estimator without a prior. A motion the rig refuses (travel limits)
is skipped and reported; fewer than two rotations left is an error.

Frames: X = T_ee_cam; motions T_ee_new (new ee pose in the home ee frame). The rig returns home
after every motion and at the end (also on an error, when it can).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from acr.drivers.errors import DriverError, LimitError
from acr.drivers.rig import Rig
from acr.estimation.errors import EstimationError, TooFewFeaturesError
from acr.estimation.features import FeatureConfig, extract_features, match_features
from acr.estimation.geometry import Pose, rotvec_to_R
from acr.estimation.hand_eye import HandEyeEstimate, MotionPair, TranslationPair, estimate_hand_eye, usable_hand_eye
from acr.estimation.scale import metric_pose_pnp

from .errors import CorruptBundleError, DaemonError, StoreError
from .records import InspectionResult
from .inspection import AUX_MATCH, _pair_depth

log = logging.getLogger(__name__)

# Defaults (our choice): 30 mm gives ~10 px of parallax at 3 m with f = 1000 px, enough depth for
# PnP; 4 deg fixes a rotation axis to ~0.15 deg with 0.01 deg of rotation noise (hand_eye.py)
# while the view still overlaps by ~90 % at 50 deg field of view.
CALIBRATION_TRANSLATION_M = (0.03, 0.0, 0.0)
CALIBRATION_ROTATION_RAD = math.radians(4.0)
MIN_ROTATIONS = 2
# A kept estimate never claims better than this (1 sigma): a mount settles and creeps between
# monthly inspections, so one inspection's posterior must not freeze the next (our choice).
KEPT_MIN_ROTATION_SIGMA_RAD = math.radians(0.1)
KEPT_MIN_TRANSLATION_SIGMA_M = 3e-3


class HandEyeCalibrationError(DaemonError):
    """The planned motions did not give a usable hand-eye (too few pairs, refused motions)."""

    default_hint = "use a textured, static scene that fills the view, or allow larger rotations (--rotation-deg)"


@dataclass(frozen=True)
class CalibrationConfig:
    translation_m: tuple[float, float, float] = CALIBRATION_TRANSLATION_M
    rotation_rad: float = CALIBRATION_ROTATION_RAD
    features: FeatureConfig = FeatureConfig()
    capture_timeout_s: float = 30.0
    move_timeout_s: float = 120.0

    def __post_init__(self) -> None:
        if not 5e-3 <= float(np.linalg.norm(self.translation_m)) <= 0.2:
            raise HandEyeCalibrationError("calibration translation must be 5-200 mm long")
        if not math.radians(0.5) <= self.rotation_rad <= math.radians(15.0):
            raise HandEyeCalibrationError("calibration rotation must be 0.5-15 deg")


def calibrate_hand_eye(rig: Rig, config: CalibrationConfig = CalibrationConfig()) -> tuple[HandEyeEstimate, dict]:
    """Run the plan on ``rig``; returns the estimate and a report (per motion: what was done).

    Raises HandEyeCalibrationError, or the DriverError that stopped the rig."""
    intr = rig.intrinsics
    home = rig.axis_positions()
    report: dict = {"motions": [], "skipped": []}
    try:
        img_h = rig.capture(timeout=config.capture_timeout_s).image
        t_ee = np.asarray(config.translation_m, dtype=np.float64)
        rig.move_relative(Pose(np.eye(3), t_ee), timeout=config.move_timeout_s)
        img_t = rig.capture(timeout=config.capture_timeout_s).image
        rig.move_axes(home, timeout=config.move_timeout_s)
        feat_h = extract_features(img_h, intr, config.features)
        feat_t = extract_features(img_t, intr, config.features)
        try:
            depth, t_dir = _pair_depth(feat_h, feat_t, intr, float(np.linalg.norm(t_ee)), "calibration")
        except EstimationError as exc:
            raise HandEyeCalibrationError(f"hand-eye calibration: no depth from the translation ({exc})") from None
        translations = [TranslationPair(t_ee, -t_dir)]        # X_t = X_h + t_dir S: camera moved by -t_dir S
        motions: list[MotionPair] = []
        for axis_name, axis in (("x", (1.0, 0.0, 0.0)), ("y", (0.0, 1.0, 0.0)), ("z", (0.0, 0.0, 1.0))):
            B = Pose(rotvec_to_R(np.asarray(axis) * config.rotation_rad), np.zeros(3))
            try:
                rig.move_relative(B, timeout=config.move_timeout_s)
            except LimitError as exc:
                report["skipped"].append({"rotation_about": axis_name, "reason": str(exc)})
                continue
            img_k = rig.capture(timeout=config.capture_timeout_s).image
            rig.move_axes(home, timeout=config.move_timeout_s)
            feat_k = extract_features(img_k, intr, config.features)
            m = match_features(feat_h, feat_k, AUX_MATCH)
            try:
                if len(m) < 8:
                    raise TooFewFeaturesError(f"{len(m)} matches")
                R, t, n = metric_pose_pnp(feat_h.points[m.idx_a], feat_k.points[m.idx_b], intr.K,
                                          depth.lookup(m.idx_a))
            except EstimationError as exc:
                report["skipped"].append({"rotation_about": axis_name, "reason": f"no camera motion: {exc}"})
                continue
            A = Pose(R, t).inverse()                        # T_cam_k_cam_h -> T_cam_h_cam_k
            motions.append(MotionPair(B, A))
            report["motions"].append({"rotation_about": axis_name, "matches": len(m), "pnp_inliers": n,
                                      "camera_rotation_deg": math.degrees(A.rotation_angle()),
                                      "camera_translation_mm": float(np.linalg.norm(A.t)) * 1e3})
    except DriverError:
        rig.stop()
        raise
    finally:
        try:
            if rig.axis_positions() != home:
                rig.move_axes(home, timeout=config.move_timeout_s)
        except DriverError as exc:       # the first error is the one reported
            log.warning("hand-eye calibration: could not return home: %s", exc)
    if len(motions) < MIN_ROTATIONS:
        raise HandEyeCalibrationError(f"hand-eye calibration: {len(motions)} usable rotations, need {MIN_ROTATIONS} "
                                      f"({'; '.join(s['reason'] for s in report['skipped']) or 'none skipped'})")
    est = estimate_hand_eye(translations, motions)
    ok, why = usable_hand_eye(est)
    if not ok:
        raise HandEyeCalibrationError(f"hand-eye calibration: {why}")
    report.update(residuals_sigma=list(est.residuals), reason=why)
    return est, report


def calibrate_and_store(rig: Rig, store, features: FeatureConfig, fields: dict) -> dict:
    """The ``rig_calibrate_hand_eye`` request: fields ``translation_mm`` (3 numbers, ee frame),
    ``rotation_deg``, ``capture_timeout_s``/``move_timeout_s``; the estimate is stored as the
    rig's hand-eye (source "calibrated") and returned with its id and the report."""
    from .errors import RequestError

    try:
        t_mm = fields.get("translation_mm", [v * 1e3 for v in CALIBRATION_TRANSLATION_M])
        t_m = tuple(float(v) * 1e-3 for v in t_mm)
        rot = math.radians(float(fields.get("rotation_deg", math.degrees(CALIBRATION_ROTATION_RAD))))
        if len(t_m) != 3 or not all(math.isfinite(v) for v in (*t_m, rot)):
            raise ValueError("not finite")
    except (TypeError, ValueError) as exc:
        raise RequestError(f"rig_calibrate_hand_eye: translation_mm must be 3 numbers and rotation_deg a number ({exc})") \
            from None
    config = CalibrationConfig(translation_m=t_m, rotation_rad=rot, features=features,
                               capture_timeout_s=float(fields.get("capture_timeout_s", 30.0)),
                               move_timeout_s=float(fields.get("move_timeout_s", 120.0)))
    est, report = calibrate_hand_eye(rig, config)
    doc = {**est.to_dict(), "source": "calibrated", "report": report}
    he_id = store.save_hand_eye(doc)
    return {"hand_eye_id": he_id, **doc}


def load_stored_hand_eye(store) -> tuple[HandEyeEstimate | None, str]:
    """(newest stored estimate or None, a problem to report or ""). A corrupt or malformed
    record is reported and not used: X is then learned again (nothing is deleted)."""
    try:
        found = store.load_hand_eye()
        if found is None:
            return None, ""
        he_id, doc = found
        return HandEyeEstimate.from_dict(doc), ""
    except (CorruptBundleError, StoreError) as exc:
        return None, f"stored hand-eye not used ({exc.message}); learning it again"
    except EstimationError as exc:
        return None, f"stored hand-eye {he_id} not used ({exc}); learning it again"


def keep_learned_hand_eye(store, result: InspectionResult, result_id: str) -> list[str]:
    """Store the estimate an i2acr-he inspection ended with, when learned from pairs of this run
    and consistent with them (usable or not yet: the next inspection adds its pairs to it);
    returns event notes (the remount, the stored id)."""
    he = result.hand_eye
    if not he or "final" not in he:
        return []
    notes = []
    if he.get("remounted"):
        notes.append(f"hand-eye remount detected in {result.site}/{result_id}: {he.get('remount_reason', '')}")
    final = he["final"]
    if not he.get("final_consistent") or int(final.get("n_motion_pairs", 0)) == 0:
        return notes
    est = HandEyeEstimate.from_dict(final)
    floor = np.diag([KEPT_MIN_ROTATION_SIGMA_RAD ** 2] * 3 + [KEPT_MIN_TRANSLATION_SIGMA_M ** 2] * 3)
    kept = HandEyeEstimate(est.X, np.asarray(est.cov) + floor, est.n_translation_pairs, est.n_motion_pairs,
                           est.rms, est.method)
    try:
        he_id = store.save_hand_eye({**kept.to_dict(), "source": "learned", "site": result.site,
                                     "result_id": result_id, "remounted": bool(he.get("remounted"))})
    except StoreError as exc:
        return notes + [f"learned hand-eye not stored: {exc.message}"]
    return notes + [f"hand-eye {he_id} learned in {result.site}/{result_id} "
                    f"({math.degrees(kept.sigma_rot_rad):.2f} deg, {kept.sigma_t_m * 1e3:.1f} mm)"]
