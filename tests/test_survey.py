"""The reference survey (estimation/survey.py, daemon/survey_capture.py) against synthetic ground
truth: four textured planes (tests/planar_scene.py: a facade, a recessed bay tilted 8 deg, a side
wall at 40 deg, the ground), views after pure camera translations seen through an unknown hand-eye
rotation; the reference bundle keeps the survey, and old (schema 1) bundles still load."""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from acr.daemon.errors import CorruptBundleError
from acr.daemon.inspection import InspectionConfig, capture_reference
from acr.daemon.observer import InspectionObserver
from acr.daemon.store import ReferenceStore
from acr.drivers.errors import LimitError
from acr.drivers.rig import Frame, MoveReport, Rig
from acr.estimation.features import FeatureConfig, extract_features
from acr.estimation.geometry import Pose
from acr.estimation.survey import SurveyConfig, SurveyView, build_survey, plan_baselines
from acr.estimation.survey_geometry import rotation_from_directions
from planar_scene import building, default_intrinsics, render

INTR = default_intrinsics(480, 320, 50.0)
FEATURES = FeatureConfig(working_max_side=480, max_features=3000)
R_CAM_EE = cv2.Rodrigues(np.radians([3.0, -5.0, 2.0]))[0]      # the hand-eye rotation, unknown to the survey
PLANES = building(0, distance=3.0)


def _true_depth(points_px: np.ndarray, labels) -> np.ndarray:
    lab = labels.label_of(points_px)
    u = np.c_[points_px, np.ones(len(points_px))] @ np.linalg.inv(INTR.K).T
    D = np.full(len(points_px), np.nan)
    for k, p in enumerate(PLANES, 1):
        D[lab == k] = p.d / (u[lab == k] @ p.normal)
    return D


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return np.count_nonzero(a & b) / max(np.count_nonzero(a | b), 1)


def _best_ious(survey, true_labels) -> list[float]:
    pred = cv2.resize(survey.labels.astype(np.int32), (INTR.width, INTR.height), interpolation=cv2.INTER_NEAREST)
    true = cv2.resize(true_labels.labels.astype(np.int32), (INTR.width, INTR.height), interpolation=cv2.INTER_NEAREST)
    return [max([_iou(true == k, pred == p) for p in range(1, pred.max() + 1)] or [0.0]) for k in range(1, len(PLANES) + 1)]


@pytest.fixture(scope="module")
def scene():
    ref, labels = render(PLANES, INTR, np.eye(3), np.zeros(3))
    f_ref = extract_features(ref, INTR, FEATURES)
    views = []
    for k, t_ee in enumerate([np.array([0.04, 0.0, 0.0])] + plan_baselines(3.0, SurveyConfig())):
        img, _ = render(PLANES, INTR, np.eye(3), R_CAM_EE @ t_ee, seed=k + 1)
        views.append(SurveyView(img, extract_features(img, INTR, FEATURES), t_ee))
    return ref, labels, f_ref, views


@pytest.fixture(scope="module")
def survey(scene):
    ref, _, f_ref, views = scene
    return build_survey(ref, f_ref, views, INTR)


def test_baselines_follow_the_distance_up_to_the_travel():
    cfg = SurveyConfig(views=4, max_baseline_m=0.2)
    assert np.linalg.norm(plan_baselines(3.0, cfg)[0]) == pytest.approx(0.1)      # distance / 30
    assert np.linalg.norm(plan_baselines(10.0, cfg)[0]) == pytest.approx(0.2)     # capped by the travel
    assert len(plan_baselines(3.0, SurveyConfig(views=6))) == 6


def test_survey_recovers_the_hand_eye_rotation_and_the_view_translations(survey):
    err = np.degrees(np.linalg.norm(cv2.Rodrigues(survey.R_cam_ee @ R_CAM_EE.T)[0]))
    assert err < 0.3
    for t_cam, t_ee in zip(survey.t_cam_m, survey.t_ee_m):
        assert np.linalg.norm(t_cam) == pytest.approx(np.linalg.norm(t_ee), rel=1e-9)   # the stage's length
        assert np.linalg.norm(t_cam - R_CAM_EE @ t_ee) < 0.006 * np.linalg.norm(t_ee)


def test_rotation_from_one_line_of_directions_is_refused():
    d = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    assert rotation_from_directions(d, d, np.ones(2)) is None


def test_survey_planes_match_the_true_surfaces(survey, scene):
    _, labels, _, _ = scene
    assert min(_best_ious(survey, labels)) >= 0.7                                  # all four surfaces
    normals = [p.normal for p in PLANES]
    for pl in survey.planes[:4]:
        ang = min(math.degrees(math.acos(min(1.0, abs(float(pl.normal @ n))))) for n in normals)
        assert ang < 1.0
    assert len(survey.planes) <= 5


