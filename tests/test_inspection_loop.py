"""The inspection procedure (daemon/inspection.py) end to end: reference capture, the ACR loop,
failure and abort paths, the frame convention. TinyPlaneRig (a camera on a stage looking at one
textured wall rendered exactly by cv2.warpPerspective, hand-eye unknown to the policies) keeps
the loop tested on its own; the twin tests live at the end of the file."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from acr.daemon.inspection import InspectionConfig, capture_reference, run_inspection
from acr.daemon.observer import InspectionObserver, IterationContext
from acr.daemon.records import Outcome
from acr.drivers.truth import pose_error
from acr.drivers.rig import Frame, MoveReport, Rig
from acr.estimation.acr_policy import I2ACRConfig, I2ACRPolicy
from acr.estimation.policies import PolicySettings, make_policy
from acr.estimation.camera_model import Intrinsics
from acr.estimation.features import FeatureConfig
from acr.estimation.geometry import Pose, direction_error_deg, rotation_error_deg, rotvec_to_R


def texture(seed: int, size: int = 2048) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.zeros((size, size), np.float32)
    for s in (1.5, 4.0, 12.0, 40.0):
        n = cv2.GaussianBlur(rng.standard_normal((size, size)).astype(np.float32), (0, 0), s)
        out += n / (n.std() + 1e-9)
    out = (out - out.min()) / (out.max() - out.min())
    return (out * 255).astype(np.uint8)


class TinyPlaneRig(Rig):
    def __init__(self, X: Pose, *, seed: int = 0, width: int = 960, height: int = 640, f: float = 900.0,
                 distance_m: float = 3.0, repeat_m: float = 5e-6, repeat_rad: float = math.radians(0.002)):
        self._intr = Intrinsics(np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]]), width, height)
        self.X = X
        self.tex = texture(seed)
        self.texel_m = 8.0 / self.tex.shape[0]
        self.origin = np.array([-4.0, -4.0, distance_m])
        self.rng = np.random.default_rng(seed + 1)
        self.T_w_ee = X.inverse()               # the reference camera sits at the world origin
        self.T_w_camref = self.T_w_ee @ X
        self.repeat_m, self.repeat_rad = repeat_m, repeat_rad
        self._elapsed = 0.0
        self._seq = 0
        self.gain = 1.0

    @property
    def intrinsics(self) -> Intrinsics:
        return self._intr

    def _render(self) -> np.ndarray:
        T_c_w = (self.T_w_ee @ self.X).inverse()
        e1, e2 = np.array([1.0, 0, 0]) * self.texel_m, np.array([0, 1.0, 0]) * self.texel_m
        H = self._intr.K @ np.column_stack([T_c_w.R @ e1, T_c_w.R @ e2, T_c_w.apply(self.origin)])
        img = cv2.warpPerspective(self.tex, H, (self._intr.width, self._intr.height), flags=cv2.INTER_LINEAR)
        img = np.clip(img.astype(np.float32) * self.gain + self.rng.normal(0, 1.0, img.shape), 0, 255)
        return img.astype(np.uint8)

    def capture(self, timeout: float = 10.0) -> Frame:
        self._elapsed += 0.5
        self._seq += 1
        return Frame(self._render(), self._elapsed, self._seq)

    def move_relative(self, T_ee_new: Pose, timeout: float = 60.0) -> MoveReport:
        noise = Pose(rotvec_to_R(self.rng.normal(0, self.repeat_rad, 3)), self.rng.normal(0, self.repeat_m, 3))
        self.T_w_ee = self.T_w_ee @ T_ee_new @ noise
        seconds = 2.0 + np.linalg.norm(T_ee_new.t) / 0.01 + math.degrees(T_ee_new.rotation_angle()) / 2.0
        self._elapsed += seconds
        return MoveReport({}, {}, seconds)

    def move_axes(self, positions, timeout: float = 60.0) -> MoveReport:
        # Positions are the ee pose's rotvec+translation in the world (test-only encoding).
        self.T_w_ee = Pose(rotvec_to_R([positions["rx"], positions["ry"], positions["rz"]]),
                           [positions["x"], positions["y"], positions["z"]])
        self._elapsed += 3.0
        return MoveReport(dict(positions), dict(positions), 3.0)

    def axis_positions(self) -> dict[str, float]:
        rv = self.T_w_ee.rotvec()
        t = self.T_w_ee.t
        return {"x": t[0], "y": t[1], "z": t[2], "rx": rv[0], "ry": rv[1], "rz": rv[2]}

    def stop(self) -> None:
        pass

    def elapsed_seconds(self) -> float:
        return self._elapsed

    def _shutdown(self) -> None:
        pass

    def disturb(self, T_ee: Pose) -> None:
        self.T_w_ee = self.T_w_ee @ T_ee

    def true_error_to_reference(self) -> tuple[float, float]:
        """(m, rad) from the camera's true pose to the reference camera pose."""
        return pose_error(self.T_w_camref, self.T_w_ee @ self.X)

    def ground_truth(self) -> "TinyTruth":
        return TinyTruth(self)


class TinyTruth:
    """GroundTruth (drivers/truth.py) of TinyPlaneRig: only the true camera pose."""

    def __init__(self, rig: TinyPlaneRig) -> None:
        self.rig = rig

    def T_world_cam(self) -> Pose:
        return self.rig.T_w_ee @ self.rig.X

    def error_to(self, T_world_cam_ref: Pose) -> tuple[float, float]:
        return pose_error(T_world_cam_ref, self.T_world_cam())

    def set_lighting_epoch(self, epoch: str) -> None:
        raise NotImplementedError("TinyPlaneRig has one light")

    def disturb(self, seed: int):
        raise NotImplementedError("tests disturb TinyPlaneRig with an explicit motion")

    def go_to_start(self) -> None:
        raise NotImplementedError("tests disturb TinyPlaneRig with an explicit motion")


FEATURES = FeatureConfig(working_max_side=960, max_features=4000)
CONFIG = InspectionConfig(features=FEATURES, reference_planes=False, afd_every_iteration=False, survey_views=0)
HAND_EYE = Pose(rotvec_to_R(np.radians([2.0, -1.5, 1.0])), [0.05, -0.03, 0.06])


class Recorder(InspectionObserver):
    def __init__(self, abort_after_frames: int | None = None):
        self.roles: list[str] = []
        self.iterations: list[IterationContext] = []
        self.results: list = []
        self.abort_after = abort_after_frames

    def on_frame(self, role, frame):
        self.roles.append(role)

    def on_iteration(self, ctx):
        self.iterations.append(ctx)

    def on_result(self, result):
        self.results.append(result)

    def should_abort(self):
        return self.abort_after is not None and len(self.roles) >= self.abort_after


def test_reference_capture_returns_to_reference_with_metric_depth():
    rig = TinyPlaneRig(HAND_EYE)
    obs = Recorder()
    ref = capture_reference(rig, "wall", CONFIG, obs)
    assert obs.roles == ["reference", "reference-aux"]
    mm, deg = rig.true_error_to_reference()
    assert mm < 1e-4 and deg < 1e-4                         # moved back to the reference
    # The wall is 3 m in front of the reference camera, tilted by the hand-eye rotation only.
    assert len(ref.depth.idx) > 500
    assert np.median(ref.depth.depth) == pytest.approx(3.0, rel=0.01)
    # The aux baseline is the stage translation seen in the camera frame: length 40 mm.
    assert np.linalg.norm(ref.meta["aux_baseline_cam_m"]) == pytest.approx(0.04)