def test_survey_depth_is_dense_metric_and_its_sigma_honest(survey, scene):
    _, labels, _, _ = scene
    pts, D, S = survey.sample(4.0)
    Dt = _true_depth(pts, labels)
    ok = np.isfinite(Dt)
    assert ok.mean() > 0.95 and len(pts) > 0.9 * (INTR.width // 4) * (INTR.height // 4)   # dense
    rel = np.abs(D[ok] - Dt[ok]) / Dt[ok]
    assert np.median(rel) < 0.002 and np.percentile(rel, 90) < 0.01
    z = np.abs(D[ok] - Dt[ok]) / S[ok]
    assert 0.1 < np.median(z) < 3.0                                               # sigma within a factor of ~4
    # Triangulated keypoints: 0.1 % median error at 3 m.
    tri = survey.points
    _, _, f_ref, _ = scene
    Dk = _true_depth(f_ref.keypoints[tri.idx], labels)
    okk = np.isfinite(Dk)
    assert np.median(np.abs(tri.depth_m[okk] - Dk[okk]) / Dk[okk]) < 0.002


def test_a_larger_survey_beats_the_aux_baseline_alone(scene):
    """The survey's baselines are the mechanism: with the 40 mm aux view alone the planes a few
    degrees apart are not all found and the depth is worse."""
    ref, labels, f_ref, views = scene
    aux_only = build_survey(ref, f_ref, views[:1], INTR)
    full = build_survey(ref, f_ref, views, INTR)
    assert sum(i >= 0.7 for i in _best_ious(full, labels)) > sum(i >= 0.7 for i in _best_ious(aux_only, labels))
    tri_a, tri_f = aux_only.points, full.points
    assert np.median(tri_f.sigma_m / tri_f.depth_m) < 0.5 * np.median(tri_a.sigma_m / tri_a.depth_m)


class SceneRig(Rig):
    """The four planes seen by a camera on a pure-translation stage (hand-eye rotation R_CAM_EE),
    x travel limited to +-``x_limit_m`` about the reference."""

    def __init__(self, x_limit_m: float = 1.0) -> None:
        self.t_ee = np.zeros(3)
        self.x_limit_m = x_limit_m
        self._elapsed = 0.0
        self._seq = 0

    @property
    def intrinsics(self):
        return INTR

    def capture(self, timeout: float = 10.0) -> Frame:
        self._elapsed += 0.5
        self._seq += 1
        img, _ = render(PLANES, INTR, np.eye(3), R_CAM_EE @ self.t_ee, seed=self._seq)
        return Frame(img, self._elapsed, self._seq)

    def move_relative(self, T_ee_new: Pose, timeout: float = 60.0) -> MoveReport:
        target = self.t_ee + T_ee_new.t
        if abs(target[0]) > self.x_limit_m:
            raise LimitError(f"x target {target[0] * 1e3:.0f} mm outside +-{self.x_limit_m * 1e3:.0f} mm")
        self.t_ee = target
        self._elapsed += 1.0 + float(np.linalg.norm(T_ee_new.t)) / 0.05
        return MoveReport({}, {}, 1.0)

    def move_axes(self, positions, timeout: float = 60.0) -> MoveReport:
        self.t_ee = np.array([positions["x"], positions["y"], positions["z"]])
        self._elapsed += 2.0
        return MoveReport(dict(positions), dict(positions), 2.0)

    def axis_positions(self) -> dict[str, float]:
        return {"x": float(self.t_ee[0]), "y": float(self.t_ee[1]), "z": float(self.t_ee[2])}

    def stop(self) -> None:
        pass

    def elapsed_seconds(self) -> float:
        return self._elapsed

    def _shutdown(self) -> None:
        pass


class Roles(InspectionObserver):
    def __init__(self) -> None:
        self.roles = []

    def on_frame(self, role, frame):
        self.roles.append(role)


CONFIG = InspectionConfig(features=FEATURES, afd_every_iteration=False, survey_views=4, survey_max_baseline_m=0.1)


@pytest.fixture(scope="module")
def captured():
    rig = SceneRig(x_limit_m=0.06)            # +-100 mm in x is refused: halved to 50 mm
    obs = Roles()
    ref = capture_reference(rig, "wall", CONFIG, obs)
    return rig, obs, ref


def test_capture_runs_the_survey_within_the_travel_and_returns(captured):
    rig, obs, ref = captured
    assert obs.roles == ["reference", "reference-aux"] + ["reference-survey"] * 4
    assert np.allclose(rig.t_ee, 0.0)                                             # back at the reference
    s = ref.survey
    assert s is not None and len(s.t_ee_m) == 5
    assert np.allclose(np.abs(s.t_ee_m[1:3, 0]), 0.05) and np.allclose(np.abs(s.t_ee_m[3:, 1]), 0.1)
    # Cost: 40 -> 50 -> -50 -> (0, 100) -> (0, -100) -> back to 0, in mm of travel.
    assert s.travel_m * 1e3 == pytest.approx(10 + 100 + math.hypot(50, 100) + 200 + 100, abs=0.1)
    assert s.capture_seconds > 0 and ref.meta["survey_views"] == 5
    assert ref.depth.source == "survey" and ref.planes.source == "survey"


def test_reference_bundle_keeps_the_survey(captured, tmp_path):
    _, _, ref = captured
    store = ReferenceStore(tmp_path)
    store.save_reference(ref)
    back = store.load_reference("wall")
    a, b = ref.survey, back.survey
    pa, pb = a.sample(8.0), b.sample(8.0)
    for x, y in zip(pa, pb):
        np.testing.assert_allclose(x, y, rtol=1e-6)
    assert len(b.planes) == len(a.planes) and b.travel_m == a.travel_m
    np.testing.assert_array_equal(b.segmentation().labels, a.segmentation().labels)


def _rewrite_member(bundle: Path, name: str, data: bytes, schema: int) -> None:
    import hashlib

    (bundle / name).write_bytes(data)
    manifest = json.loads((bundle / "manifest.json").read_text())
    manifest["schema_version"] = schema
    manifest["members"][name] = {"sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}
    (bundle / "manifest.json").write_text(json.dumps(manifest))


def test_an_old_one_aux_bundle_loads_without_a_survey(captured, tmp_path):
    _, _, ref = captured
    store = ReferenceStore(tmp_path)
    old = InspectionConfig(features=FEATURES, afd_every_iteration=False, survey_views=0)
    one_aux = capture_reference(SceneRig(), "wall", old, InspectionObserver())
    assert one_aux.survey is None and one_aux.depth.source == "ref-aux"
    bundle_id = store.save_reference(one_aux)
    bundle = tmp_path / "wall" / "references" / bundle_id
    desc = json.loads((bundle / "bundle.json").read_text())
    del desc["survey"]                                   # as acr wrote it before the survey
    _rewrite_member(bundle, "bundle.json", json.dumps(desc).encode(), schema=1)
    back = store.load_reference("wall")
    assert back.survey is None and len(back.depth.idx) == len(one_aux.depth.idx)


def test_a_damaged_survey_is_refused_by_name(captured, tmp_path):
    _, _, ref = captured
    store = ReferenceStore(tmp_path)
    bundle = tmp_path / "wall" / "references" / store.save_reference(ref)
    _rewrite_member(bundle, "survey.npz", b"not an npz", schema=2)
    with pytest.raises(CorruptBundleError, match="survey|npz|zip|pickle"):
        store.load_reference("wall")


def test_scale_falls_back_to_pnp_on_the_reference_depth_when_the_refinement_keeps_no_point():
    """60 % wrong matches pull the refinement's first round away ("0 points reproject within
    2 px", issue 17 at 9-11 m); RANSAC PnP on the same (survey) depth still finds the step."""
    from acr.estimation.errors import TooFewFeaturesError
    from acr.estimation.scale import metric_pose_from_reference_depth, metric_pose_with_fallback

    rng = np.random.default_rng(0)
    K = np.array([[1650.0, 0, 960], [0, 1650, 640], [0, 0, 1]])
    q = rng.uniform([0, 0], [1920, 1280], (400, 2))
    D = 10.0 + 0.3 * rng.standard_normal(400)
    X = np.c_[q, np.ones(400)] @ np.linalg.inv(K).T * D[:, None]
    R = cv2.Rodrigues(np.radians([0.05, -0.08, 0.02]))[0]
    t = np.array([0.004, -0.002, 0.001])
    x = (X @ R.T + t) @ K.T
    qc = x[:, :2] / x[:, 2:] + 0.2 * rng.standard_normal((400, 2))
    wrong = rng.random(400) < 0.6
    qc[wrong] = rng.uniform([0, 0], [1920, 1280], (int(wrong.sum()), 2))
    with pytest.raises(TooFewFeaturesError, match="reproject within"):
        metric_pose_from_reference_depth(q, qc, K, D, np.eye(3), np.zeros(3))
    R_e, t_e, n, how = metric_pose_with_fallback(q, qc, K, D, np.eye(3), np.zeros(3))
    assert "PnP" in how and n >= 0.8 * (~wrong).sum()
    assert np.linalg.norm(t_e - t) < 0.002 and np.degrees(np.linalg.norm(cv2.Rodrigues(R_e @ R.T)[0])) < 0.02