def test_estimate_sign_commands_the_inverse_of_a_known_disturbance():
    """No hand-eye: after a known ee motion D, the first i2ACR command must be about D^-1."""
    rig = TinyPlaneRig(Pose.identity(), seed=3)
    ref = capture_reference(rig, "wall", CONFIG, Recorder())
    D = Pose(rotvec_to_R(np.radians([0.0, 0.5, 0.0])), [0.03, -0.01, 0.02])
    rig.disturb(D)
    obs = Recorder()
    policy = I2ACRPolicy(I2ACRConfig(max_iterations=0))   # estimate once, never move
    result = run_inspection(rig, ref, policy, CONFIG, obs)
    rec = result.per_iteration[0]
    assert result.outcome is Outcome.NOT_CONVERGED and result.iterations == 0
    expected = D.inverse()
    T_cur_ref = Pose(rec.R_cur_ref, rec.t_cur_ref * rec.scale_m)
    assert float(T_cur_ref.t @ expected.t) / np.linalg.norm(expected.t) ** 2 == pytest.approx(1.0, abs=0.1)
    assert rotation_error_deg(T_cur_ref.R, expected.R) < 0.1


@pytest.mark.parametrize("method", ["i2acr"])
def test_round_trip_converges_on_tiny_rig(method):
    rig = TinyPlaneRig(HAND_EYE, seed=1)
    ref = capture_reference(rig, "wall", CONFIG, Recorder())
    rig.disturb(Pose(rotvec_to_R(np.radians([1.0, 2.0, -0.5])), [0.04, -0.02, 0.03]))
    obs = Recorder()
    result = run_inspection(rig, ref, make_policy(method), CONFIG, obs)
    assert result.outcome is Outcome.CONVERGED, result.reason
    assert result.iterations <= 5
    assert result.final_error_mm < 1.0 and result.final_error_deg < 0.05
    assert result.afd_px < 1.0
    assert result.sim_seconds > 0 and result.compute_seconds > 0
    assert len(obs.iterations) == len(result.per_iteration) == result.iterations + 1
    assert obs.roles[-1] == "final" and obs.results == [result]
    errors = [r.true_error_mm for r in result.per_iteration]
    assert errors[-1] < 0.05 * errors[0]
    px, sigma = result.remaining      # "converged" holds at 2 sigma of the remaining motion's uncertainty
    assert 0 <= px + 2 * sigma < 0.35 and sigma > 0
    j = result.to_json()
    assert j["remaining_displacement_px"] == pytest.approx(px)
    assert j["per_iteration"][0]["predicted_displacement_px"] > 10 * px


def test_five_point_acr_runs_through_the_procedure_with_its_guessed_steps():
    """5pt-ACR (the baseline) through run_inspection: its pose from the 5-point method, its
    first motion exactly the guessed S (30 mm, FIVEPT_INIT_S_M) along the estimated direction,
    and the bisection bringing the camera closer than it started."""
    rig = TinyPlaneRig(Pose.identity(), seed=5)
    ref = capture_reference(rig, "wall", CONFIG, Recorder())
    rig.disturb(Pose(rotvec_to_R(np.radians([0.0, 0.3, 0.0])), [0.025, 0.0, 0.01]))
    start_m, _ = rig.true_error_to_reference()
    policy = make_policy(PolicySettings(method="5pt-acr", max_iterations=6))
    result = run_inspection(rig, ref, policy, CONFIG, Recorder())
    assert result.method == "5pt-acr" and result.outcome is not Outcome.FAILED, result.reason
    first = result.per_iteration[0]
    assert first.scale_m == pytest.approx(0.030) and first.commanded is not None
    assert np.linalg.norm(first.commanded.t) == pytest.approx(0.030, abs=1e-9)
    np.testing.assert_allclose(first.commanded.t / 0.030, first.t_cur_ref, atol=1e-9)
    guesses = [r.scale_m for r in result.per_iteration]
    assert all(b in (a, a / 2) for a, b in zip(guesses, guesses[1:]))     # S only ever halves
    assert result.final_error_mm < 0.7 * start_m * 1e3             # 26.9 -> 15.3 mm in 6 steps


def test_abort_stops_with_aborted_outcome():
    rig = TinyPlaneRig(HAND_EYE, seed=2)
    ref = capture_reference(rig, "wall", CONFIG, Recorder())
    rig.disturb(Pose(np.eye(3), [0.02, 0.0, 0.0]))
    result = run_inspection(rig, ref, make_policy("i2acr"), CONFIG, Recorder(abort_after_frames=1))
    assert result.outcome is Outcome.ABORTED
    assert len(result.per_iteration) == 1


class BlindRig(TinyPlaneRig):
    """Captures a blank image after the reference: estimation must fail cleanly."""

    blind = False
    stopped = 0

    def _render(self):
        return np.zeros((self._intr.height, self._intr.width), np.uint8) if self.blind else super()._render()

    def stop(self):
        self.stopped += 1


def test_estimation_error_ends_as_failed_with_reason_and_rig_stopped():
    rig = BlindRig(HAND_EYE)
    ref = capture_reference(rig, "wall", CONFIG, Recorder())
    rig.blind = True
    result = run_inspection(rig, ref, make_policy("i2acr"), CONFIG, Recorder())
    assert result.outcome is Outcome.FAILED
    assert "TooFewFeaturesError" in result.reason and "stopped safely" in result.reason
    # Each failed estimate is a failed iteration, estimated again from a fresh capture; nothing moved.
    assert [r.failed for r in result.per_iteration] == [True] * 3
    assert all(r.commanded is None for r in result.per_iteration) and result.iterations == 0
    assert rig.stopped == 1


def test_bad_inspection_config_is_typed():
    from acr.daemon.config_schema import validated
    from acr.daemon.errors import ConfigError

    with pytest.raises(ConfigError, match=r"^\[estimation\] option 'depth_route' = 'guess': not one of ref-aux, init"):
        validated("estimation", {"depth_route": "guess"})


# --------------------------------------------------------------------------- on the twin
CI_SCENE = Path(__file__).resolve().parent.parent / "twin" / "scenes" / "ci_small.toml"
TWIN_CONFIG = InspectionConfig(reference_planes=False, afd_every_iteration=False, survey_views=0)


def _twin(seed=0):
    from acr.twin.twin_rig import TwinRig

    return TwinRig(CI_SCENE, seed=seed)


def test_twin_estimate_sign_matches_a_known_ee_motion():
    """Move the twin's ee by D: the estimate must be T_cur_ref = X^-1 D^-1 X (X = true T_ee_cam)."""
    rig = _twin()
    ref = capture_reference(rig, "ci", TWIN_CONFIG, Recorder())
    D = Pose(rotvec_to_R(np.radians([0.3, -0.8, 0.2])), [0.03, -0.01, 0.015])
    rig.move_relative(D)
    result = run_inspection(rig, ref, I2ACRPolicy(I2ACRConfig(max_iterations=1)), TWIN_CONFIG, Recorder())
    rec = result.per_iteration[0]
    assert rec.commanded is not None                       # one motion was commanded
    X = rig.scene.T_ee_cam
    expected = X.inverse() @ D.inverse() @ X
    est_t = rec.t_cur_ref * rec.scale_m
    # A sign or frame error gives -1 here (or the inverse's rotation); 640 px images under the
    # same light leave ~10% on the first, largest step.
    assert float(est_t @ expected.t) / float(expected.t @ expected.t) == pytest.approx(1.0, abs=0.2)
    assert direction_error_deg(est_t, expected.t) < 15.0
    assert rotation_error_deg(rec.R_cur_ref, expected.R) < 0.2
    assert rotation_error_deg(rec.R_cur_ref, expected.R.T) > 1.0
    # The command is the camera motion itself (hand-eye taken as identity), not its inverse:
    # T_ee_new = T_cur_ref ~ X^-1 D^-1 X (the metric step may come from PnP, so not est_t exactly).
    cmd = rec.commanded
    assert float(cmd.t @ expected.t) / float(expected.t @ expected.t) == pytest.approx(1.0, abs=0.2)
    assert rotation_error_deg(cmd.R, expected.R) < 0.2 and rotation_error_deg(cmd.R, expected.R.T) > 1.0


def test_twin_round_trip_converges_under_changed_light():
    rig = _twin(seed=1)
    ref = capture_reference(rig, "ci", TWIN_CONFIG, Recorder())
    rig.set_epoch("inspection")
    rig.go_to_start_pose()                     # the scene's perturbation: 40 mm, 3 deg
    obs = Recorder()
    result = run_inspection(rig, ref, make_policy("i2acr"), TWIN_CONFIG, obs)
    assert result.outcome is Outcome.CONVERGED, result.reason
    assert result.iterations <= 6
    assert result.per_iteration[0].true_error_mm == pytest.approx(40.0, abs=1.0)
    assert result.final_error_mm < 3.0 and result.final_error_deg < 0.06
    assert result.afd_px < 0.5
    assert 0 < result.sim_seconds < 60


def test_paper_init_route_gives_metric_reference_depth_and_converges():
    """depth_route='init' (Eqs. 13-14): I0, a known 40 mm translation, I_init; then the loop."""
    rig = TinyPlaneRig(HAND_EYE, seed=4)
    ref = capture_reference(rig, "wall", CONFIG, Recorder())
    rig.disturb(Pose(rotvec_to_R(np.radians([0.5, -1.0, 0.5])), [0.03, 0.02, -0.02]))
    obs = Recorder()
    cfg = InspectionConfig(features=FEATURES, reference_planes=False, afd_every_iteration=False, depth_route="init")
    policy = I2ACRPolicy()
    result = run_inspection(rig, ref, policy, cfg, obs)
    assert obs.roles[:2] == ["initial", "init"]
    assert policy.depth.source == "init"
    assert np.median(policy.depth.depth) == pytest.approx(3.0, rel=0.02)     # the wall, ref camera frame
    assert result.outcome is Outcome.CONVERGED, result.reason
    assert result.final_error_mm < 1.0


class _WorseningPolicy(I2ACRPolicy):
    """Commands one harmful motion (a wrong 20 mm step), then its next estimate says things got
    worse and it stops, not converged: the loop must not end there."""

    def _decide(self, obs):
        from acr.estimation.acr_policy import Decision, MotionUncertainty, Verdict

        if obs.index == 0:
            A = Pose(np.eye(3), [0.02, 0.0, 0.0])
            return Decision(A, 0.02, False, "", "harmful step", A, MotionUncertainty(0, 0, 5.0, 0.1, 100))
        return Decision(None, 0.0, True, Verdict.NOT_CONVERGED, "worse", uncertainty=MotionUncertainty(0, 0, 50.0, 0.1, 100))


@pytest.mark.parametrize("margin_px", [None, math.inf])
def test_loop_returns_to_its_best_pose(monkeypatch, margin_px):
    """Never ends farther from the reference than its best estimate: back to iteration 0's axis
    positions (margin_px inf: the mechanism off, it ends after the harmful step)."""
    import acr.daemon.inspection as inspection

    if margin_px is not None:
        monkeypatch.setattr(inspection, "RETURN_MARGIN_PX", margin_px)
    rig = TinyPlaneRig(HAND_EYE, seed=2)
    ref = capture_reference(rig, "wall", CONFIG, Recorder())
    rig.disturb(Pose(rotvec_to_R(np.radians([0.2, -0.1, 0.1])), [0.004, -0.002, 0.003]))
    start_mm = rig.true_error_to_reference()[0] * 1e3
    cfg = InspectionConfig(features=FEATURES, reference_planes=False, afd_every_iteration=False,
                           change_detection=False)
    result = run_inspection(rig, ref, _WorseningPolicy(I2ACRConfig(final_stage=False)), cfg, Recorder())
    assert result.outcome is Outcome.NOT_CONVERGED
    if margin_px is None:
        assert "returned to the pose of iteration 0" in result.reason
        assert result.final_error_mm == pytest.approx(start_mm, abs=0.05)
        assert result.per_iteration[-1].commanded is None and "returned" in result.per_iteration[-1].note
    else:
        assert result.final_error_mm > start_mm + 10


def _survey_reference(ref: np.ndarray, Z: np.ndarray, intr: Intrinsics):
    """A reference whose survey has the dense depth ``Z`` (full-res grid)."""
    from acr.daemon.records import ReferenceData
    from acr.estimation.features import extract_features
    from acr.estimation.survey import ReferenceSurvey
    from acr.estimation.survey_geometry import TriangulatedPoints

    e = np.zeros(0)
    survey = ReferenceSurvey(intr, Z.astype(np.float32), np.full(Z.shape, 0.01, np.float32), np.zeros(Z.shape, np.int16),
                             1.0, (), TriangulatedPoints(e.astype(np.int64), e, e, e.astype(np.int64), e),
                             np.zeros((0, 3)), np.zeros((0, 3)))
    feat = extract_features(ref, intr, FeatureConfig())
    return ReferenceData("wall", ref, ref, np.array([0.04, 0, 0]), intr, {}, feat, feat, survey=survey)


def test_final_change_map_warps_with_the_final_pose_and_the_survey_depth():
    """A pillar at 2 m before a wall at 3 m, the camera 40 mm aside: the final stage's measured
    pose and the survey's depth warp the reference pixel by pixel ("pose+depth"); without the
    final stage's measurement the map falls back to one homography from the images, which
    cannot hold both depths (false alarms)."""
    from acr.daemon.inspection import final_changes
    from acr.estimation.changes import RegistrationMethod
    from acr.estimation.final_stage import FinalStageResult, FinalVerdict
    from test_changes_register import PATCH, _two_depth_scene

    ref, cur, Z, intr, _ = _two_depth_scene()
    reference = _survey_reference(ref, Z, intr)
    final = FinalStageResult(FinalVerdict.MEASURED, "", T_cur_ref=Pose(np.eye(3), np.array([0.04, 0, 0])),
                             displacement=np.zeros((100, 2)), inliers=np.ones(100, bool))
    cfg = InspectionConfig(survey_views=0)
    with_pose = final_changes(reference, cur, None, None, cfg, final)
    images_only = final_changes(reference, cur, None, None, cfg, None)
    x, y, w, h = PATCH
    change = np.zeros(cur.shape[:2], np.uint8)
    change[y:y + h, x:x + w + 10] = 1
    away = cv2.dilate(change, np.ones((9, 9), np.uint8)) == 0
    assert with_pose.registration.method is RegistrationMethod.POSE_DEPTH and with_pose.registration.confidence == 1.0
    assert images_only.registration.method is not RegistrationMethod.POSE_DEPTH
    assert (with_pose.changed & away).sum() < 10 and with_pose.changed[change > 0].sum() > 500
    assert (images_only.changed & away).sum() > 30


class _FailingPolicy(I2ACRPolicy):
    """Estimates fine, then its second decision raises: the inspection ends FAILED after a
    textured final image."""

    def _decide(self, obs):
        from acr.estimation.errors import TooFewFeaturesError

        if obs.index >= 1:
            raise TooFewFeaturesError("planted failure")
        return super()._decide(obs)


def test_a_failed_inspection_still_maps_its_final_image():
    """Every final image gets a map (how it was registered says how far to trust it); before,
    a failed run had none."""
    rig = TinyPlaneRig(HAND_EYE, seed=2)
    ref = capture_reference(rig, "wall", CONFIG, Recorder())
    rig.disturb(Pose(rotvec_to_R(np.radians([0.2, -0.1, 0.1])), [0.004, -0.002, 0.003]))
    result = run_inspection(rig, ref, _FailingPolicy(I2ACRConfig(final_stage=False)), CONFIG, Recorder())
    assert result.outcome is Outcome.FAILED and "planted failure" in result.reason
    assert result.change_map is not None and result.change_map.shape == result.final_image.shape[:2]
    assert result.changes["registration"]["method"] in ("given", "features+dense", "dense")
